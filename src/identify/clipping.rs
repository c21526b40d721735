//! Over-range channels: a converter or amplifier driven past its range holds its extreme
//! value while the signal is beyond it, so the trace shows a flat run at its maximum (or
//! minimum). A smooth pulse's top is sharp: the samples within a small tolerance of its
//! largest value are few, and how few follows from the top's curvature. The detector compares
//! the run of samples within the tolerance of the extreme with the run a parabolic top of the
//! same width would give; a clipped top is far longer.
//!
//! - **Tolerance**: the larger of twice the white-noise RMS (from the second differences) and
//!   the channel's resolution (its smallest non-zero step between neighbouring samples: one
//!   code of a quantised converter), so that equal neighbouring codes at the top of a slow
//!   peak are expected, not flagged.
//! - **Curvature**: read from the run of samples within `D` of the extreme, `D` a few percent
//!   of the pulse's height (at least [`DEPTH_TOLERANCES`] tolerances): a parabolic top of
//!   half-width `w` at depth `D` is `w sqrt(tol / D)` wide at depth `tol`.
//! - **Verdict**: clipped when the run at the tolerance holds at least [`MIN_RUN`] samples and
//!   more than [`RUN_FACTOR`] times (plus [`RUN_SLOP`] samples) what the curvature gives; or
//!   when the run of samples *equal* to the extreme does, against what the curvature gives
//!   within the smallest step between neighbouring samples near the top (an over-ranged
//!   channel holds one value; noise or a smooth top do not, unless the channel's step is as
//!   coarse as the top is flat, or the noise well above that step dithers it: then about
//!   one sample). The second catches slow tops, where the first's tolerance
//!   of twice the noise spans a long stretch of the smooth signal too.
//!
//! Pure: no I/O. The door ([`crate::service::Service::identify_on`]) decides what a clipped
//! channel means for the answer.

use super::chain::Daq;
use super::features::{self, noise_rms, FeatureConfig, TRIGGER_BASELINE};
use super::TraceInput;
use crate::error::InvalidField;

/// Fewest samples of a flat run called clipped.
pub const MIN_RUN: usize = 5;
/// How many times longer than a parabolic top's the run must be.
pub const RUN_FACTOR: f64 = 2.5;
/// Samples of slack on the expected run (quantisation and the run's ends).
pub const RUN_SLOP: f64 = 3.0;
/// The curvature depth, in tolerances (at least).
pub const DEPTH_TOLERANCES: f64 = 20.0;
/// The curvature depth, as a fraction of the pulse's height (at least).
pub const DEPTH_FRACTION: f64 = 0.05;

/// A flat run at a channel's extreme.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Clip {
    /// First sample of the run.
    pub first: usize,
    /// Last sample of the run (inclusive).
    pub last: usize,
    /// The level the channel holds (the extreme, in the channel's unit).
    pub level: f64,
    /// `true` at the maximum, `false` at the minimum.
    pub high: bool,
    /// The run a smooth top of the same curvature would give (samples); 0 for a run at a
    /// declared range.
    pub expected_run: f64,
    /// The declared converter range the run reaches (the channel's unit), if it was found
    /// there ([`at_range`]) rather than by its shape ([`detect`]).
    pub declared_range: Option<f64>,
}

impl Clip {
    /// Samples in the run.
    pub fn len(&self) -> usize {
        self.last - self.first + 1
    }

    /// Never empty (a run holds its extreme).
    pub fn is_empty(&self) -> bool {
        false
    }

    /// The run as the door words it: samples, times at `fs` and the level.
    pub fn describe(&self, fs: f64, unit: &str) -> String {
        if let Some(r) = self.declared_range {
            return format!(
                "clipped: {} samples {}..{} ({:.6}-{:.6} s) reach the declared converter range {}{r} {unit} (chain.daq): the channel was over-ranged",
                self.len(),
                self.first,
                self.last,
                self.first as f64 / fs,
                self.last as f64 / fs,
                if self.high { "+" } else { "-" },
            );
        }
        format!(
            "clipped: {} samples {}..{} ({:.6}-{:.6} s) hold its {} {:.6} {unit} (a smooth top would hold it for about {:.0}): the channel was over-ranged",
            self.len(),
            self.first,
            self.last,
            self.first as f64 / fs,
            self.last as f64 / fs,
            if self.high { "maximum" } else { "minimum" },
            self.level,
            self.expected_run.max(1.0),
        )
    }
}

