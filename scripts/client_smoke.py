#!/usr/bin/env python3
"""A lab script written against the Python client generated from openapi/openapi.json.

CI generates the client (openapi-python-client, not committed), installs it, and runs this
against the running server:

    openapi-python-client generate --path openapi/openapi.json --output-path /tmp/client
    pip install /tmp/client
    python3 scripts/client_smoke.py http://127.0.0.1:8080

It simulates an impact with POST /v1/simulate, sends the simulated force back to
POST /v1/identify as the DAQ would, and checks the identified mass and velocity.
"""
import sys

from impactometer_client import Client
from impactometer_client.api.identification import identify
from impactometer_client.api.simulation import simulate
from impactometer_client.models import IdentifyRequest, IdentifyResponse, Impact, Scenario, SimulateResponse


def main(base_url):
    client = Client(base_url=base_url, raise_on_unexpected_status=True, timeout=30.0)
    scenario = Scenario(
        impact=Impact(mass_kg=30.0, drop_height_m=0.2),
        duration_s=0.05,
        sample_rate_hz=50000.0,
        pretrigger_s=0.003,
    )
    sim = simulate.sync(client=client, body=scenario)
    assert isinstance(sim, SimulateResponse), sim
    force = sim.contact_force_n
    assert len(force) > 2500, len(force)
    req = IdentifyRequest(sample_rate_hz=50000.0, force_n=force, initial_gauge_pressure_pa=100000.0)
    r = identify.sync(client=client, body=req)
    assert isinstance(r, IdentifyResponse), r
    v_true = (2 * 9.81 * 0.2) ** 0.5
    print(f"identified {r.mass_kg:.2f} kg at {r.velocity_m_s:.4f} m/s (truth 30 kg at {v_true:.4f} m/s), method {r.method}")
    assert abs(r.mass_kg / 30.0 - 1) < 0.02, r.mass_kg
    assert abs(r.velocity_m_s / v_true - 1) < 0.002, r.velocity_m_s


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "http://127.0.0.1:8080")
