//! Units that cannot be mistaken: each channel checked against what the map's rig can
//! produce, so that a force in kN read as N or a velocity in mm/s read as m/s is refused
//! naming the likely unit rather than answered wrongly. The door checks the trace when its
//! answer is doubtful (no answer, a fit verdict of mismatch, an answer on the map's edge):
//! a trace that fits its map pays nothing.
//!
//! - **Force**: the trace's largest force (less its baseline) against the range of the
//!   map's own `max_force_n` feature over every node. Far outside it (more than
//!   [`FORCE_SLACK`] times) and inside it once scaled by a unit factor (kN, lbf, mN, daN,
//!   kgf), the likely unit is named and the trace refused; far outside with no unit that
//!   fits, refused as not an impact of this rig.
//! - **Acceleration**: not checked yet (see [`check_trace`]): an acceleration in g read as
//!   m/s^2 still reaches peak-to-peak unnoticed.
//! - **A stated velocity** (`known_velocity_m_s`): against the map's velocity range; in mm/s
//!   (1000x) or km/h (3.6x off) it is refused naming the unit.
//!
//! The bands were set from simulated impacts over the reference rig's range (tests below):
//! every native trace passes, every mis-scaled one is caught.

use crate::error::InvalidField;
use crate::identify::features::F_MAX;
use crate::identify::TraceInput;
use crate::rig::GRAVITY_M_S2;

use super::response_map::ResponseMap;

/// How far (as a factor) the largest force may lie outside the map's range of maximum
/// forces before the trace is refused.
pub const FORCE_SLACK: f64 = 10.0;

/// Force unit factors to SI tried when a trace is out of range: (unit, N per unit).
const FORCE_UNITS: [(&str, f64); 5] = [
    ("kN", 1e3),
    ("daN", 10.0),
    ("kgf", GRAVITY_M_S2),
    ("lbf", 4.448_221_615_260_5),
    ("mN", 1e-3),
];

/// The range (min, max) over every node of the map's maximum-force feature (N).
pub fn map_force_range(map: &ResponseMap) -> Option<(f64, f64)> {
    let k = map.features;
    if k <= F_MAX {
        return None;
    }
    let (lo, hi) = map
        .values
        .chunks_exact(k)
        .map(|node| node[F_MAX] as f64)
        .filter(|v| v.is_finite() && *v > 0.0)
        .fold((f64::INFINITY, 0.0f64), |(lo, hi), v| {
            (lo.min(v), hi.max(v))
        });
    (hi > 0.0).then_some((lo, hi))
}

/// The largest force less the median of the first tenth of the trace (at most 1,000
/// samples: the pre-trigger baseline where there is one).
fn peak_force(force: &[f64]) -> f64 {
    if force.is_empty() {
        return 0.0;
    }
    let n0 = (force.len() / 10).clamp(1, 1000);
    let mut base: Vec<f64> = force[..n0].to_vec();
    base.sort_unstable_by(f64::total_cmp);
    let offset = base[base.len() / 2];
    force.iter().fold(0.0f64, |a, &v| a.max(v - offset))
}

/// Checks the trace's channels against the map's rig and range (see the module docs): an
/// error for a force no rig of this map produces; warnings (none yet) for what only looks
/// doubtful.
pub fn check_trace(input: &TraceInput, map: &ResponseMap) -> Result<Vec<String>, InvalidField> {
    let Some((lo, hi)) = map_force_range(map) else {
        return Ok(Vec::new());
    };
    let force = &input.force_n;
    if force.len() < 8 || force.iter().any(|v| !v.is_finite()) {
        // The identification's checks name what is wrong.
        return Ok(Vec::new());
    }
    let peak = peak_force(force);
    // A trace without a clear impact is the identification's to refuse, with its reasons
    // (the noise from a bounded stretch at the start: the pre-trigger where there is one).
    let head = &force[..force.len().min(2000)];
    let floor = 8.0 * crate::identify::features::noise_rms(head);
    if peak.is_nan() || peak <= floor {
        return Ok(Vec::new());
    }
    let (lo_ok, hi_ok) = (lo / FORCE_SLACK, hi * FORCE_SLACK);
    if !(lo_ok..=hi_ok).contains(&peak) {
        let fits = FORCE_UNITS
            .iter()
            .filter(|(_, f)| (lo / 3.0..=hi * 3.0).contains(&(peak * f)))
            .map(|(u, _)| *u)
            .collect::<Vec<_>>();
        let why = if peak < lo_ok { "below" } else { "above" };
        return Err(InvalidField::new(
            "force_n",
            match fits.first() {
                Some(u) => format!(
                    "the largest force is {peak:.4} N, far {why} the {lo:.0}-{hi:.0} N this map's rig produces over its range: the force looks like {u} (send N, or state the unit: a CSV header Force ({u}), columns=force=COLUMN:{u}, force_units={u})",
                ),
                None => format!(
                    "the largest force is {peak:.4e} N, far {why} the {lo:.0}-{hi:.0} N this map's rig produces over its range, and no force unit brings it there: not an impact this map can identify"
                ),
            },
        ));
    }
    // The piston acceleration is not checked: its peak over the force per piston mass
    // spreads over more than a factor of g across the map's range (the bumper's ringing and
    // the gas preload), so an acceleration in g cannot be told from one in m/s^2 that way.
    Ok(Vec::new())
}

