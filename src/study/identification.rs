//! Identification accuracy on held-out simulated impacts: the machinery of the seed's
//! sensitivity studies (Figs. 12-16) and of the accuracy tests.
//!
//! A held-out impact is drawn uniformly in the map's range (never on grid nodes), simulated
//! for 50 ms (the trace a lab sends for identification), and turned into what a DAQ records: a pre-trigger baseline of random length
//! (1-5 ms), a random force offset, Gaussian noise as a fraction of each channel's RMS, and,
//! optionally, another sampling rate.

use rayon::prelude::*;
use serde::Serialize;

use crate::identify::{self, Identification, IdentifyError, Options};
use crate::maps::MapFile;
pub use crate::validation::{default_impacts, measure, random_impacts, Impact, Measurement};

/// One evaluated impact.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Outcome {
    /// The truth.
    pub impact: Impact,
    /// Relative mass error |m - m_true| / m_true (None when identification failed).
    pub mass_error: Option<f64>,
    /// Relative velocity error.
    pub velocity_error: Option<f64>,
    /// Decision instant (s after onset).
    pub decision_time_s: Option<f64>,
    /// Why it failed.
    pub failure: Option<String>,
}

fn outcome(imp: &Impact, r: Result<Identification, IdentifyError>) -> Outcome {
    match r {
        Ok(id) => Outcome {
            impact: *imp,
            mass_error: Some((id.mass_kg / imp.mass_kg - 1.0).abs()),
            velocity_error: Some((id.velocity_m_s / imp.velocity_m_s - 1.0).abs()),
            decision_time_s: Some(id.decision_time_s),
            failure: None,
        },
        Err(e) => Outcome::failed(imp, e.to_string()),
    }
}

impl Outcome {
    fn failed(imp: &Impact, why: String) -> Outcome {
        Outcome {
            impact: *imp,
            mass_error: None,
            velocity_error: None,
            decision_time_s: None,
            failure: Some(why),
        }
    }
}

/// Measures and identifies every impact (in parallel).
pub fn evaluate(
    map: &MapFile,
    impacts: &[Impact],
    meas: &Measurement,
    opts: &Options,
) -> Vec<Outcome> {
    impacts
        .par_iter()
        .enumerate()
        .map(|(k, imp)| match measure(&map.rig, imp, meas, k) {
            Ok(input) => outcome(imp, identify::identify(&input, map, opts)),
            Err(e) => Outcome::failed(imp, e.to_string()),
        })
        .collect()
}

/// Mean, worst and failure count of one error column.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Stats {
    /// Mean relative error.
    pub mean: f64,
    /// Median.
    pub median: f64,
    /// 95th percentile.
    pub p95: f64,
    /// Worst.
    pub worst: f64,
    /// Impacts that could not be identified.
    pub failures: usize,
}

/// Statistics of a column of optional errors.
pub fn stats(errors: impl Iterator<Item = Option<f64>>) -> Stats {
    let mut failures = 0;
    let mut v: Vec<f64> = errors
        .filter_map(|e| {
            if e.is_none() {
                failures += 1;
            }
            e
        })
        .collect();
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        return Stats {
            mean: f64::NAN,
            median: f64::NAN,
            p95: f64::NAN,
            worst: f64::NAN,
            failures,
        };
    }
    let q = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
    Stats {
        mean: v.iter().sum::<f64>() / v.len() as f64,
        median: q(0.5),
        p95: q(0.95),
        worst: v[v.len() - 1],
        failures,
    }
}
