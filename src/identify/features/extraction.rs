//! The extractor's steps (see the parent module's "Steps"): [`extract_with`] reads the trace
//! ([`Reading::new`]), finds the baseline ([`Baseline`]), the first peak ([`FirstPeak`]) and
//! the window ([`Window`]), then computes the full window's features ([`full_features`]) or
//! those of a trace that ends inside it ([`partial_features`]).

use super::{
    fast_max, fit_peak, moving_average, next_max, next_min, noise_rms, read_range, Cumulative,
    FeatureConfig, Features, F_SECOND_PEAK,
};
use crate::identify::IdentifyError;

/// The features of `force` sampled at `fs` Hz; with `partial`, those of a trace that may end
/// inside the window.
pub(super) fn extract_with(
    force: &[f64],
    fs: f64,
    cfg: &FeatureConfig,
    partial: bool,
    noise_floor: f64,
) -> Result<Features, IdentifyError> {
    let mut reading = Reading::new(force, fs, cfg, noise_floor)?;
    let base = Baseline::find(&reading)?;
    let s = base.remove_offset(std::mem::take(&mut reading.s_raw));
    let peak = FirstPeak::find(&reading, &base, &s)?;
    let win = Window::find(&reading, &base, &peak, &s, cfg);
    let n = reading.force.len();
    if partial && win.end_idx > (n - 1) as f64 {
        return Ok(partial_features(&reading, &base, &peak, &win, cfg));
    }
    if win.end_idx > (n - 1) as f64 {
        let dt = reading.dt;
        return Err(IdentifyError::TooShort(format!(
            "the trace ends {:.2} ms after the impact onset; the features need {:.2} ms",
            (n - 1 - win.onset_idx) as f64 * dt * 1e3,
            (win.end_idx - win.onset_idx as f64) * dt * 1e3
        )));
    }
    Ok(full_features(&reading, &base, &peak, &win, &s, cfg))
}

/// Step 0: the samples the extractor reads, smoothed. Only the samples up to
/// `samples_needed` after the causal trigger are ever looked at, so the features of a trace
/// are those of its prefix: a stream that has delivered that many samples gets exactly the
/// batch answer.
struct Reading<'a> {
    /// The raw samples read: after any padding, up to the end of the read range.
    force: &'a [f64],
    /// Sampling rate (Hz).
    fs: f64,
    /// Sampling interval (s): 1 / fs.
    dt: f64,
    /// Time of `force[0]` from the trace's first sample (s): times count from there.
    t0: f64,
    /// Padding samples skipped at the start.
    pad: usize,
    /// The centred moving average (0.2 ms) of `force`; taken once the baseline is known.
    s_raw: Vec<f64>,
    /// Mean of the first 8 smoothed samples.
    head: f64,
    /// Largest smoothed sample.
    top: f64,
}

impl<'a> Reading<'a> {
    /// Reads `force` (at least 32 samples; the trigger's `noise_floor` of
    /// [`super::trigger_floored`]); refuses a recording that starts in contact.
    fn new(
        force: &'a [f64],
        fs: f64,
        cfg: &FeatureConfig,
        noise_floor: f64,
    ) -> Result<Reading<'a>, IdentifyError> {
        let n = force.len();
        let dt = 1.0 / fs;
        if n < 32 {
            return Err(IdentifyError::TooShort(format!(
                "{n} samples; at least 32 are needed"
            )));
        }
        let half_smooth = ((1e-4 * fs).round() as usize).max(1);
        let (pad, limit) = read_range(force, fs, cfg, noise_floor);
        // Padding (exact constant samples before the recorded baseline) carries no
        // information on the offset or the noise: the extractor reads from its end. Times
        // stay counted from the trace's first sample.
        let pad = if limit - pad >= 32 { pad } else { 0 };
        let force = &force[pad..limit];
        let t0 = pad as f64 * dt;
        let s_raw = moving_average(force, half_smooth);
        let head = s_raw[..8].iter().sum::<f64>() / 8.0;
        let top = fast_max(&s_raw);
        // A recording that starts in contact: the first sample already stands well above the
        // lowest force the window reaches, so there is no baseline before the impact and
        // neither its onset nor the force's offset can be known.
        let low = force.iter().copied().fold(f64::INFINITY, f64::min);
        if (force[0] - low) > 0.1 * (top - low) && top > low {
            return Err(IdentifyError::OnsetMissed(format!(
                "the trace starts {:.0}% of the way up to the first peak: the recording began after contact; record a pre-trigger baseline (1 ms or more) before the impact",
                100.0 * (force[0] - low) / (top - low)
            )));
        }
        Ok(Reading {
            force,
            fs,
            dt,
            t0,
            pad,
            s_raw,
            head,
            top,
        })
    }
}