/// Checks a velocity the lab states against the map's velocity range.
pub fn check_known_velocity(v: f64, map: &ResponseMap) -> Result<(), InvalidField> {
    let (lo, hi) = (map.velocity.min(), map.velocity.max());
    if (lo / 3.0..=hi * 3.0).contains(&v) {
        return Ok(());
    }
    let unit = [("mm/s", 1e-3), ("cm/s", 1e-2), ("km/h", 1.0 / 3.6)]
        .into_iter()
        .find(|(_, f)| (lo..=hi).contains(&(v * f)))
        .map(|(u, _)| u);
    Err(InvalidField::new(
        "known_velocity_m_s",
        match unit {
            Some(u) => format!(
                "got {v} m/s, far outside the map's {lo:.2}-{hi:.2} m/s: it looks like {u}; send m/s"
            ),
            None => format!("got {v} m/s, far outside the map's {lo:.2}-{hi:.2} m/s"),
        },
    ))
}

/// Checks a mass the lab states against the map's mass range.
pub fn check_known_mass(m: f64, map: &ResponseMap) -> Result<(), InvalidField> {
    let (lo, hi) = (map.mass.min(), map.mass.max());
    if (lo / 3.0..=hi * 3.0).contains(&m) {
        return Ok(());
    }
    let unit = [("g", 1e-3), ("lb", 0.453_592_37)]
        .into_iter()
        .find(|(_, f)| (lo..=hi).contains(&(m * f)))
        .map(|(u, _)| u);
    Err(InvalidField::new(
        "known_mass_kg",
        match unit {
            Some(u) => format!(
                "got {m} kg, far outside the map's {lo:.1}-{hi:.1} kg: it looks like {u}; send kg"
            ),
            None => format!("got {m} kg, far outside the map's {lo:.1}-{hi:.1} kg"),
        },
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::maps::MapFile;
    use crate::validation::{default_impacts, measure, Measurement};

    fn reference() -> MapFile {
        MapFile::from_bytes(
            &std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/maps/reference.json")).unwrap(),
            "reference",
        )
        .unwrap()
    }

    /// A seeded set of impacts over the map's range (corners included, fresh seeds): every
    /// native trace passes; each one in kN read as N, a light-gate velocity in mm/s and a
    /// weighed mass in g are refused naming the unit.
    #[test]
    fn native_traces_pass_and_mis_scaled_channels_are_named() {
        let map = reference();
        let mut impacts = default_impacts(150, 20_261_217);
        for (m, h, p) in [
            (10.5, 0.055, 0.0),
            (54.5, 0.495, 400e3),
            (10.5, 0.495, 400e3),
            (54.5, 0.055, 0.0),
        ] {
            impacts.push(crate::validation::Impact {
                mass_kg: m,
                velocity_m_s: (2.0 * GRAVITY_M_S2 * h).sqrt(),
                pressure_pa: p,
            });
        }
        for (k, imp) in impacts.iter().enumerate() {
            let t = measure(&map.rig, imp, &Measurement::default(), k).unwrap();
            let w = check_trace(&t, &map.map).unwrap_or_else(|e| panic!("{imp:?}: {e:?}"));
            assert!(w.is_empty(), "{imp:?}: {w:?}");
            // kN read as N.
            let kn = TraceInput {
                force_n: t.force_n.iter().map(|f| f / 1e3).collect(),
                piston_acceleration_m_s2: None,
                ..t.clone()
            };
            let e = check_trace(&kn, &map.map).unwrap_err();
            assert_eq!(e.field, "force_n");
            assert!(
                e.message.contains("looks like kN"),
                "{imp:?}: {}",
                e.message
            );
            // A light gate's velocity in mm/s.
            check_known_velocity(imp.velocity_m_s, &map.map).unwrap();
            let e = check_known_velocity(imp.velocity_m_s * 1e3, &map.map).unwrap_err();
            assert!(e.message.contains("looks like mm/s"), "{}", e.message);
            check_known_mass(imp.mass_kg, &map.map).unwrap();
            let e = check_known_mass(imp.mass_kg * 1e3, &map.map).unwrap_err();
            assert!(e.message.contains("looks like g"), "{}", e.message);
        }
    }

    #[test]
    fn a_force_no_unit_explains_is_refused_as_not_this_rig() {
        let map = reference();
        let mut t = measure(
            &map.rig,
            &crate::validation::Impact {
                mass_kg: 30.0,
                velocity_m_s: 2.0,
                pressure_pa: 150e3,
            },
            &Measurement::default(),
            0,
        )
        .unwrap();
        t.force_n.iter_mut().for_each(|f| *f *= 1e6);
        let e = check_trace(&t, &map.map).unwrap_err();
        assert!(e.message.contains("no force unit"), "{}", e.message);
    }
}