/// The channel's resolution: the code step of a quantised channel (its smallest non-zero
/// step between neighbouring samples, when every step is a whole number of it), else 0.
fn resolution(x: &[f64]) -> f64 {
    let steps = || {
        x.windows(2)
            .map(|w| (w[1] - w[0]).abs())
            .filter(|d| *d > 0.0)
    };
    let q = steps().fold(f64::INFINITY, f64::min);
    if !q.is_finite() {
        return 0.0;
    }
    let whole = steps().all(|d| {
        let k = d / q;
        (k - k.round()).abs() < 1e-6 * k.max(1.0)
    });
    if whole {
        q
    } else {
        0.0
    }
}

/// The longest run of consecutive samples with `sign * x` at or above `level`, of those
/// containing a sample equal to `top` (first, last).
fn run_at(x: &[f64], sign: f64, level: f64, top: f64) -> Option<(usize, usize)> {
    let mut best: Option<(usize, usize)> = None;
    let mut i = 0;
    while i < x.len() {
        if sign * x[i] < level {
            i += 1;
            continue;
        }
        let start = i;
        let mut has_top = false;
        while i < x.len() && sign * x[i] >= level {
            has_top |= sign * x[i] == top;
            i += 1;
        }
        if has_top && best.is_none_or(|(a, b)| i - start > b - a + 1) {
            best = Some((start, i - 1));
        }
    }
    best
}

/// The flat run at the maximum of `sign * x` (`sign` 1 for the maximum of `x`, -1 for its
/// minimum), if it is longer than its top's curvature and the noise allow (see the module
/// docs). `baseline` is the resting level of `sign * x` (the pulse's height is read from it).
fn clipped_top(x: &[f64], sign: f64, baseline: f64, sigma: f64, res: f64) -> Option<Clip> {
    let top = x.iter().map(|v| sign * v).fold(f64::NEG_INFINITY, f64::max);
    let height = top - baseline;
    let tol = (2.0 * sigma)
        .max(res * (1.0 + 1e-9))
        .max(1e-12 * top.abs().max(1.0));
    if !(height.is_finite() && height > 10.0 * tol) {
        return None;
    }
    let depth = (DEPTH_TOLERANCES * tol).max(DEPTH_FRACTION * height);
    if depth >= 0.5 * height {
        return None;
    }
    let (first, last) = run_at(x, sign, top - tol, top)?;
    let run = (last - first + 1) as f64;
    if run < MIN_RUN as f64 {
        return None;
    }
    let (a, b) = run_at(x, sign, top - depth, top)?;
    let wide = (b - a + 1) as f64;
    let expected = wide * (tol / depth).sqrt();
    // A converter or amplifier holds the *same* value while over-ranged: a run of equal
    // samples is what a smooth top of the same curvature gives within one step of the
    // channel near its top (the smallest step there: a code, a file's last digit, or the
    // noise's own, which makes it about one sample).
    let equal = run_at(x, sign, top, top).map_or(0.0, |(f, l)| (l - f + 1) as f64);
    let step = smallest_step(&x[a..=b]);
    let mut expected_equal = wide * (step / depth).sqrt();
    if sigma >= step {
        // Noise above the step (a quantised channel's own rounding gives about 0.3 of it)
        // dithers the codes: neighbouring samples share one with a probability below
        // step / (2 sigma), however slow the top.
        expected_equal = expected_equal.min(1.0 / (1.0 - (step / (2.0 * sigma)).min(0.9)));
    }
    let flat = run > RUN_FACTOR * expected + RUN_SLOP;
    let held = equal >= MIN_RUN as f64 && equal > RUN_FACTOR * expected_equal + RUN_SLOP;
    (flat || held).then_some(Clip {
        first,
        last,
        level: top,
        high: true,
        expected_run: if flat { expected } else { expected_equal },
        declared_range: None,
    })
}