/// Step 2: offset and noise from the pre-trigger baseline.
struct Baseline {
    /// First smoothed sample above 5% of the trace's range.
    rise: usize,
    /// Baseline samples: those ending 0.25 ms before the rise.
    samples: usize,
    /// Mean of the baseline (0 with fewer than 8 samples: the trace starts at contact).
    offset: f64,
    /// Noise RMS: the baseline's scatter with 32 samples or more, else step 1's estimate.
    sigma: f64,
}

impl Baseline {
    /// Finds the baseline; an error when the force never rises clearly above its noise.
    fn find(r: &Reading) -> Result<Baseline, IdentifyError> {
        let range = r.top - r.head;
        let rise = r
            .s_raw
            .iter()
            .position(|&v| v > r.head + 0.05 * range)
            .unwrap_or(0);
        let guard = ((2.5e-4 * r.fs).round() as usize).max(2);
        let baseline = rise.saturating_sub(guard);
        let force = r.force;
        let offset = if baseline >= 8 {
            force[..baseline].iter().sum::<f64>() / baseline as f64
        } else {
            0.0
        };
        // Noise: the baseline's own scatter when there are enough samples, else the robust
        // estimate from second differences.
        let sigma = if baseline >= 32 {
            let var = force[..baseline]
                .iter()
                .map(|v| (v - offset) * (v - offset))
                .sum::<f64>()
                / (baseline - 1) as f64;
            var.sqrt()
        } else {
            noise_rms(force)
        };
        if range.is_nan() || range <= 8.0 * sigma || range <= 0.0 {
            return Err(IdentifyError::NoImpact(
                "the force never rises clearly above its noise".into(),
            ));
        }
        Ok(Baseline {
            rise,
            samples: baseline,
            offset,
            sigma,
        })
    }

    /// The smoothed force with the offset removed.
    fn remove_offset(&self, mut s: Vec<f64>) -> Vec<f64> {
        for v in s.iter_mut() {
            *v -= self.offset;
        }
        s
    }

    /// The hysteresis of the peak detector for a peak of `peak` N: 5% of it, at least 8 sigma
    /// (step 3).
    fn hysteresis(&self, peak: f64) -> f64 {
        0.05 * peak.abs().max(8.0 * self.sigma)
    }

    /// The baseline samples from the trace's first sample (padding included), 0 without one.
    fn samples_from_start(&self, pad: usize) -> usize {
        if self.samples >= 8 {
            pad + self.samples
        } else {
            0
        }
    }
}

/// The vertex of the parabola fitted to the raw samples within `h` of `c`, offset removed.
fn fit(r: &Reading, base: &Baseline, c: usize, h: usize) -> (f64, f64) {
    let (pos, val) = fit_peak(r.force, c, h);
    (pos, val - base.offset)
}

/// Step 3: the first peak (hysteresis on the smoothed force, parabola on the raw samples).
struct FirstPeak {
    /// Sample of the smoothed maximum.
    idx: usize,
    /// Sample where the fall below it confirmed it.
    confirm: usize,
    /// Vertex position of the fitted parabola (samples).
    pos: f64,
    /// Vertex value, offset removed (N).
    value: f64,
    /// Half width of the parabola fit (samples, 0.4 ms).
    fit_half: usize,
}

