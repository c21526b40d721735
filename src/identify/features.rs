//! The one feature extractor: onset detection and the features of Section 6.2, from the
//! contact force alone. Map building, batch identification and studies all call
//! [`extract`], so a map can never disagree with the extractor that reads it.
//!
//! # Steps
//!
//! 1. **Noise**: sigma = 1.4826 MAD(second differences) / sqrt(6), robust to the signal and
//!    to contact jumps; no baseline needed.
//! 2. **Offset and onset**: a DAQ trace starts with a pre-trigger baseline of unknown length
//!    and an offset. The first sample above 5% of the trace's range marks the rise; the
//!    samples ending 1 ms before it are the baseline (mean = offset). Without a baseline
//!    (fewer than 8 samples) the offset is taken as 0: the trace starts at contact.
//! 3. **First peak**: hysteresis peak detection on a centred moving average (0.2 ms): a
//!    maximum is confirmed once the force has fallen 5% of it below; the amplitude is the
//!    vertex of a least-squares parabola fitted to the raw samples within +-0.4 ms (a raw
//!    `max` of noisy samples is biased upwards by about 2-3 sigma).
//! 4. **Reference instant** t_ref: where the rising edge crosses 50% of the first peak,
//!    interpolated between samples. It is independent of where contact falls between two
//!    samples and lies above the Kelvin-Voigt force jump at contact (c V0, ~18% of the peak).
//! 5. **Window** [t_ref - lead, t_ref - lead + t_end]: force integral (Eq. 23: Y2) and its
//!    mean over `bins` equal sub-windows (the early waveform), integrated exactly on the
//!    linear interpolant of the samples; maximum force in the window (Eq. 23: Y1); second
//!    peak by the same hysteresis after the first trough.

use serde::{Deserialize, Serialize};

use super::IdentifyError;

mod extraction;

/// Options of the extractor; stored in every map so that maps and identification agree.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct FeatureConfig {
    /// t_end: length of the feature window (s).
    pub window_s: f64,
    /// How far before t_ref the window starts (s); covers the rise from contact.
    pub lead_s: f64,
    /// Number of equal sub-windows whose mean force forms the waveform features.
    pub bins: usize,
    /// Fraction of the first peak that defines t_ref on the rising edge.
    pub reference_level: f64,
}

impl Default for FeatureConfig {
    fn default() -> Self {
        FeatureConfig {
            window_s: 0.0195,
            lead_s: 0.001,
            bins: 12,
            reference_level: 0.5,
        }
    }
}

impl FeatureConfig {
    /// Validates the options.
    pub fn validate(&self) -> Result<(), crate::error::InvalidField> {
        use crate::error::InvalidField;
        if !(self.window_s.is_finite() && (0.002..=0.2).contains(&self.window_s)) {
            return Err(InvalidField::new(
                "features.window_s",
                format!("got {}, accepted: [0.002, 0.2] s", self.window_s),
            ));
        }
        if !(self.lead_s.is_finite() && (0.0..=0.005).contains(&self.lead_s)) {
            return Err(InvalidField::new(
                "features.lead_s",
                format!("got {}, accepted: [0, 0.005] s", self.lead_s),
            ));
        }
        if !(1..=64).contains(&self.bins) {
            return Err(InvalidField::new(
                "features.bins",
                format!("got {}, accepted: 1 to 64", self.bins),
            ));
        }
        if !(self.reference_level.is_finite() && (0.05..=0.95).contains(&self.reference_level)) {
            return Err(InvalidField::new(
                "features.reference_level",
                format!("got {}, accepted: [0.05, 0.95]", self.reference_level),
            ));
        }
        Ok(())
    }

    /// Names of the stored features, in map order.
    pub fn names(&self) -> Vec<String> {
        let mut v: Vec<String> = [
            "first_peak_n",
            "second_peak_n",
            "max_force_n",
            "integral_n_s",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        v.extend((0..self.bins).map(|k| format!("bin_{k}_mean_force_n")));
        v
    }

    /// Number of stored features.
    pub fn len(&self) -> usize {
        4 + self.bins
    }

    /// Always false: there are at least 5 features.
    pub fn is_empty(&self) -> bool {
        false
    }
}

/// Index of the first-peak amplitude in the feature vector.
pub const F_FIRST_PEAK: usize = 0;
/// Index of the second-peak amplitude.
pub const F_SECOND_PEAK: usize = 1;
/// Index of the maximum force in the window.
pub const F_MAX: usize = 2;
/// Index of the force integral over the window.
pub const F_INTEGRAL: usize = 3;
/// Index of the first waveform bin.
pub const F_BINS: usize = 4;

/// Which features the least-squares objective of Eq. 21 uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum FeatureSet {
    /// Section 6.2, first set: amplitudes of the first two peaks.
    Peaks,
    /// Section 6.2, second set (Eq. 23): maximum force and force integral over [0, t_end].
    MaxIntegral,
    /// Beyond the paper: the first peak and the mean force in each sub-window, i.e. the early
    /// waveform itself. Default: measurably more accurate in mass (see the study).
    #[default]
    Waveform,
}