/// The smallest non-zero step between neighbouring samples of `x` (0 when there is none).
fn smallest_step(x: &[f64]) -> f64 {
    let q = x
        .windows(2)
        .map(|w| (w[1] - w[0]).abs())
        .filter(|d| *d > 0.0)
        .fold(f64::INFINITY, f64::min);
    if q.is_finite() {
        q
    } else {
        0.0
    }
}

/// The median of the first [`TRIGGER_BASELINE`] samples: the resting level before the pulse
/// (the trigger's own baseline).
fn baseline(x: &[f64]) -> f64 {
    let mut b = x[..TRIGGER_BASELINE.min(x.len())].to_vec();
    b.sort_unstable_by(f64::total_cmp);
    b[b.len() / 2]
}

/// A clipped channel's flat run at its maximum (and at its minimum too when `both_sides`):
/// `None` for a channel whose extremes are as sharp as a smooth signal's. Non-finite samples
/// or fewer than 16 samples: `None` (the trace's validation names those).
pub fn detect(x: &[f64], both_sides: bool) -> Option<Clip> {
    if x.len() < 16 || x.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let sigma = noise_rms(x);
    let res = resolution(x);
    let base = baseline(x);
    let high = clipped_top(x, 1.0, base, sigma, res);
    if high.is_some() || !both_sides {
        return high;
    }
    clipped_top(x, -1.0, -base, sigma, res).map(|c| Clip {
        level: -c.level,
        high: false,
        ..c
    })
}

/// How near the declared full scale a sample counts as at it: half a code (2 range / 2^bits)
/// with the converter's bits declared, else this fraction of the range.
pub const RANGE_TOLERANCE: f64 = 1e-6;

/// A channel at a declared converter range `range` (reading -range to +range; only +range
/// unless `both_sides`): the first run of samples within half a code of the full scale, the
/// earliest of either sign. A converter past its range reports its extreme code, so even one
/// sample there means the signal went beyond what was recorded. Samples *beyond* the range
/// by more than half a code contradict the declaration: an error naming `field` (the
/// declared range is the converter's full scale in the channel's reported unit, before the
/// sensitivity is undone).
pub fn at_range(
    x: &[f64],
    range: f64,
    bits: Option<u32>,
    both_sides: bool,
    field: &str,
) -> Result<Option<Clip>, InvalidField> {
    let tol = match bits {
        Some(b) => range / 2f64.powi(b as i32),
        None => RANGE_TOLERANCE * range,
    };
    let lowest = if both_sides {
        -range
    } else {
        f64::NEG_INFINITY
    };
    if let Some((i, v)) = x
        .iter()
        .enumerate()
        .find(|(_, v)| v.is_finite() && (**v > range + tol || (both_sides && **v < -range - tol)))
    {
        return Err(InvalidField::new(
            field,
            format!(
                "sample {i} reads {v}, beyond the declared full scale {range}: accepted, the converter's range in the channel's reported unit (it reads -range to +range), at least the trace's largest magnitude"
            ),
        ));
    }
    let at = |v: f64| v >= range - tol || v <= lowest + tol;
    let Some(first) = x.iter().position(|v| at(*v)) else {
        return Ok(None);
    };
    let high = x[first] > 0.0;
    let same = |v: f64| {
        if high {
            v >= range - tol
        } else {
            v <= lowest + tol
        }
    };
    let last = first + x[first..].iter().take_while(|v| same(**v)).count() - 1;
    Ok(Some(Clip {
        first,
        last,
        level: x[first],
        high,
        expected_run: 0.0,
        declared_range: Some(range),
    }))
}

