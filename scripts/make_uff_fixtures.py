#!/usr/bin/env python3
"""Write the UFF dataset-58 test fixtures with an independent implementation (pyuff).

    pip install pyuff
    python3 scripts/make_uff_fixtures.py

From tests/fixtures/trace-30kg-0.2m-150kPa.json it writes, beside it:
  - trace-30kg-0.2m-150kPa.uff      ASCII dataset 58, force in N, acceleration in g
  - trace-30kg-0.2m-150kPa-58b.uff  binary dataset 58b, force in N, acceleration in m/s^2
  - trace-30kg-0.2m-150kPa.csv      CSV with a time column
The service must read all three and identify the same impact as from the JSON.
"""
import json
import os

import numpy as np
import pyuff

HERE = os.path.join(os.path.dirname(__file__), "..", "tests", "fixtures")
STEM = "trace-30kg-0.2m-150kPa"
G = 9.80665

with open(os.path.join(HERE, STEM + ".json")) as f:
    trace = json.load(f)
fs = trace["sample_rate_hz"]
force = np.array(trace["force_n"])
accel = np.array(trace["piston_acceleration_m_s2"])
x = np.arange(len(force)) / fs


def dataset(binary, name, data, units, direction, force_exp, length_exp):
    return pyuff.prepare_58(
        binary=binary,
        id1=name,
        id2="impactometer fixture",
        id3="12-DEC-26 12:00:00",
        id4="30 kg from 0.2 m, 150 kPa, 1% noise",
        id5="NONE",
        func_type=1,  # time response
        rsp_node=1,
        rsp_dir=direction,
        ref_node=0,
        ref_dir=0,
        data=data,
        x=x,
        abscissa_spacing=1,
        abscissa_inc=1.0 / fs,
        abscissa_min=0.0,
        abscissa_spec_data_type=17,  # time
        abscissa_axis_units_lab="s",
        ordinate_spec_data_type=13 if units == "N" else 12,  # 13 excitation force, 12 acceleration
        ordinate_force_unit_exp=force_exp,
        ordinate_len_unit_exp=length_exp,
        ordinate_axis_units_lab=units,
        orddenom_spec_data_type=0,
        orddenom_len_unit_exp=0,
        orddenom_force_unit_exp=0,
        orddenom_temp_unit_exp=0,
        orddenom_axis_units_lab="NONE",
        z_axis_spec_data_type=0,
        z_axis_len_unit_exp=0,
        z_axis_force_unit_exp=0,
        z_axis_temp_unit_exp=0,
        z_axis_axis_units_lab="NONE",
        z_axis_value=0.0,
        abscissa_len_unit_exp=0,
        abscissa_force_unit_exp=0,
        abscissa_temp_unit_exp=0,
        ordinate_temp_unit_exp=0,
        load_case_id=0,
        ver_num=0,
        rsp_ent_name="ROD",
        ref_ent_name="NONE",
    )


for binary, suffix, acc, acc_units in [(0, ".uff", accel / G, "g"), (1, "-58b.uff", accel, "m/s^2")]:
    path = os.path.join(HERE, STEM + suffix)
    if os.path.exists(path):
        os.remove(path)
    uff = pyuff.UFF(path)
    uff.write_sets(
        [
            dataset(binary, "contact_force_n", force, "N", 3, 1, 0),
            dataset(binary, "piston_acceleration_m_s2", acc, acc_units, 3, 0, 1),
        ],
        mode="add",
    )

with open(os.path.join(HERE, STEM + ".csv"), "w") as f:
    f.write("time_s,contact_force_n,piston_acceleration_m_s2\n")
    for t, a, b in zip(x, force, accel):
        f.write(f"{t:.8f},{a},{b}\n")
print("wrote", STEM + ".uff", STEM + "-58b.uff", STEM + ".csv")