impl FeatureSet {
    /// Whether all features share one unit (N), so that Eq. 21 can use one common scale.
    pub fn common_scale(&self) -> bool {
        matches!(self, FeatureSet::Waveform)
    }

    /// Indices into the stored feature vector.
    pub fn indices(&self, cfg: &FeatureConfig) -> Vec<usize> {
        match self {
            FeatureSet::Peaks => vec![F_FIRST_PEAK, F_SECOND_PEAK],
            FeatureSet::MaxIntegral => vec![F_MAX, F_INTEGRAL],
            FeatureSet::Waveform => std::iter::once(F_FIRST_PEAK)
                .chain(F_BINS..F_BINS + cfg.bins)
                .collect(),
        }
    }
}

/// What the extractor read from one trace. Times are seconds from the trace's first sample.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Features {
    /// Feature values in [`FeatureConfig::names`] order (NaN = not found).
    #[serde(skip)]
    pub values: Vec<f64>,
    /// Their standard deviations from the sensor noise, same order.
    #[serde(skip)]
    pub sigmas: Vec<f64>,
    /// Estimated first contact (s).
    pub onset_s: f64,
    /// t_ref (s).
    pub reference_s: f64,
    /// Feature window (s).
    pub window_start_s: f64,
    /// End of the feature window (s).
    pub window_end_s: f64,
    /// First-peak time (s).
    pub first_peak_s: f64,
    /// Second-peak time (s), if one was found and confirmed.
    pub second_peak_s: Option<f64>,
    /// When the second peak was confirmed (s).
    pub second_peak_confirmed_s: Option<f64>,
    /// Force offset removed (N).
    pub offset_n: f64,
    /// Estimated sensor noise RMS (N).
    pub noise_rms_n: f64,
    /// End of the pre-trigger baseline (samples from the first; padding included).
    pub baseline_samples: usize,
}

impl Features {
    /// When the given feature set is complete (s from the first sample).
    pub fn complete_s(&self, set: FeatureSet) -> Option<f64> {
        match set {
            FeatureSet::Peaks => self.second_peak_confirmed_s,
            _ => Some(self.window_end_s),
        }
    }
}

fn moving_average(x: &[f64], half: usize) -> Vec<f64> {
    // Centred running sum; the window shrinks at the ends.
    let n = x.len();
    let w = 2 * half + 1;
    if n < w {
        return (0..n)
            .map(|i| {
                let (lo, hi) = (i.saturating_sub(half), (i + half + 1).min(n));
                x[lo..hi].iter().sum::<f64>() / (hi - lo) as f64
            })
            .collect();
    }
    let mut out = vec![0.0; n];
    let mut sum: f64 = x[..half].iter().sum();
    for i in 0..=half {
        sum += x[i + half];
        out[i] = sum / (i + half + 1) as f64;
    }
    let full = 1.0 / w as f64;
    for i in half + 1..n - half {
        sum += x[i + half] - x[i - half - 1];
        out[i] = sum * full;
    }
    for i in (n - half).max(half + 1)..n {
        sum -= x[i - half - 1];
        out[i] = sum / (n - i + half) as f64;
    }
    out
}

/// Largest value (NaN-free input), in four independent lanes so that it vectorises.
fn fast_max(x: &[f64]) -> f64 {
    let mut m = [f64::NEG_INFINITY; 4];
    let chunks = x.chunks_exact(4);
    let rest = chunks.remainder();
    for c in chunks {
        for j in 0..4 {
            m[j] = if c[j] > m[j] { c[j] } else { m[j] };
        }
    }
    let mut best = m[0].max(m[1]).max(m[2].max(m[3]));
    for &v in rest {
        if v > best {
            best = v;
        }
    }
    best
}