/// The earlier of two runs (either may be missing): the second (the declared range's) when
/// it starts before the first ends (the same run, named by what is known of it).
fn earlier(a: Option<Clip>, b: Option<Clip>) -> Option<Clip> {
    match (a, b) {
        (Some(a), Some(b)) => Some(if b.first <= a.last { b } else { a }),
        (a, b) => a.or(b),
    }
}

/// The force field's name (what the errors name).
pub const FORCE_FIELD: &str = "force_n";
/// The acceleration field's name.
pub const ACCEL_FIELD: &str = "piston_acceleration_m_s2";

/// What the trace's clipped channels mean for its identification ([`check_trace`]).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ClipCheck {
    /// Runs past what the identification reads: excluded, each named.
    pub warnings: Vec<String>,
    /// Identify from the samples before this one (the first excluded run's start).
    pub keep: Option<usize>,
    /// The acceleration is clipped where the identification reads it: an error when the
    /// answer rests on the acceleration (the door decides).
    pub acceleration: Option<InvalidField>,
    /// The first excluded run, as the refusal names it when the samples before it give no
    /// answer (the door decides).
    pub excluded: Option<InvalidField>,
}

/// The sample the identification of `force` reads up to: the feature window's end after the
/// trigger, over the second peak's horizon (peak-to-peak reads that far), plus the margin of
/// [`features::samples_needed`]. The whole trace without a trigger.
pub fn read_until(force: &[f64], fs: f64, cfg: &FeatureConfig) -> usize {
    match features::trigger_index(force) {
        Some(t) => features::samples_needed(t, fs, &features::second_peak_config(cfg)),
        None => force.len(),
    }
}