impl FirstPeak {
    fn find(r: &Reading, base: &Baseline, s: &[f64]) -> Result<FirstPeak, IdentifyError> {
        let (p1_guess, _) = next_max(s, base.rise, base.hysteresis(r.top - base.offset))
            .ok_or_else(|| {
                IdentifyError::TooShort(
                    "the trace ends before the first force peak is complete".into(),
                )
            })?;
        // Refine the hysteresis with the first peak's own amplitude.
        let (idx, confirm) =
            next_max(s, base.rise, base.hysteresis(s[p1_guess])).unwrap_or((p1_guess, p1_guess));
        let fit_half = ((4e-4 * r.fs).round() as usize).max(2);
        let (pos, value) = fit(r, base, idx, fit_half);
        if value <= 0.0 {
            return Err(IdentifyError::NoImpact("no positive force peak".into()));
        }
        Ok(FirstPeak {
            idx,
            confirm,
            pos,
            value,
            fit_half,
        })
    }

    /// The standard deviation of a fitted peak's amplitude (a parabola over `2 fit_half + 1`
    /// samples).
    fn sigma(&self, base: &Baseline) -> f64 {
        let fit_n = (2 * self.fit_half + 1) as f64;
        base.sigma * (2.25 / fit_n).sqrt()
    }
}

/// Steps 4-5: t_ref, the onset and the window (all in fractional samples of the reading).
struct Window {
    /// Onset: where the smoothed force falls back to the noise floor before t_ref.
    onset_idx: usize,
    /// t_ref: the rising edge crossing `reference_level` times the first peak, interpolated.
    t_ref_idx: f64,
    /// Window start: t_ref - lead.
    start_idx: f64,
    /// Window end: the start plus `window_s`.
    end_idx: f64,
}

impl Window {
    fn find(
        r: &Reading,
        base: &Baseline,
        p1: &FirstPeak,
        s: &[f64],
        cfg: &FeatureConfig,
    ) -> Window {
        let fs = r.fs;
        // t_ref: the rising edge crossing reference_level * p1 (smoothed, interpolated).
        let level = cfg.reference_level * p1.value;
        let mut k = p1.idx;
        while k > 0 && s[k] > level {
            k -= 1;
        }
        let t_ref_idx = if s[k + 1] != s[k] {
            k as f64 + (level - s[k]) / (s[k + 1] - s[k])
        } else {
            k as f64
        };
        // Onset: walk back to the noise floor.
        let floor = (3.0 * base.sigma).max(0.02 * p1.value);
        let mut o = k;
        while o > 0 && s[o] > floor {
            o -= 1;
        }
        let start_idx = t_ref_idx - cfg.lead_s * fs;
        let end_idx = start_idx + cfg.window_s * fs;
        Window {
            onset_idx: o,
            t_ref_idx,
            start_idx,
            end_idx,
        }
    }
}

/// Step 5 on a trace that holds the whole window: the integral (Eq. 23: Y2), the bins, the
/// maximum force (Eq. 23: Y1) and the second peak.
fn full_features(
    r: &Reading,
    base: &Baseline,
    p1: &FirstPeak,
    win: &Window,
    s: &[f64],
    cfg: &FeatureConfig,
) -> Features {
    let (n, dt, offset, sigma) = (r.force.len(), r.dt, base.offset, base.sigma);
    let (start_idx, end_idx) = (win.start_idx, win.end_idx);
    let cum = Cumulative::new(&r.force[..(end_idx.ceil() as usize + 2).min(n)], offset);
    let integral = cum.integral(start_idx, end_idx) * dt;
    let bin_len = (end_idx - start_idx) / cfg.bins as f64;
    let bins: Vec<f64> = (0..cfg.bins)
        .map(|b| {
            let a = start_idx + b as f64 * bin_len;
            cum.integral(a, a + bin_len) / bin_len
        })
        .collect();
    let second = second_peak(r, base, p1, s);
    let fmax = window_max(p1, win, second, s);

    let bin_samples = bin_len.max(1.0);
    let mut values = vec![p1.value, f64::NAN, fmax, integral];
    let mut sigmas = vec![
        p1.sigma(base),
        p1.sigma(base),
        p1.sigma(base),
        sigma * dt * (end_idx - start_idx).sqrt(),
    ];
    if let Some((_, val, _)) = second {
        values[F_SECOND_PEAK] = val;
    }
    values.extend_from_slice(&bins);
    sigmas.extend(std::iter::repeat_n(sigma / bin_samples.sqrt(), cfg.bins));
    let t0 = r.t0;
    Features {
        values,
        sigmas,
        onset_s: t0 + win.onset_idx as f64 * dt,
        reference_s: t0 + win.t_ref_idx * dt,
        window_start_s: t0 + start_idx * dt,
        window_end_s: t0 + end_idx * dt,
        first_peak_s: t0 + p1.pos * dt,
        second_peak_s: second.map(|(p, _, _)| t0 + p * dt),
        second_peak_confirmed_s: second.map(|(_, _, c)| t0 + c * dt),
        offset_n: offset,
        noise_rms_n: sigma,
        baseline_samples: base.samples_from_start(r.pad),
    }
}