/// Robust white-noise RMS from the second differences.
pub fn noise_rms(x: &[f64]) -> f64 {
    if x.len() < 3 {
        return 0.0;
    }
    let mut d: Vec<f64> = x
        .windows(3)
        .map(|w| (w[0] - 2.0 * w[1] + w[2]).abs())
        .collect();
    let mid = d.len() / 2;
    let (_, m, _) = d.select_nth_unstable_by(mid, f64::total_cmp);
    1.4826 * *m / 6f64.sqrt()
}

/// Least-squares parabola through x[c-h..=c+h]; returns (vertex position in samples, value).
pub fn fit_peak(x: &[f64], c: usize, h: usize) -> (f64, f64) {
    let lo = c.saturating_sub(h);
    let hi = (c + h).min(x.len() - 1);
    if hi - lo < 2 {
        return (c as f64, x[c]);
    }
    // Normal equations of y = a + b u + q u^2, u = i - c.
    let (mut s0, mut s1, mut s2, mut s3, mut s4) = (0.0, 0.0, 0.0, 0.0, 0.0);
    let (mut t0, mut t1, mut t2) = (0.0, 0.0, 0.0);
    for (i, &y) in x.iter().enumerate().take(hi + 1).skip(lo) {
        let u = i as f64 - c as f64;
        let u2 = u * u;
        s0 += 1.0;
        s1 += u;
        s2 += u2;
        s3 += u2 * u;
        s4 += u2 * u2;
        t0 += y;
        t1 += u * y;
        t2 += u2 * y;
    }
    let m = nalgebra::Matrix3::new(s0, s1, s2, s1, s2, s3, s2, s3, s4);
    let Some(sol) = m.lu().solve(&nalgebra::Vector3::new(t0, t1, t2)) else {
        return (c as f64, x[c]);
    };
    let (a, b, q) = (sol[0], sol[1], sol[2]);
    if q >= 0.0 {
        return (c as f64, x[c]);
    }
    let u = (-b / (2.0 * q)).clamp(-(h as f64), h as f64);
    (c as f64 + u, a + b * u + q * u * u)
}

/// Running integral of the linear interpolant of (x - offset), in sample units, so that an
/// integral between two fractional sample positions costs O(1). Before the first sample the
/// signal ramps linearly from 0 at index -1, and is 0 before that (as [`integrate_linear`]).
pub struct Cumulative<'a> {
    x: &'a [f64],
    offset: f64,
    c: Vec<f64>,
}

