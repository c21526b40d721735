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
//! - **Acceleration**: the piston mass that the force and the acceleration imply together
//!   (Eq. 2: the slope of the force's changes against the acceleration's while the piston is
//!   off its stop) against the rig's M2 ([`check_acceleration`]); 9.8x off is g read as
//!   m/s^2 (or m/s^2 scaled as g), 1000x off mm/s^2. The ratio of the peaks does not tell:
//!   it spreads 0.5-6 over the map's range (the gas preload holds the piston on its stop).
//! - **A stated velocity** (`known_velocity_m_s`): against the map's velocity range; in mm/s
//!   (1000x) or km/h (3.6x off) it is refused naming the unit.
//!
//! The bands were set from simulated impacts over the reference rig's range (tests below):
//! every native trace passes, every mis-scaled one is caught.

use crate::error::InvalidField;
use crate::identify::features::F_MAX;
use crate::identify::TraceInput;
use crate::rig::{Rig, GRAVITY_M_S2};

use super::response_map::ResponseMap;

/// How far (as a factor) the largest force may lie outside the map's range of maximum
/// forces before the trace is refused.
pub const FORCE_SLACK: f64 = 10.0;

/// Smoothing and difference span of the acceleration check (s).
const SMOOTH_S: f64 = 2e-4;
/// The stretch after the trigger the acceleration check reads (s).
const CONTACT_WINDOW_S: f64 = 0.03;
/// Above the gas preload by this fraction of the rest of the peak, the piston is off its stop.
const STOP_MARGIN: f64 = 0.2;
/// How far (as a factor) the apparent piston mass may lie from the rig's before the
/// acceleration's unit is questioned: simulated impacts over the reference map's range, 1-3%
/// noise, 10-100 kHz, give 0.8-1.02 of M2 (the lowest at 10 kHz; tests below); a unit mistake is a factor of 9.8.
pub const ACCEL_BAND: f64 = 1.6;
/// Acceleration unit mistakes: (what the samples look like, the apparent piston mass's factor,
/// the fix).
const ACCEL_UNITS: [(&str, f64, &str); 3] = [
    (
        "g read as m/s^2",
        GRAVITY_M_S2,
        "state the unit g, or send m/s^2",
    ),
    (
        "m/s^2 scaled as if in g",
        1.0 / GRAVITY_M_S2,
        "state the unit m/s^2",
    ),
    (
        "mm/s^2 read as m/s^2",
        1e-3,
        "state the unit mm/s^2, or send m/s^2",
    ),
];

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
    Ok(Vec::new())
}

/// The piston's mass as the acceleration channel sees it (kg): the least-squares slope of the
/// contact force's changes against the acceleration's changes over the first
/// [`CONTACT_WINDOW_S`] of contact, where the force is above the gas preload (the piston off
/// its top stop). Eq. 2 gives M2 d2u2/dt2 = F_C - F_p - F_f + M2 g: over a fraction of a
/// millisecond the gas and seal forces change little, the bumper's ringing much, so the
/// slope is M2. `None` without an acceleration or without such a stretch of contact.
pub fn apparent_piston_mass(input: &TraceInput, rig: &Rig) -> Option<f64> {
    let acc = input.piston_acceleration_m_s2.as_deref()?;
    let force = &input.force_n;
    let n = force.len().min(acc.len());
    if n < 64 || force[..n].iter().chain(&acc[..n]).any(|v| !v.is_finite()) {
        return None;
    }
    let fs = input.sample_rate_hz;
    // The baseline before the trigger; a pre-trigger too short for the trigger's baseline
    // (a few samples at a low rate) has its level from the median of its first samples.
    let (f0, trig) = match crate::identify::features::trigger(&force[..n]) {
        (base, Some(trig)) if trig > base => {
            let head = &force[base..trig];
            (head.iter().sum::<f64>() / head.len() as f64, trig)
        }
        _ => {
            let mut head = force[..8].to_vec();
            head.sort_unstable_by(f64::total_cmp);
            (head[4], 0)
        }
    };
    // Smoothed over `w` samples, changes over `w` samples: the bumper's ringing (a few
    // hundred Hz) stays, the sensors' noise mostly goes.
    let w = ((fs * SMOOTH_S).round() as usize).max(1);
    let end = n.min(trig + (fs * CONTACT_WINDOW_S) as usize);
    if end < trig + 4 * w {
        return None;
    }
    let prefix = |x: &[f64]| {
        let mut c = Vec::with_capacity(end - trig + 1);
        c.push(0.0);
        let mut s = 0.0;
        for v in &x[trig..end] {
            s += v;
            c.push(s);
        }
        c
    };
    let (cf, ca) = (prefix(force), prefix(acc));
    let mean = |c: &[f64], i: usize| (c[i + w] - c[i]) / w as f64;
    let gauge = input
        .initial_gauge_pressure_pa
        .unwrap_or(rig.initial_gauge_pressure_pa);
    let preload = (gauge * rig.lower_area_m2() - rig.piston_mass_kg * GRAVITY_M_S2).max(0.0);
    let peak = force[trig..end].iter().fold(0.0f64, |m, &v| m.max(v - f0));
    let floor = preload + STOP_MARGIN * (peak - preload).max(0.0);
    let (mut sfa, mut saa) = (0.0, 0.0);
    for i in 0..=(end - trig - 2 * w) {
        let (fa, fb) = (mean(&cf, i) - f0, mean(&cf, i + w) - f0);
        if fa.min(fb) > floor {
            let da = mean(&ca, i + w) - mean(&ca, i);
            sfa += (fb - fa) * da;
            saa += da * da;
        }
    }
    (saa > 0.0 && sfa != 0.0).then(|| (sfa / saa).abs())
}