/// The second peak: the trough after the first, then the next confirmed maximum, as
/// (vertex position, value, confirmation sample).
fn second_peak(r: &Reading, base: &Baseline, p1: &FirstPeak, s: &[f64]) -> Option<(f64, f64, f64)> {
    let hyst = base.hysteresis(p1.value);
    let (_, tr_confirm) = next_min(s, p1.confirm.max(p1.idx), hyst)?;
    let (p2_idx, p2_confirm) = next_max(s, tr_confirm, hyst)?;
    let (pos, val) = fit(r, base, p2_idx, p1.fit_half);
    Some((pos, val, (p2_confirm.max(p2_idx + p1.fit_half)) as f64))
}

/// Maximum force within the window (Eq. 23: Y1): the larger fitted peak inside it, else the
/// smoothed maximum when that is more than 2% above.
fn window_max(p1: &FirstPeak, win: &Window, second: Option<(f64, f64, f64)>, s: &[f64]) -> f64 {
    let mut fmax = p1.value;
    if let Some((pos, val, _)) = second {
        if pos <= win.end_idx && val > fmax {
            fmax = val;
        }
    }
    let n = s.len();
    let lo = win.start_idx.max(0.0).ceil() as usize;
    let hi = (win.end_idx.floor() as usize).min(n - 1);
    let smax = fast_max(&s[lo..=hi]);
    if smax > fmax * 1.02 {
        fmax = smax;
    }
    fmax
}

/// The features of a trace that ends inside the window (see [`super::extract_partial`]):
/// the first peak, t_ref and the complete bins; the rest NaN.
fn partial_features(
    r: &Reading,
    base: &Baseline,
    p1: &FirstPeak,
    win: &Window,
    cfg: &FeatureConfig,
) -> Features {
    let (n, dt, t0, sigma) = (r.force.len(), r.dt, r.t0, base.sigma);
    let start_idx = win.start_idx;
    let end_idx = win.end_idx;
    let bin_len = (end_idx - start_idx) / cfg.bins as f64;
    // A bin is complete when the trace holds the sample after its end (the integral's
    // linear interpolation reads it).
    let last = (n - 1) as f64 - 1.0;
    let cum = Cumulative::new(r.force, base.offset);
    let bins: Vec<f64> = (0..cfg.bins)
        .map(|b| {
            let a = start_idx + b as f64 * bin_len;
            if a + bin_len <= last && a >= 0.0 {
                cum.integral(a, a + bin_len) / bin_len
            } else {
                f64::NAN
            }
        })
        .collect();
    // Complete bins form a prefix: a NaN bin ends the prefix.
    let k = bins.iter().take_while(|v| v.is_finite()).count();
    let bins: Vec<f64> = bins
        .iter()
        .enumerate()
        .map(|(i, &v)| if i < k { v } else { f64::NAN })
        .collect();
    let bin_samples = bin_len.max(1.0);
    let mut values = vec![p1.value, f64::NAN, f64::NAN, f64::NAN];
    let mut sigmas = vec![p1.sigma(base), f64::NAN, f64::NAN, f64::NAN];
    values.extend_from_slice(&bins);
    sigmas.extend(std::iter::repeat_n(sigma / bin_samples.sqrt(), cfg.bins));
    Features {
        values,
        sigmas,
        onset_s: t0 + win.onset_idx as f64 * dt,
        reference_s: t0 + win.t_ref_idx * dt,
        window_start_s: t0 + start_idx * dt,
        window_end_s: t0 + (start_idx + k as f64 * bin_len) * dt,
        first_peak_s: t0 + p1.pos * dt,
        second_peak_s: None,
        second_peak_confirmed_s: None,
        offset_n: base.offset,
        noise_rms_n: sigma,
        baseline_samples: base.samples_from_start(r.pad),
    }
}