impl<'a> Cumulative<'a> {
    /// Prefix integrals of x - offset.
    pub fn new(x: &'a [f64], offset: f64) -> Cumulative<'a> {
        let mut c = Vec::with_capacity(x.len());
        let mut acc = 0.0;
        c.push(0.0);
        for w in x.windows(2) {
            acc += 0.5 * (w[0] + w[1]) - offset;
            c.push(acc);
        }
        Cumulative { x, offset, c }
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.x.len()
    }

    /// True without samples.
    pub fn is_empty(&self) -> bool {
        self.x.is_empty()
    }

    fn at(&self, p: f64) -> f64 {
        let n = self.x.len();
        if n < 2 {
            return 0.0;
        }
        let x = |i: usize| self.x[i] - self.offset;
        if p < 0.0 {
            let q = (1.0 + p).max(0.0);
            return -0.5 * x(0) * (1.0 - q * q);
        }
        let p = p.min((n - 1) as f64);
        let i = (p.floor() as usize).min(n - 2);
        let f = p - i as f64;
        self.c[i] + x(i) * f + 0.5 * (x(i + 1) - x(i)) * f * f
    }

    /// Integral over [a, b] in sample units.
    pub fn integral(&self, a: f64, b: f64) -> f64 {
        self.at(b) - self.at(a)
    }
}

/// Exact integral (in sample units) of the linear interpolant of x over [a, b] (fractional
/// sample indices); x is taken as 0 before the first sample.
pub fn integrate_linear(x: &[f64], a: f64, b: f64) -> f64 {
    let n = x.len();
    if n == 0 || b <= a {
        return 0.0;
    }
    let at = |p: f64| -> f64 {
        if p < 0.0 {
            // Zero before the trace; the linear ramp from 0 at -1 to x[0] at 0.
            return if p <= -1.0 { 0.0 } else { x[0] * (1.0 + p) };
        }
        let i = (p.floor() as usize).min(n - 1);
        if i + 1 >= n {
            return x[n - 1];
        }
        let f = p - i as f64;
        x[i] * (1.0 - f) + x[i + 1] * f
    };
    let mut total = 0.0;
    let mut p = a;
    while p < b {
        let next = (p.floor() + 1.0).min(b);
        total += 0.5 * (at(p) + at(next)) * (next - p);
        p = next;
    }
    total
}

/// State of the hysteresis detector.
fn next_max(s: &[f64], from: usize, hyst: f64) -> Option<(usize, usize)> {
    let mut best = from;
    for i in from..s.len() {
        if s[i] > s[best] {
            best = i;
        } else if s[i] < s[best] - hyst {
            return Some((best, i));
        }
    }
    None
}

fn next_min(s: &[f64], from: usize, hyst: f64) -> Option<(usize, usize)> {
    let mut best = from;
    for i in from..s.len() {
        if s[i] < s[best] {
            best = i;
        } else if s[i] > s[best] + hyst {
            return Some((best, i));
        }
    }
    None
}

/// Samples of baseline the causal trigger learns the level and noise from.
pub const TRIGGER_BASELINE: usize = 16;

/// Mean and trigger level of a baseline: the mean plus 10 standard deviations (plus a hair,
/// so that an exactly flat baseline triggers on any rise).
pub fn trigger_level(head: &[f64]) -> (f64, f64) {
    trigger_level_floored(head, 0.0)
}

/// [`trigger_level`] with the standard deviation taken as at least `noise_floor` (N): the
/// noise known from a longer baseline than the head (see [`trigger_floored`]).
pub fn trigger_level_floored(head: &[f64], noise_floor: f64) -> (f64, f64) {
    let (mean, sd) = crate::signal::mean_and_sd(head);
    let sd = sd.max(noise_floor);
    (mean, mean + 10.0 * sd + 1e-9 * (1.0 + mean.abs()))
}

/// The causal impact trigger: the first sample above the mean of a [`TRIGGER_BASELINE`]-sample
/// baseline by more than 10 of its standard deviations (or at all, when it is exactly flat).
/// `None` when the force never leaves its starting level.
///
/// The baseline is the first [`TRIGGER_BASELINE`] samples, except after padding: when they are
/// exactly flat (a zeroed pre-trigger, or a DAQ that pads with a constant) and the sample that
/// rises above them is followed, within [`TRIGGER_BASELINE`] samples, by one below the flat
/// value, the rise was sensor noise starting after the padding, not an impact (a contact force
/// never dips below its resting value). The baseline then restarts where the padding ends. The
/// answer depends on no sample later than `trigger + TRIGGER_BASELINE`, so a stream evaluates
/// it as the samples arrive ([`super::stream::StreamIdentifier`] does the same, step by step).
pub fn trigger_index(force: &[f64]) -> Option<usize> {
    trigger(force).1
}

/// Where the trigger's baseline starts (after any padding, see [`trigger_index`]) and the
/// trigger itself.
pub fn trigger(force: &[f64]) -> (usize, Option<usize>) {
    trigger_floored(force, 0.0)
}

/// [`trigger`] with the baseline's standard deviation taken as at least `noise_floor` (N).
/// A head of [`TRIGGER_BASELINE`] samples sees only the noise's fast part: a trace filtered
/// smooth (a CFC class) whose slow noise wanders fires on that wander well before the impact,
/// and the read range it sets then ends before the feature window. Where the noise is known
/// from a longer baseline (a declared chain's, [`crate::identify::chain`]), its scale there is
/// the floor; 0 is [`trigger`].
pub fn trigger_floored(force: &[f64], noise_floor: f64) -> (usize, Option<usize>) {
    let mut base = 0usize;
    loop {
        if force.len() <= base + TRIGGER_BASELINE {
            return (base, None);
        }
        let head = &force[base..base + TRIGGER_BASELINE];
        let (_, level) = trigger_level_floored(head, noise_floor);
        let c = head[0];
        let flat = head.iter().all(|&v| v == c);
        let Some(i) = force[base + TRIGGER_BASELINE..]
            .iter()
            .position(|&v| v > level)
            .map(|i| i + base + TRIGGER_BASELINE)
        else {
            return (base, None);
        };
        if !flat {
            return (base, Some(i));
        }
        let check_end = (i + 1 + TRIGGER_BASELINE).min(force.len());
        if !force[i + 1..check_end].iter().any(|&v| v < c) {
            return (base, Some(i));
        }
        base = padding_end(force, base, c);
    }
}

/// First index at or after `from` whose sample differs from `c`.
pub fn padding_end(force: &[f64], from: usize, c: f64) -> usize {
    force[from..]
        .iter()
        .position(|&v| v != c)
        .map_or(force.len(), |k| k + from)
}

/// How many samples from the trace start the extractor reads once the trigger fired at
/// `trigger`: up to the end of the feature window (which starts `lead` before t_ref, itself
/// within a few ms of the trigger), plus 1.5 ms for the peak fits and smoothing at its edge.
/// This is the moment the features are complete, so a stream decides then.
pub fn samples_needed(trigger: usize, fs: f64, cfg: &FeatureConfig) -> usize {
    trigger + ((cfg.lead_s + cfg.window_s + 0.0015) * fs).ceil() as usize
}

/// How far the second peak is searched for by the `peaks` feature set and by peak-to-peak
/// (s from the window start); the default window ends before some second peaks.
pub const SECOND_PEAK_HORIZON_S: f64 = 0.04;

/// `cfg` with its window stretched to [`SECOND_PEAK_HORIZON_S`].
pub fn second_peak_config(cfg: &FeatureConfig) -> FeatureConfig {
    FeatureConfig {
        window_s: cfg.window_s.max(SECOND_PEAK_HORIZON_S),
        ..*cfg
    }
}

/// Replaces the second-peak reading of `feat` by the one over the longer horizon of
/// [`second_peak_config`], when the trace reaches that far. Maps store this reading; the
/// `peaks` feature set reads traces the same way.
pub fn extend_second_peak(force: &[f64], fs: f64, cfg: &FeatureConfig, feat: &mut Features) {
    extend_second_peak_floored(force, fs, cfg, 0.0, feat);
}

/// [`extend_second_peak`] with the trigger's noise floor of [`extract_floored`].
pub fn extend_second_peak_floored(
    force: &[f64],
    fs: f64,
    cfg: &FeatureConfig,
    noise_floor: f64,
    feat: &mut Features,
) {
    if let Ok(long) = extract_floored(force, fs, &second_peak_config(cfg), noise_floor) {
        feat.values[F_SECOND_PEAK] = long.values[F_SECOND_PEAK];
        feat.sigmas[F_SECOND_PEAK] = long.sigmas[F_SECOND_PEAK];
        feat.second_peak_s = long.second_peak_s;
        feat.second_peak_confirmed_s = long.second_peak_confirmed_s;
    }
}

/// Where a second impact starts in `force`, if one does (s from the first sample): after the
/// samples the extractor read (`from`), the force (offset removed) must first stay below 2% of
/// the largest force so far for 20 ms (the first impact is over: the stream's rule for the end
/// of an impact), then rise above 20% of it. Only a batch trace can hold one; a stream reports
/// each impact in turn.
pub fn second_impact_s(force: &[f64], fs: f64, feat: &Features, from: usize) -> Option<f64> {
    let quiet_needed = (0.02 * fs).ceil() as usize;
    if force.len() < from.saturating_add(quiet_needed) {
        // Too little left after what was read for an impact to end and another to start.
        return None;
    }
    let off = feat.offset_n;
    let mut peak = force[..from.min(force.len())]
        .iter()
        .fold(0.0f64, |m, &v| m.max(v - off));
    let mut quiet = 0usize;
    let mut ended = false;
    for (i, &v) in force.iter().enumerate().skip(from) {
        let f = v - off;
        if !ended {
            peak = peak.max(f);
            quiet = if f < 0.02 * peak { quiet + 1 } else { 0 };
            ended = quiet >= quiet_needed;
        } else if f > 0.2 * peak {
            return Some(i as f64 / fs);
        }
    }
    None
}

/// How many samples of `force` [`extract_floored`] reads with `cfg` and the trigger's
/// `noise_floor` (the whole trace when the trigger never fires).
pub fn samples_read(force: &[f64], fs: f64, cfg: &FeatureConfig, noise_floor: f64) -> usize {
    read_range(force, fs, cfg, noise_floor).1
}

/// The samples [`extract`] reads: from the end of any padding (see [`trigger_index`]) to
/// [`samples_needed`] after the trigger (with its noise floor, [`trigger_floored`]).
fn read_range(force: &[f64], fs: f64, cfg: &FeatureConfig, noise_floor: f64) -> (usize, usize) {
    match trigger_floored(force, noise_floor) {
        (base, Some(t)) => (base, samples_needed(t, fs, cfg).clamp(32, force.len())),
        (base, None) => (base, force.len()),
    }
}

/// Extracts the features from a force trace sampled at `fs` Hz.
pub fn extract(force: &[f64], fs: f64, cfg: &FeatureConfig) -> Result<Features, IdentifyError> {
    extraction::extract_with(force, fs, cfg, false, 0.0)
}

/// [`extract`] with the trigger's standard deviation taken as at least `noise_floor` (N; see
/// [`trigger_floored`]): the extraction of a trace whose noise a declared chain measured on
/// a longer baseline. The features are those of a longer prefix when the floor moves the
/// trigger later, else the same.
pub fn extract_floored(
    force: &[f64],
    fs: f64,
    cfg: &FeatureConfig,
    noise_floor: f64,
) -> Result<Features, IdentifyError> {
    extraction::extract_with(force, fs, cfg, false, noise_floor)
}

/// The features a trace that ends inside the feature window already holds (the anytime
/// identification's view of a stream so far): the first peak, t_ref and the bins complete
/// before the trace ends; the other bins, the maximum, the integral and the second peak are
/// NaN. An error until the first peak is confirmed. [`Features::complete_bins`] says how
/// many bins are there.
pub fn extract_partial(
    force: &[f64],
    fs: f64,
    cfg: &FeatureConfig,
) -> Result<Features, IdentifyError> {
    extraction::extract_with(force, fs, cfg, true, 0.0)
}

impl Features {
    /// How many of the window's bins are complete (all of them for a full extraction).
    pub fn complete_bins(&self) -> usize {
        self.values
            .iter()
            .skip(F_BINS)
            .take_while(|v| v.is_finite())
            .count()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn linear_integral_is_exact_for_linear_data() {
        let x: Vec<f64> = (0..100).map(|i| 2.0 * i as f64 + 1.0).collect();
        // Integral of 2u + 1 from 3.25 to 40.5.
        let exact = (40.5f64 * 40.5 + 40.5) - (3.25 * 3.25 + 3.25);
        assert!((integrate_linear(&x, 3.25, 40.5) - exact).abs() < 1e-9);
        let c = Cumulative::new(&x, 0.0);
        assert!((c.integral(3.25, 40.5) - exact).abs() < 1e-9);
        for (a, b) in [(-3.0, 2.5), (-0.4, 0.3), (-2.0, -0.5)] {
            assert!(
                (c.integral(a, b) - integrate_linear(&x, a, b)).abs() < 1e-12,
                "[{a}, {b}]"
            );
        }
    }

    #[test]
    fn moving_average_matches_the_definition() {
        let x: Vec<f64> = (0..50).map(|i| ((i * 7919) % 13) as f64).collect();
        for n in [50usize, 7, 3] {
            let x = &x[..n];
            let m = moving_average(x, 3);
            for (i, mi) in m.iter().enumerate() {
                let (lo, hi) = (i.saturating_sub(3), (i + 4).min(n));
                let direct = x[lo..hi].iter().sum::<f64>() / (hi - lo) as f64;
                assert!((mi - direct).abs() < 1e-12, "{n}: {i}");
            }
        }
    }

    #[test]
    fn parabola_fit_recovers_the_vertex() {
        let x: Vec<f64> = (0..50)
            .map(|i| 100.0 - 0.5 * (i as f64 - 20.3).powi(2))
            .collect();
        let (pos, val) = fit_peak(&x, 20, 6);
        assert!((pos - 20.3).abs() < 1e-9 && (val - 100.0).abs() < 1e-9);
    }

    #[test]
    fn noise_estimate_ignores_a_smooth_signal() {
        use rand::SeedableRng;
        use rand_distr::{Distribution, StandardNormal};
        let mut rng = rand_pcg::Pcg64::seed_from_u64(1);
        let x: Vec<f64> = (0..5000)
            .map(|i| {
                1000.0 * (i as f64 * 0.01).sin()
                    + 3.0 * {
                        let z: f64 = StandardNormal.sample(&mut rng);
                        z
                    }
            })
            .collect();
        let s = noise_rms(&x);
        assert!((s / 3.0 - 1.0).abs() < 0.08, "{s}");
    }
}
