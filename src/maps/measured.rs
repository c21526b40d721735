//! Maps built from labelled measured traces that cover a full pressure x mass x velocity grid.

use super::{round_sig, BuildError, Generation, LabelledTrace, MapFile, SourceTrace};
use crate::identify::features::{self, FeatureConfig};
use crate::identify::peak_to_peak::{self, Calibration, Labelled};
use crate::identify::response_map::{Axis, ResponseMap};
use crate::rig::Rig;

fn key(x: f64) -> i64 {
    // Labels equal to 6 significant digits are the same node.
    (round_sig(x) * 1e6).round() as i64
}

/// Builds a map from labelled measured traces that cover a full pressure x mass x velocity
/// grid (repeated tests of one node are averaged).
pub fn build_from_measurements(
    id: &str,
    description: &str,
    rig: &Rig,
    cfg: &FeatureConfig,
    set: &[LabelledTrace],
) -> Result<MapFile, BuildError> {
    rig.validate().map_err(|e| BuildError(format!("rig.{e}")))?;
    cfg.validate().map_err(|e| BuildError(e.to_string()))?;
    if set.is_empty() {
        return Err(BuildError("no labelled traces".into()));
    }
    let mut rows = Vec::with_capacity(set.len());
    for (i, l) in set.iter().enumerate() {
        let at = |what: String| BuildError(format!("traces[{i}] ({}): {what}", l.name));
        l.trace.validate().map_err(|e| at(e.to_string()))?;
        let p = l
            .trace
            .initial_gauge_pressure_pa
            .ok_or_else(|| at("initial_gauge_pressure_pa is required".into()))?;
        let imp = crate::rig::Impact {
            mass_kg: l.mass_kg,
            velocity_m_s: l.velocity_m_s,
            drop_height_m: l.drop_height_m,
        };
        let (m, v) = imp.resolve().map_err(|e| at(e.to_string()))?;
        let mut f = features::extract(&l.trace.force_n, l.trace.sample_rate_hz, cfg)
            .map_err(|e| at(e.to_string()))?;
        features::extend_second_peak(&l.trace.force_n, l.trace.sample_rate_hz, cfg, &mut f);
        rows.push((p, m, v, f.values));
    }
    type Row = (f64, f64, f64, Vec<f64>);
    let axis = |get: fn(&Row) -> f64| -> Vec<f64> {
        let mut v: Vec<f64> = rows.iter().map(get).map(round_sig).collect();
        v.sort_by(f64::total_cmp);
        v.dedup_by(|a, b| key(*a) == key(*b));
        v
    };
    let (ps, ms, vs) = (axis(|r| r.0), axis(|r| r.1), axis(|r| r.2));
    if ms.len() < 2 || vs.len() < 2 {
        return Err(BuildError(
            "need at least two masses and two velocities".into(),
        ));
    }
    let k = cfg.len();
    let mut sum = vec![0.0; ps.len() * ms.len() * vs.len() * k];
    let mut count = vec![0usize; ps.len() * ms.len() * vs.len()];
    let find = |a: &[f64], x: f64| a.iter().position(|&y| key(y) == key(x)).unwrap_or(0);
    for (p, m, v, f) in &rows {
        let node = (find(&ps, *p) * ms.len() + find(&ms, *m)) * vs.len() + find(&vs, *v);
        count[node] += 1;
        for j in 0..k {
            sum[node * k + j] += f[j];
        }
    }
    if let Some(node) = count.iter().position(|&c| c == 0) {
        let (ip, im, iv) = (
            node / (ms.len() * vs.len()),
            (node / vs.len()) % ms.len(),
            node % vs.len(),
        );
        return Err(BuildError(format!(
            "the traces do not cover a full grid: none at {} Pa, {} kg, {} m/s. Scattered drops are for calibration: `impactometer calibrate MANIFEST -o lab-rig.json` fits the rig to them (POST /v1/calibrations over HTTP), then `impactometer map build --rig lab-rig.json` builds the map by simulation",
            ps[ip], ms[im], vs[iv]
        )));
    }
    let values: Vec<f32> = sum
        .iter()
        .enumerate()
        .map(|(i, s)| (s / count[i / k] as f64) as f32)
        .collect();
    let labelled: Vec<Labelled> = set
        .iter()
        .zip(&rows)
        .filter_map(|(l, r)| {
            l.trace.piston_acceleration_m_s2.as_ref().map(|a| Labelled {
                force: &l.trace.force_n,
                accel: a,
                sample_rate_hz: l.trace.sample_rate_hz,
                mass_kg: r.1,
                velocity_m_s: r.2,
            })
        })
        .collect();
    // A failed calibration is stored as the elastic one with `impacts: 0`; identifications with
    // such a map say so in their warnings.
    let calibration = peak_to_peak::calibrate(&labelled).unwrap_or_else(|_| Calibration::elastic());
    let traces = set
        .iter()
        .zip(&rows)
        .map(|(l, r)| SourceTrace {
            name: l.name.clone(),
            mass_kg: r.1,
            velocity_m_s: r.2,
            initial_gauge_pressure_pa: r.0,
        })
        .collect();
    let map = MapFile {
        id: id.into(),
        description: description.into(),
        rig: *rig,
        features: *cfg,
        map: ResponseMap {
            pressure: Axis(ps),
            mass: Axis(ms),
            velocity: Axis(vs),
            features: k,
            values,
        },
        peak_to_peak: calibration,
        uncertainty: None,
        generation: Generation::Measurements { traces },
        parameter_derivatives: Vec::new(),
        checksum: String::new(),
    };
    map.normalized().map_err(|e| BuildError(e.to_string()))
}