/// Checks the force (at its maximum) and the acceleration (at both extremes) for a clipped
/// run ([`detect`]). A clipped force where the identification reads it is refused, naming
/// the channel, the samples, their times and the level; a run after what the identification
/// reads is excluded (the trace cut before it) and named in a warning. With the converter's
/// ranges declared (`daq`), a run at a range counts too ([`at_range`]), whatever its shape.
pub fn check_trace(
    input: &TraceInput,
    cfg: &FeatureConfig,
    daq: Option<&Daq>,
) -> Result<ClipCheck, InvalidField> {
    let fs = input.sample_rate_hz;
    let bits = daq.and_then(|d| d.bits);
    let force_at = match daq.and_then(|d| d.force_range_n) {
        Some(r) => at_range(&input.force_n, r, bits, false, "chain.daq.force_range_n")?,
        None => None,
    };
    let accel_at = match (
        daq.and_then(|d| d.acceleration_range_m_s2),
        input.piston_acceleration_m_s2.as_deref(),
    ) {
        (Some(r), Some(a)) => at_range(a, r, bits, true, "chain.daq.acceleration_range_m_s2")?,
        _ => None,
    };
    let end = read_until(&input.force_n, fs, cfg);
    let mut out = ClipCheck::default();
    let excluded = |field: &str, c: &Clip, unit: &str| {
        format!(
            "{field}: {}; it lies after the {end} samples the identification reads, so samples {}.. were excluded",
            c.describe(fs, unit),
            c.first
        )
    };
    if let Some(c) = earlier(detect(&input.force_n, false), force_at) {
        if c.first < end {
            return Err(InvalidField::new(
                FORCE_FIELD,
                format!(
                    "{} inside the {end} samples the identification reads: the mass and velocity cannot be read from a clipped force (record within the force channel's range)",
                    c.describe(fs, "N")
                ),
            ));
        }
        out.excluded = Some(InvalidField::new(FORCE_FIELD, c.describe(fs, "N")));
        out.warnings.push(excluded(FORCE_FIELD, &c, "N"));
        out.keep = Some(c.first);
    }
    let accel = input
        .piston_acceleration_m_s2
        .as_deref()
        .and_then(|a| detect(a, true));
    if let Some(c) = earlier(accel, accel_at) {
        if c.first < end {
            out.acceleration = Some(InvalidField::new(
                ACCEL_FIELD,
                format!(
                    "{} inside the {end} samples the identification reads (record within the accelerometer's range)",
                    c.describe(fs, "m/s^2")
                ),
            ));
        } else {
            if out.excluded.is_none() {
                out.excluded = Some(InvalidField::new(ACCEL_FIELD, c.describe(fs, "m/s^2")));
            }
            out.warnings.push(excluded(ACCEL_FIELD, &c, "m/s^2"));
            out.keep = Some(out.keep.map_or(c.first, |k| k.min(c.first)));
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// A half-sine pulse of `peak` over `width` samples after `pre` samples of baseline, with
    /// Gaussian-ish noise of `noise` (RMS) and quantised to `lsb` when it is positive.
    fn pulse(peak: f64, width: usize, noise: f64, lsb: f64, seed: u64) -> Vec<f64> {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
        let pre = 200;
        (0..pre + 2 * width)
            .map(|i| {
                let s = if (pre..pre + width).contains(&i) {
                    peak * (std::f64::consts::PI * (i - pre) as f64 / width as f64).sin()
                } else {
                    0.0
                };
                let n: f64 = (0..4).map(|_| rng.random_range(-1.0..1.0)).sum::<f64>() * 0.866;
                let v = s + noise * n;
                if lsb > 0.0 {
                    (v / lsb).round() * lsb
                } else {
                    v
                }
            })
            .collect()
    }

    #[test]
    fn smooth_pulses_are_not_clipped_noisy_or_quantised() {
        for seed in 0..40u64 {
            for width in [50, 200, 1000, 4000] {
                for (noise, lsb) in [
                    (10.0, 0.0),
                    (0.0, 0.0),
                    (0.0, 12.0),
                    (3.0, 12.0),
                    (0.0, 2.5),
                ] {
                    let x = pulse(5000.0, width, noise, lsb, seed);
                    assert_eq!(detect(&x, true), None, "w {width} n {noise} lsb {lsb}");
                }
            }
        }
    }

    #[test]
    fn clipped_pulses_are_found_with_their_run() {
        for seed in 0..40u64 {
            for width in [50, 200, 1000, 4000] {
                for frac in [0.6, 0.75, 0.9] {
                    for (noise, lsb) in [(10.0, 0.0), (0.0, 0.0), (0.0, 12.0), (3.0, 12.0)] {
                        let mut x = pulse(5000.0, width, noise, lsb, seed);
                        let level = 5000.0 * frac;
                        x.iter_mut().for_each(|v| *v = v.min(level));
                        let c = detect(&x, false)
                            .unwrap_or_else(|| panic!("w {width} f {frac} n {noise} lsb {lsb}"));
                        assert!(c.high && c.level == level);
                        // The run covers where the sine is above the level (within noise).
                        let half = (width as f64 / std::f64::consts::PI) * frac.acos();
                        assert!((c.len() as f64 - 2.0 * half).abs() < 0.2 * 2.0 * half + 4.0);
                        assert!(c.first >= 200 && c.last < 200 + width);
                    }
                }
            }
        }
    }

    #[test]
    fn the_minimum_is_checked_when_asked_and_not_otherwise() {
        let mut x: Vec<f64> = pulse(5000.0, 400, 5.0, 0.0, 7).iter().map(|v| -v).collect();
        x.iter_mut().for_each(|v| *v = v.max(-3500.0));
        let c = detect(&x, true).expect("clipped at the minimum");
        assert!(!c.high && c.level == -3500.0);
        assert_eq!(detect(&x, false), None);
        assert!(c.describe(1e4, "m/s^2").contains("clipped"));
    }

    #[test]
    fn flat_or_short_or_non_finite_channels_are_not_judged() {
        assert_eq!(detect(&[1.0; 100], true), None);
        assert_eq!(detect(&[1.0; 8], true), None);
        let mut x = pulse(5000.0, 200, 10.0, 0.0, 1);
        x[10] = f64::NAN;
        assert_eq!(detect(&x, true), None);
    }

    fn trace(force: Vec<f64>) -> TraceInput {
        TraceInput {
            sample_rate_hz: 50_000.0,
            force_n: force,
            piston_acceleration_m_s2: None,
            initial_gauge_pressure_pa: None,
        }
    }

    #[test]
    fn a_clipped_force_in_the_read_window_is_refused_and_one_after_it_cut_off() {
        let cfg = FeatureConfig::default();
        let fs = 50_000.0;
        // A clipped pulse where the identification reads: refused naming the field.
        let mut x = pulse(5000.0, 400, 5.0, 0.0, 3);
        x.iter_mut().for_each(|v| *v = v.min(4000.0));
        let e = check_trace(&trace(x), &cfg, None).unwrap_err();
        assert_eq!(e.field, FORCE_FIELD);
        assert!(e.message.contains("clipped: ") && e.message.contains("4000"));
        // A smooth first pulse, then a larger one clipped long after the window.
        let mut x = pulse(3000.0, 400, 5.0, 0.0, 4);
        let end = read_until(&x, fs, &cfg);
        x.resize(end + 3000, 0.0);
        let second = pulse(6000.0, 400, 5.0, 0.0, 5);
        for (k, v) in second.iter().enumerate().skip(200).take(400) {
            x[end + 1000 + k - 200] += v.min(4500.0);
        }
        let c = check_trace(&trace(x), &cfg, None).unwrap();
        let keep = c.keep.expect("cut before the clipped run");
        assert!(keep >= end && keep < end + 1400, "{keep} {end}");
        assert!(c.warnings[0].starts_with(FORCE_FIELD) && c.warnings[0].contains("excluded"));
        assert!(c.acceleration.is_none());
        // Whole: nothing to say.
        let c = check_trace(&trace(pulse(5000.0, 400, 5.0, 0.0, 6)), &cfg, None).unwrap();
        assert_eq!(c, ClipCheck::default());
    }

    #[test]
    fn a_declared_range_names_a_run_at_it_whatever_its_shape() {
        // A pulse whose top touches the full scale for two samples: too short for the
        // shape's criteria, but at the declared range.
        let mut x = pulse(5000.0, 400, 5.0, 0.0, 3);
        let top = x.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let range = top - 10.0;
        for v in x.iter_mut() {
            *v = v.min(range);
        }
        let c = at_range(&x, range, None, false, "f")
            .unwrap()
            .expect("at the range");
        assert_eq!(c.declared_range, Some(range));
        assert!(x[c.first..=c.last].iter().all(|v| *v == range));
        assert!(c.describe(50e3, "N").contains("declared converter range +"));
        // Below the range by more than half a code: nothing.
        let mut y = pulse(5000.0, 400, 5.0, 0.0, 3);
        let peak = y.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        assert_eq!(
            at_range(&y, peak * 1.01, Some(16), false, "f").unwrap(),
            None
        );
        // Beyond it: the declaration is named.
        y[300] = peak * 2.0;
        let e = at_range(&y, peak * 1.01, Some(16), false, "chain.daq.force_range_n").unwrap_err();
        assert_eq!(e.field, "chain.daq.force_range_n");
        // The minimum only when asked.
        let neg: Vec<f64> = x.iter().map(|v| -v).collect();
        assert_eq!(at_range(&neg, range, None, false, "f").ok().flatten(), None);
        assert!(at_range(&neg, range, None, true, "f")
            .unwrap()
            .is_some_and(|c| !c.high));
        // Through the trace check: refused inside the read window, naming the range.
        let cfg = FeatureConfig::default();
        let daq = Daq {
            force_range_n: Some(range),
            ..Daq::default()
        };
        let e = check_trace(&trace(x), &cfg, Some(&daq)).unwrap_err();
        assert_eq!(e.field, FORCE_FIELD);
        assert!(
            e.message.contains("declared converter range"),
            "{}",
            e.message
        );
    }
}
