//! Scenario analysis of the seed's Section 4: the two stages of an impact, read from the
//! contact force (and, when present, the piston displacement).
//!
//! # Definitions
//!
//! - **Contact**: the force exceeds 0.1% of its maximum over the trace (so sensor noise
//!   and numerical dust do not count as contact). A *contact loss* is the end of a contact
//!   interval before the trace ends; a *rebound* is a loss followed by a new contact before
//!   stage B begins.
//! - **Stage B's contact** is the longest contact interval: stage-A contacts last one
//!   bumper half-period (a few ms), while in stage B the mass rides the piston for tens to
//!   hundreds of ms.
//! - **End of stage A = start of stage B** is the first trough of the force after the
//!   first peak of that interval: the instant the bumper has stopped pushing the piston
//!   ahead and the pair moves on together. If the force never dips after that peak (it
//!   rises monotonically from the impact into the gas-spring phase), stage A ends at the
//!   peak itself.
//! - Peaks are read from the force smoothed by a 5-sample centred moving average (0.1 ms at
//!   50 kHz), which removes sensor noise without moving millisecond-wide peaks.

use serde::{Deserialize, Serialize};

/// Relative threshold on the force for "in contact".
pub const CONTACT_THRESHOLD: f64 = 1e-3;

/// The scenario analysis of one trace.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Summary {
    /// Time of the first force maximum after first contact (s).
    pub first_peak_time_s: f64,
    /// Its value (N).
    pub first_peak_force_n: f64,
    /// Duration of the first force pulse: from contact to the first contact loss or the
    /// trough after the first peak, whichever comes first (s).
    pub first_peak_width_s: f64,
    /// Full width at half maximum of the first pulse (s).
    pub first_peak_fwhm_s: f64,
    /// Instants at which contact was lost (s).
    pub contact_loss_times_s: Vec<f64>,
    /// Number of rebounds in stage A.
    pub rebounds: usize,
    /// End of stage A (s).
    pub stage_a_end_s: f64,
    /// Start of stage B (s); stages are adjacent, so this equals `stage_a_end_s`.
    pub stage_b_start_s: f64,
    /// Largest force of stage A (N).
    pub stage_a_peak_force_n: f64,
    /// Largest force of stage B (N).
    pub stage_b_peak_force_n: f64,
    /// `stage_b_peak_force_n / stage_a_peak_force_n`; the identification methods need > 1.
    pub stage_ratio: f64,
    /// Time of the stage-B force peak (s).
    pub stage_b_peak_time_s: f64,
    /// Largest piston displacement (m), when the trace has it.
    pub max_stroke_m: Option<f64>,
    /// Whether the piston went past the stroke onto the bottom stop.
    pub bottomed_out: Option<bool>,
}

fn smooth5(x: &[f64]) -> Vec<f64> {
    let n = x.len();
    (0..n)
        .map(|i| {
            let lo = i.saturating_sub(2);
            let hi = (i + 3).min(n);
            x[lo..hi].iter().sum::<f64>() / (hi - lo) as f64
        })
        .collect()
}

/// Contact intervals [start, end) of sample indices where f > threshold.
pub fn contact_intervals(f: &[f64], threshold: f64) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut start = None;
    for (i, &v) in f.iter().enumerate() {
        match (start, v > threshold) {
            (None, true) => start = Some(i),
            (Some(s), false) => {
                out.push((s, i));
                start = None;
            }
            _ => {}
        }
    }
    if let Some(s) = start {
        out.push((s, f.len()));
    }
    out
}

fn first_local_max(f: &[f64], from: usize, to: usize) -> Option<usize> {
    (from.max(1)..to.saturating_sub(1)).find(|&i| f[i] >= f[i - 1] && f[i] > f[i + 1])
}

fn first_local_min(f: &[f64], from: usize, to: usize) -> Option<usize> {
    (from.max(1)..to.saturating_sub(1)).find(|&i| f[i] <= f[i - 1] && f[i] < f[i + 1])
}

fn argmax(f: &[f64], from: usize, to: usize) -> usize {
    let mut best = from;
    for i in from..to {
        if f[i] > f[best] {
            best = i;
        }
    }
    best
}