/// Checks the piston acceleration's unit against the map's rig: the piston mass the channel
/// implies ([`apparent_piston_mass`]) against the rig's M2. Outside [`ACCEL_BAND`] of it, the
/// unit whose factor brings it back (an acceleration in g read as m/s^2, one in m/s^2 scaled
/// as g, one in mm/s^2) is named; with none, the channel is said not to fit the rig. `None`
/// when the channel fits, or when the trace says too little to tell.
pub fn check_acceleration(input: &TraceInput, rig: &Rig) -> Option<InvalidField> {
    let m = apparent_piston_mass(input, rig)?;
    let m2 = rig.piston_mass_kg;
    let r = m / m2;
    if (1.0 / ACCEL_BAND..=ACCEL_BAND).contains(&r) {
        return None;
    }
    let field = "piston_acceleration_m_s2";
    let implied = format!(
        "the force and the piston acceleration together imply a piston of {m:.3} kg where the map's rig has {m2} kg (Eq. 2)"
    );
    let unit = ACCEL_UNITS
        .iter()
        .find(|(_, f, _)| (1.0 / ACCEL_BAND..=ACCEL_BAND).contains(&(r / f)));
    Some(InvalidField::new(
        field,
        match unit {
            Some((u, _, fix)) => format!(
                "{implied}: the acceleration looks like {u}; {fix} (a CSV header Acceleration (UNIT), columns=accel=COLUMN:UNIT, or the file's unit property)"
            ),
            None => format!(
                "{implied}, and no acceleration unit explains it: a different rig, or a channel that is not the piston's acceleration"
            ),
        },
    ))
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
            // The acceleration in g read as m/s^2, and the other way.
            assert_accel_units(&t, &map.rig, &format!("{imp:?}"));
        }
    }

    /// The acceleration channel: the native trace is never flagged; divided by g_n (in g,
    /// read as m/s^2) it is named g, multiplied by g_n (m/s^2 converted as if in g) named
    /// m/s^2, divided by 1000 as mm/s^2.
    fn assert_accel_units(t: &TraceInput, rig: &Rig, what: &str) -> f64 {
        const G_N: f64 = 9.806_65;
        let m = apparent_piston_mass(t, rig).unwrap_or_else(|| panic!("{what}: no estimate"));
        assert!(
            check_acceleration(t, rig).is_none(),
            "{what}: {m} kg flagged"
        );
        let scaled = |k: f64| TraceInput {
            piston_acceleration_m_s2: t
                .piston_acceleration_m_s2
                .as_ref()
                .map(|a| a.iter().map(|v| v * k).collect()),
            ..t.clone()
        };
        for (k, says) in [
            (1.0 / G_N, "looks like g read as m/s^2"),
            (G_N, "looks like m/s^2 scaled as if in g"),
            (1e3, "looks like mm/s^2 read as m/s^2"),
        ] {
            let e = check_acceleration(&scaled(k), rig)
                .unwrap_or_else(|| panic!("{what}: x{k} not flagged"));
            assert_eq!(e.field, "piston_acceleration_m_s2");
            assert!(e.message.contains(says), "{what}: x{k}: {}", e.message);
        }
        m / rig.piston_mass_kg
    }

    /// A second seeded set, at other noise levels and sampling rates (none of it seen when
    /// the band was set): the apparent piston mass stays within 25% of M2.
    #[test]
    fn the_acceleration_unit_is_named_at_every_noise_and_rate() {
        let map = reference();
        let impacts = default_impacts(60, 7_070_707);
        for (noise, rate) in [(0.01, 10_000.0), (0.03, 50_000.0), (0.02, 100_000.0)] {
            let (mut lo, mut hi) = (f64::INFINITY, 0.0f64);
            let meas = Measurement {
                sample_rate_hz: rate,
                force_noise: noise,
                acceleration_noise: noise,
                seed: 5,
                ..Measurement::default()
            };
            for (k, imp) in impacts.iter().enumerate() {
                let t = measure(&map.rig, imp, &meas, k).unwrap();
                let r = assert_accel_units(&t, &map.rig, &format!("{imp:?} {noise} {rate}"));
                (lo, hi) = (lo.min(r), hi.max(r));
            }
            eprintln!("noise {noise}, {rate} Hz: apparent piston mass / M2 {lo:.3}-{hi:.3}");
            assert!(lo > 0.75 && hi < 1.25, "{lo} {hi}");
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