/// Analyses a trace given by its times, contact force and (optionally) piston displacement
/// and stroke. Samples before t = 0 are ignored. `None` when the trace has no contact.
pub fn analyze(
    time_s: &[f64],
    force_n: &[f64],
    piston_displacement: Option<(&[f64], f64)>,
) -> Option<Summary> {
    let start = time_s.partition_point(|&t| t < 0.0);
    let t = &time_s[start..];
    let f = smooth5(&force_n[start..]);
    let n = f.len();
    let fmax = f.iter().copied().fold(0.0, f64::max);
    if n < 5 || fmax <= 0.0 {
        return None;
    }
    let intervals = contact_intervals(&f, CONTACT_THRESHOLD * fmax);
    let (first_s, first_e) = *intervals.first()?;
    let b_idx = (0..intervals.len())
        .max_by_key(|&k| (intervals[k].1 - intervals[k].0, usize::MAX - k))
        .unwrap_or(0);
    let (bs, be) = intervals[b_idx];

    // First peak and its pulse.
    let p1 = first_local_max(&f, first_s, first_e).unwrap_or_else(|| argmax(&f, first_s, first_e));
    let trough1 = first_local_min(&f, p1, first_e);
    let pulse_end = trough1.unwrap_or(first_e.min(n - 1));
    let half = 0.5 * f[p1];
    let mut lo = p1;
    while lo > first_s && f[lo] > half {
        lo -= 1;
    }
    let mut hi = p1;
    while hi < pulse_end && f[hi] > half {
        hi += 1;
    }

    // Stage A/B boundary: first trough after the first peak of stage B's contact.
    let pb = first_local_max(&f, bs, be).unwrap_or(bs);
    let a_end = first_local_min(&f, pb, be).unwrap_or(pb);
    let a_peak = argmax(&f, 0, a_end + 1);
    let b_peak = argmax(&f, a_end, be.max(a_end + 1).min(n));

    let losses: Vec<f64> = intervals
        .iter()
        .filter(|iv| iv.1 < n)
        .map(|iv| t[iv.1])
        .collect();
    let rebounds = intervals.iter().take(b_idx).count();

    let (max_stroke_m, bottomed_out) = match piston_displacement {
        Some((u2, stroke)) => {
            let m = u2[start..]
                .iter()
                .copied()
                .fold(f64::NEG_INFINITY, f64::max);
            (Some(m), Some(m > stroke))
        }
        None => (None, None),
    };
    let stage_a_peak_force_n = f[a_peak];
    let stage_b_peak_force_n = f[b_peak];
    Some(Summary {
        first_peak_time_s: t[p1],
        first_peak_force_n: f[p1],
        first_peak_width_s: t[pulse_end] - t[first_s.saturating_sub(1)].max(0.0),
        first_peak_fwhm_s: t[hi] - t[lo],
        contact_loss_times_s: losses,
        rebounds,
        stage_a_end_s: t[a_end],
        stage_b_start_s: t[a_end],
        stage_a_peak_force_n,
        stage_b_peak_force_n,
        stage_ratio: stage_b_peak_force_n / stage_a_peak_force_n,
        stage_b_peak_time_s: t[b_peak],
        max_stroke_m,
        bottomed_out,
    })
}

/// [`analyze`] on a whole simulated trace.
pub fn analyze_trace(trace: &super::Trace, stroke_m: f64) -> Option<Summary> {
    analyze(
        &trace.time_s,
        &trace.contact_force_n,
        Some((&trace.piston_displacement_m, stroke_m)),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn synthetic_two_stage_signal() {
        // A 5 ms half-sine, a 3 ms gap (one rebound), then a second impact riding a ramp.
        let fs = 50_000.0;
        let t: Vec<f64> = (0..5000).map(|i| i as f64 / fs).collect();
        let f: Vec<f64> = t
            .iter()
            .map(|&t| {
                let pi = std::f64::consts::PI;
                if t < 0.005 {
                    1000.0 * (pi * t / 0.005).sin()
                } else if t < 0.008 {
                    0.0
                } else if t < 0.013 {
                    800.0 * (pi * (t - 0.008) / 0.005).sin() + 200.0 * (t - 0.008) / 0.005
                } else {
                    200.0 + 20_000.0 * (t - 0.013)
                }
            })
            .collect();
        let s = analyze(&t, &f, None).unwrap();
        assert_eq!(s.rebounds, 1);
        assert!((s.first_peak_time_s - 0.0025).abs() < 1e-4);
        assert!(
            (s.first_peak_width_s - 0.005).abs() < 2e-4,
            "{}",
            s.first_peak_width_s
        );
        assert!((s.contact_loss_times_s[0] - 0.005).abs() < 1e-4);
        assert!(
            (s.stage_a_end_s - 0.013).abs() < 3e-4,
            "{}",
            s.stage_a_end_s
        );
        assert!((s.stage_b_peak_force_n - (200.0 + 20_000.0 * (0.09998 - 0.013))).abs() < 5.0);
        assert!(s.stage_ratio > 1.0);
    }

    #[test]
    fn no_contact_gives_none() {
        let t: Vec<f64> = (0..100).map(|i| i as f64).collect();
        assert!(analyze(&t, &vec![0.0; 100], None).is_none());
    }
}
