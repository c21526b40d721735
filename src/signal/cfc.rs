//! The channel frequency class (CFC) filters of SAE J211-1 and ISO 6487: the phaseless
//! four-pole Butterworth low-pass of impact-test data.
//!
//! # The method
//!
//! SAE J211-1 (Mar 1995) Appendix C and ISO 6487 Annex A define the digital filter: a two-pole
//! Butterworth low-pass obtained by the bilinear transform with pre-warping,
//!
//! ```text
//! w_d = 2 pi CFC k,    w_a = tan(w_d T / 2),    D = 1 + sqrt(2) w_a + w_a^2
//! b0 = w_a^2 / D,  b1 = 2 b0,  b2 = b0
//! a1 = -2 (w_a^2 - 1) / D,  a2 = (-1 + sqrt(2) w_a - w_a^2) / D
//! y[i] = b0 x[i] + b1 x[i-1] + b2 x[i-2] + a1 y[i-1] + a2 y[i-2]
//! ```
//!
//! (T the sample period), run once forward and once backward over the data, so that the
//! phase shifts cancel and the magnitude is that of a four-pole filter. The two documents
//! differ only in the constant k: SAE J211-1 writes k = 2.0775 ([`Convention::SaeJ211`], the
//! default), ISO 6487 writes w_d = 2 pi CFC 1.25 (5/3), k = 25/12 = 2.0833
//! ([`Convention::Iso6487`], the one pyisomme implements). The fixtures check both against
//! pyisomme (for J211's constant, pyisomme's algorithm asked for the equivalent cutoff).
//!
//! The response is checked against the corridor of J211-1 Table 1 / Figure 1 ([`Corridor`]):
//! with either constant it holds for every class at 20, 50 and 100 kHz sampling; the
//! tightest point is F_L itself (-0.45 dB against the -0.5 dB limit, 0.05 dB of margin).
//! At 10 kHz CFC 1000 leaves it (10 x CFC is too slow a rate for that class). The corridor
//! is written here from J211-1's table and figure as this module's author knows them; check
//! it against the edition in use.
//!
//! # The ends
//!
//! A recursive filter needs a start. This module does what ISO 6487 Annex A's program does
//! (and pyisomme's `Channel.cfc(method="ISO-6487")` with it):
//!
//! 1. the data are extended at each end by `n_add = min(max(0.01 / T, 100), n - 1)` samples
//!    (10 ms, at least 100 samples, at most the data's own length less one; the count
//!    truncated to an integer), by point reflection through the end sample:
//!    `x[-1-i] = 2 x[0] - x[i+1]`, `x[n+i] = 2 x[n-1] - x[n-2-i]`;
//! 2. the forward pass starts with both output history values equal to the mean of the
//!    first 10 extended samples (the input history is the extended data itself);
//! 3. the backward pass starts the same way from the mean of the last 10 forward-filtered
//!    samples;
//! 4. the extension is dropped.
//!
//! The point reflection keeps the level and the slope at the ends, so a signal that does not
//! start at zero (an offset, a drift) does not ring at its ends. J211-1 (Sections 8.4 and 9)
//! still asks for pre- and post-event data beyond the interval of interest; a drop trace's
//! pre-trigger baseline is that.

use serde::{Deserialize, Serialize};

use crate::error::InvalidField;

/// A channel frequency class (SAE J211-1 Section 3 / ISO 6487 clause 3): the number is F_L,
/// the upper end of the ±0.5 dB pass band (Hz).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum Cfc {
    /// CFC 60 (J211-1: vehicle structure, integration to velocity/displacement).
    Cfc60,
    /// CFC 180 (J211-1: integration for velocity and displacement, structural accelerations).
    Cfc180,
    /// CFC 600 (J211-1: head, chest, pelvis accelerations; belt and rod forces).
    Cfc600,
    /// CFC 1000 (J211-1: head acceleration, load cells and rod forces).
    Cfc1000,
}

/// All classes, in increasing order.
pub const CLASSES: [Cfc; 4] = [Cfc::Cfc60, Cfc::Cfc180, Cfc::Cfc600, Cfc::Cfc1000];

/// Which document's constant in w_d = 2 pi CFC k (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum Convention {
    /// SAE J211-1 Appendix C: k = 2.0775.
    #[default]
    SaeJ211,
    /// ISO 6487 Annex A: k = 1.25 x 5/3 = 2.0833.
    Iso6487,
}

/// The frequency-response corridor of a class (SAE J211-1 Table 1 and Figure 1; ISO 6487
/// Table 1 and Figure 1). Gains in dB relative to the DC gain.
///
/// Upper limit: +0.5 dB up to F_H, then falling at 9 dB/octave until it reaches the stop
/// band level, then flat. Lower limit: -0.5 dB from 0.1 Hz up to F_L, -1 dB at F_L, falling
/// linearly in log-frequency to -4 dB at F_H, then at 24 dB/octave (no lower limit beyond).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Corridor {
    /// F_L (Hz): the end of the ±0.5 dB band (the class number).
    pub f_l_hz: f64,
    /// F_H (Hz): where the lower limit reaches -4 dB.
    pub f_h_hz: f64,
    /// F_N (Hz): the nominal -3 dB frequency (J211-1 Table 1; equal to F_H).
    pub f_n_hz: f64,
    /// The stop band's level (dB): -30 for CFC 60 and 180, -40 for CFC 600 and 1000.
    pub stop_band_db: f64,
}

impl Corridor {
    /// The upper limit of the gain at `f_hz` (dB).
    pub fn upper_db(&self, f_hz: f64) -> f64 {
        if f_hz <= self.f_h_hz {
            0.5
        } else {
            (0.5 - 9.0 * (f_hz / self.f_h_hz).log2()).max(self.stop_band_db)
        }
    }

    /// The lower limit of the gain at `f_hz` (dB); `-inf` where there is none.
    pub fn lower_db(&self, f_hz: f64) -> f64 {
        if f_hz < self.f_l_hz {
            -0.5
        } else if f_hz <= self.f_h_hz {
            let s = (f_hz / self.f_l_hz).ln() / (self.f_h_hz / self.f_l_hz).ln();
            -1.0 - 3.0 * s
        } else {
            -4.0 - 24.0 * (f_hz / self.f_h_hz).log2()
        }
    }
}

impl Cfc {
    /// The class number, F_L (Hz).
    pub fn class_hz(self) -> f64 {
        match self {
            Cfc::Cfc60 => 60.0,
            Cfc::Cfc180 => 180.0,
            Cfc::Cfc600 => 600.0,
            Cfc::Cfc1000 => 1000.0,
        }
    }

    /// The class from its number (60, 180, 600, 1000).
    pub fn from_class_hz(hz: f64) -> Result<Cfc, InvalidField> {
        CLASSES
            .into_iter()
            .find(|c| c.class_hz() == hz)
            .ok_or_else(|| {
                InvalidField::new("cfc", format!("got {hz}, accepted: 60, 180, 600 or 1000"))
            })
    }

    /// The J211-1 Table 1 corridor of this class.
    pub fn corridor(self) -> Corridor {
        let (f_h, stop) = match self {
            Cfc::Cfc60 => (100.0, -30.0),
            Cfc::Cfc180 => (300.0, -30.0),
            Cfc::Cfc600 => (1000.0, -40.0),
            Cfc::Cfc1000 => (1650.0, -40.0),
        };
        Corridor {
            f_l_hz: self.class_hz(),
            f_h_hz: f_h,
            f_n_hz: f_h,
            stop_band_db: stop,
        }
    }
}

impl Convention {
    /// The design frequency of the two-pole section, k x CFC (Hz).
    pub fn design_hz(self, cfc: Cfc) -> f64 {
        match self {
            // ISO 6487 Annex A: w_d = 2 pi CFC 1.25 5/3, written as pyisomme does (CFC / 0.6
            // x 1.25) so that the arithmetic is the same to the last bit.
            Convention::Iso6487 => cfc.class_hz() / 0.6 * 1.25,
            Convention::SaeJ211 => cfc.class_hz() * 2.0775,
        }
    }
}

/// The two-pole section's coefficients (see the module docs for the recurrence).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Coefficients {
    /// b0 = b2 = w_a^2 / D.
    pub b0: f64,
    /// b1 = 2 b0.
    pub b1: f64,
    /// b2 = b0.
    pub b2: f64,
    /// a1 = -2 (w_a^2 - 1) / D (sign: added to the output).
    pub a1: f64,
    /// a2 = (-1 + sqrt(2) w_a - w_a^2) / D.
    pub a2: f64,
}

/// The coefficients for `cfc` at `sample_rate_hz` (J211-1 Appendix C, Eqs. C2-C8).
/// The design frequency must lie below the Nyquist frequency (the bilinear pre-warp diverges
/// there): sample_rate_hz > 2 k CFC, about 4.2 CFC; J211-1 recommends far more (Section 8.4.3:
/// at least 10 times the -3 dB frequency of the data channel's own anti-alias filter).
pub fn coefficients(
    sample_rate_hz: f64,
    cfc: Cfc,
    convention: Convention,
) -> Result<Coefficients, InvalidField> {
    let fd = convention.design_hz(cfc);
    if !(sample_rate_hz.is_finite() && sample_rate_hz > 2.0 * fd) {
        return Err(InvalidField::new(
            "sample_rate_hz",
            format!(
                "got {sample_rate_hz}, accepted for CFC {}: above {:.1} Hz (twice the filter's design frequency {:.1} Hz)",
                cfc.class_hz(),
                2.0 * fd,
                fd
            ),
        ));
    }
    let dt = 1.0 / sample_rate_hz;
    let wd = 2.0 * std::f64::consts::PI * fd;
    let wa = (wd * dt / 2.0).tan();
    let s2 = std::f64::consts::SQRT_2;
    let d = 1.0 + wa * wa + s2 * wa;
    let b0 = wa * wa / d;
    Ok(Coefficients {
        b0,
        b1: 2.0 * b0,
        b2: b0,
        a1: -2.0 * (wa * wa - 1.0) / d,
        a2: (-1.0 + s2 * wa - wa * wa) / d,
    })
}

/// The steady-state gain (dB) of the forward-backward filter at `f_hz`: the amplitude ratio
/// is the two-pole section's |H|^2 = 1 / (1 + (tan(pi f T) / tan(pi f_d T))^4).
pub fn gain_db(f_hz: f64, sample_rate_hz: f64, cfc: Cfc, convention: Convention) -> f64 {
    let dt = 1.0 / sample_rate_hz;
    let r = (std::f64::consts::PI * f_hz * dt).tan()
        / (std::f64::consts::PI * convention.design_hz(cfc) * dt).tan();
    -20.0 * (1.0 + r.powi(4)).log10()
}

/// The filter's white-noise gain: the standard deviation of the filtered output per unit
/// standard deviation of white input, sqrt(sum h^2) of its impulse response (computed by
/// filtering a unit impulse 10 design periods from either end).
pub fn noise_gain(
    sample_rate_hz: f64,
    cfc: Cfc,
    convention: Convention,
) -> Result<f64, InvalidField> {
    coefficients(sample_rate_hz, cfc, convention)?;
    let half = (10.0 * sample_rate_hz / convention.design_hz(cfc)).ceil() as usize + 8;
    let mut x = vec![0.0; 2 * half + 1];
    x[half] = 1.0;
    let h = filter_with(&x, sample_rate_hz, cfc, convention)?;
    Ok(h.iter().map(|v| v * v).sum::<f64>().sqrt())
}

/// Fewest samples the filter accepts (its start needs the first 10 extended samples).
pub const MIN_SAMPLES: usize = 4;

/// [`filter_with`] in the SAE J211-1 convention (the default).
pub fn filter(x: &[f64], sample_rate_hz: f64, cfc: Cfc) -> Result<Vec<f64>, InvalidField> {
    filter_with(x, sample_rate_hz, cfc, Convention::SaeJ211)
}

/// The CFC filter of `x` sampled at `sample_rate_hz`: forward and backward two-pole passes
/// with the ends extended as the module docs say. The output has the input's length. Memory:
/// one buffer of at most 3 x the input.
pub fn filter_with(
    x: &[f64],
    sample_rate_hz: f64,
    cfc: Cfc,
    convention: Convention,
) -> Result<Vec<f64>, InvalidField> {
    let c = checked(x, "force_n", sample_rate_hz, cfc, convention)?;
    let mut tab = extended(x, sample_rate_hz);
    passes([&mut tab], &c);
    Ok(trimmed(tab, x.len(), sample_rate_hz))
}

/// [`filter`] of two channels of the same length at once (the force and the piston
/// acceleration): the same answer as two calls, in about the time of one (the two
/// recursions run side by side). `fields` name the channels in the errors.
pub fn filter_pair(
    a: &[f64],
    b: &[f64],
    sample_rate_hz: f64,
    cfc: Cfc,
    fields: [&str; 2],
) -> Result<(Vec<f64>, Vec<f64>), InvalidField> {
    let convention = Convention::SaeJ211;
    if a.len() != b.len() {
        return Err(InvalidField::new(
            fields[1],
            format!(
                "got {} samples, accepted: as many as {} ({})",
                b.len(),
                fields[0],
                a.len()
            ),
        ));
    }
    let c = checked(a, fields[0], sample_rate_hz, cfc, convention)?;
    checked(b, fields[1], sample_rate_hz, cfc, convention)?;
    let (mut ta, mut tb) = (extended(a, sample_rate_hz), extended(b, sample_rate_hz));
    passes([&mut ta, &mut tb], &c);
    let n = a.len();
    Ok((
        trimmed(ta, n, sample_rate_hz),
        trimmed(tb, n, sample_rate_hz),
    ))
}

/// The coefficients, after checking `x` (its length and finite samples, named `field`).
fn checked(
    x: &[f64],
    field: &str,
    sample_rate_hz: f64,
    cfc: Cfc,
    convention: Convention,
) -> Result<Coefficients, InvalidField> {
    let n = x.len();
    if n < MIN_SAMPLES {
        return Err(InvalidField::new(
            field,
            format!("got {n} samples, accepted for a CFC filter: at least {MIN_SAMPLES}"),
        ));
    }
    if let Some(i) = x.iter().position(|v| !v.is_finite()) {
        return Err(InvalidField::new(
            format!("{field}[{i}]"),
            "not a finite number",
        ));
    }
    coefficients(sample_rate_hz, cfc, convention)
}

/// Samples added at either end: as ISO 6487 Annex A (and pyisomme) count them, truncated,
/// not rounded.
fn added(n: usize, sample_rate_hz: f64) -> usize {
    // 0.01 / dt, not 0.01 fs: the two round differently, and the count is truncated.
    let dt = 1.0 / sample_rate_hz;
    (0.01 / dt).max(100.0).min((n - 1) as f64) as usize
}

/// `x` extended at both ends by its point reflections (the module docs).
fn extended(x: &[f64], sample_rate_hz: f64) -> Vec<f64> {
    let n = x.len();
    let n_add = added(n, sample_rate_hz);
    let mut tab = vec![0.0; n + 2 * n_add];
    tab[n_add..n_add + n].copy_from_slice(x);
    for i in 0..n_add {
        tab[n_add - i - 1] = 2.0 * x[0] - x[i + 1];
        tab[n + n_add + i] = 2.0 * x[n - 1] - x[n - i - 2];
    }
    tab
}

/// The filtered extended buffer cut back to the input's `n` samples.
fn trimmed(mut tab: Vec<f64>, n: usize, sample_rate_hz: f64) -> Vec<f64> {
    let n_add = added(n, sample_rate_hz);
    tab.truncate(n_add + n);
    tab.drain(..n_add);
    tab
}

/// The forward and the backward two-pole pass over each buffer (all of one length), in
/// place, each started from the mean of its first (last) 10 samples. The outputs are carried
/// in registers, the terms summed in the order of J211-1's equation (and pyisomme's: the poles
/// lie near 1, so another order moves a CFC 60 output at 25 kHz by 1e-5 of its range), and
/// `K` buffers run side by side.
// The sample index runs over K buffers at once: an index, not an iterator.
#[allow(clippy::needless_range_loop)]
fn passes<const K: usize>(tabs: [&mut Vec<f64>; K], c: &Coefficients) {
    let total = tabs[0].len();
    debug_assert!(tabs.iter().all(|t| t.len() == total));
    let last = total - 1;
    let step = |x: [f64; 3], y1: f64, y2: f64| {
        c.b0 * x[0] + c.b1 * x[1] + c.b2 * x[2] + c.a1 * y1 + c.a2 * y2
    };
    let mut x = [[0.0; 3]; K];
    let mut y = [[0.0; 2]; K];
    let mut tabs = tabs;
    for (k, t) in tabs.iter_mut().enumerate() {
        let y0 = t[..10].iter().sum::<f64>() / 10.0;
        x[k] = [t[1], t[0], 0.0];
        y[k] = [y0, y0];
        t[0] = y0;
        t[1] = y0;
    }
    for i in 2..=last {
        for k in 0..K {
            let xi = tabs[k][i];
            x[k] = [xi, x[k][0], x[k][1]];
            let out = step(x[k], y[k][0], y[k][1]);
            y[k] = [out, y[k][0]];
            tabs[k][i] = out;
        }
    }
    for (k, t) in tabs.iter_mut().enumerate() {
        let y0 = (0..10).map(|j| t[last - j]).sum::<f64>() / 10.0;
        x[k] = [t[last - 1], t[last], 0.0];
        y[k] = [y0, y0];
        t[last] = y0;
        t[last - 1] = y0;
    }
    for i in (0..=last - 2).rev() {
        for k in 0..K {
            let xi = tabs[k][i];
            x[k] = [xi, x[k][0], x[k][1]];
            let out = step(x[k], y[k][0], y[k][1]);
            y[k] = [out, y[k][0]];
            tabs[k][i] = out;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Deserialize)]
    struct Fixture {
        name: String,
        cfc: f64,
        sample_rate_hz: f64,
        input: Vec<f64>,
        output: Vec<f64>,
        output_sae_j211: Vec<f64>,
    }

    /// The fixtures of `scripts/make_cfc_fixtures.py`: pyisomme 1.1.0's ISO 6487 filter of 10
    /// seeded signals, with each document's constant. Same signal, same answer within 1e-9 of
    /// the signal's range.
    #[test]
    fn cfc_filter_equals_pyisomme_on_ten_seeded_signals() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/cfc");
        let mut paths: Vec<_> = std::fs::read_dir(&dir)
            .expect("fixtures directory")
            .map(|e| e.expect("entry").path())
            .filter(|p| p.extension().is_some_and(|e| e == "json"))
            .collect();
        paths.sort();
        assert_eq!(paths.len(), 10, "{paths:?}");
        for p in paths {
            let f: Fixture =
                serde_json::from_slice(&std::fs::read(&p).expect("read")).expect("json");
            let cfc = Cfc::from_class_hz(f.cfc).expect("class");
            let (lo, hi) = f
                .input
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
                    (a.min(v), b.max(v))
                });
            let range = hi - lo;
            for (conv, want) in [
                (Convention::Iso6487, &f.output),
                (Convention::SaeJ211, &f.output_sae_j211),
            ] {
                let y = filter_with(&f.input, f.sample_rate_hz, cfc, conv).expect("filter");
                assert_eq!(y.len(), want.len());
                let worst = y
                    .iter()
                    .zip(want)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0, f64::max);
                assert!(
                    worst <= 1e-9 * range,
                    "{} {conv:?}: worst difference {worst:e}, range {range}",
                    f.name
                );
            }
            // The two constants differ enough that the comparison tells them apart.
            let apart = f
                .output
                .iter()
                .zip(&f.output_sae_j211)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            assert!(apart > 1e-6 * range, "{}: {apart:e}", f.name);
        }
    }

    /// Amplitude of a sine of frequency f in y, least squares on the middle half (away from
    /// the filter's ends).
    fn amplitude(y: &[f64], f: f64, fs: f64) -> f64 {
        let n = y.len();
        let (a, b) = (n / 4, 3 * n / 4);
        let (mut ss, mut cc, mut sc, mut ys, mut yc) = (0.0, 0.0, 0.0, 0.0, 0.0);
        for (i, &v) in y.iter().enumerate().take(b).skip(a) {
            let w = 2.0 * std::f64::consts::PI * f * i as f64 / fs;
            let (s, c) = w.sin_cos();
            ss += s * s;
            cc += c * c;
            sc += s * c;
            ys += v * s;
            yc += v * c;
        }
        let det = ss * cc - sc * sc;
        let p = (ys * cc - yc * sc) / det;
        let q = (yc * ss - ys * sc) / det;
        p.hypot(q)
    }

    /// J211-1 Table 1 / Figure 1: the measured gain of filtered sines lies in each class's
    /// corridor from 0.1 F_L to 0.45 fs, and equals the closed-form response, for both
    /// constants at 20, 50 and 100 kHz. The lower limit is checked where it lies above the
    /// stop band's level: deeper attenuation is never a fault, and the bilinear transform's
    /// zero at the Nyquist frequency always crosses the -24 dB/octave line just below fs/2.
    #[test]
    fn cfc_response_stays_in_the_j211_corridor() {
        for fs in [20_000.0, 50_000.0, 100_000.0] {
            for cfc in CLASSES {
                let cor = cfc.corridor();
                for conv in [Convention::SaeJ211, Convention::Iso6487] {
                    let mut f = 0.1 * cor.f_l_hz;
                    while f < 0.45 * fs {
                        // At least 40 periods of the sine, and 20 of the filter's own on
                        // each side of the middle half, so that the start has died out.
                        let periods = (40.0 * fs / f).max(80.0 * fs / conv.design_hz(cfc));
                        let n = (periods as usize).clamp(4000, 400_000);
                        let x: Vec<f64> = (0..n)
                            .map(|i| (2.0 * std::f64::consts::PI * f * i as f64 / fs).sin())
                            .collect();
                        let y = filter_with(&x, fs, cfc, conv).expect("filter");
                        let a = amplitude(&y, f, fs);
                        let db = 20.0 * a.max(1e-300).log10();
                        let (mut lo, hi) = (cor.lower_db(f), cor.upper_db(f));
                        if lo < cor.stop_band_db {
                            lo = f64::NEG_INFINITY;
                        }
                        assert!(
                            db <= hi + 1e-9 && db >= lo - 1e-9,
                            "{cfc:?} {conv:?} at {fs} Hz: {f:.1} Hz gives {db:.3} dB, corridor [{lo:.2}, {hi:.2}]"
                        );
                        let closed = gain_db(f, fs, cfc, conv);
                        // 0.01 dB in and near the pass band; 1e-5 of the input's amplitude
                        // in the stop band (where the fit's own leakage is of that order).
                        if closed > -40.0 {
                            assert!(
                                (db - closed).abs() < 0.01,
                                "{cfc:?} {conv:?} {f:.1} Hz: {db} vs closed form {closed}"
                            );
                        }
                        let want = 10f64.powf(closed / 20.0);
                        assert!(
                            (a - want).abs() < 1e-5,
                            "{cfc:?} {conv:?} {f:.1} Hz: amplitude {a} vs closed form {want}"
                        );
                        f *= 1.25;
                    }
                }
            }
        }
    }

    /// The noise gain against the scatter of filtered white noise, and against the closed
    /// form's noise bandwidth (the integral of |H|^4 over frequency, |H|^4 the power gain of
    /// the forward-backward filter).
    #[test]
    fn cfc_noise_gain_matches_filtered_white_noise() {
        use rand::SeedableRng;
        use rand_distr::{Distribution, StandardNormal};
        let mut rng = rand_pcg::Pcg64::seed_from_u64(1);
        let fs = 50_000.0;
        let x: Vec<f64> = (0..200_000)
            .map(|_| StandardNormal.sample(&mut rng))
            .collect();
        for cfc in CLASSES {
            let y = filter(&x, fs, cfc).expect("filter");
            let mid = &y[20_000..180_000];
            let sd = (mid.iter().map(|v| v * v).sum::<f64>() / mid.len() as f64).sqrt();
            let g = noise_gain(fs, cfc, Convention::SaeJ211).expect("gain");
            assert!((sd / g - 1.0).abs() < 0.05, "{cfc:?}: {sd} vs {g}");
            // Power: integral over (0, fs/2) of 10^(gain_db / 10) df, times 2 / fs.
            let k = 20_000;
            let p: f64 = (0..k)
                .map(|i| {
                    let f = (i as f64 + 0.5) * 0.5 * fs / k as f64;
                    10f64.powf(gain_db(f, fs, cfc, Convention::SaeJ211) / 10.0)
                })
                .sum::<f64>()
                / k as f64;
            assert!(
                (p.sqrt() / g - 1.0).abs() < 0.01,
                "{cfc:?}: {} vs {g}",
                p.sqrt()
            );
        }
    }

    #[test]
    fn cfc_passes_dc_and_keeps_a_ramp_at_the_ends() {
        // The point reflection keeps level and slope: a ramp passes unchanged, ends included.
        let x: Vec<f64> = (0..500).map(|i| 3.0 + 0.01 * i as f64).collect();
        let y = filter(&x, 10_000.0, Cfc::Cfc180).expect("filter");
        let worst = y
            .iter()
            .zip(&x)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        // The passes start from a 10-sample mean, a 0.045 error that decays over the 100
        // extension samples to well under 1e-6.
        assert!(worst < 1e-6, "{worst}");
    }

    #[test]
    fn cfc_rejects_what_it_cannot_filter() {
        let e = filter(&[1.0, 2.0, 3.0], 10_000.0, Cfc::Cfc60).unwrap_err();
        assert_eq!(e.field, "force_n");
        let e = filter(&[0.0; 100], 4000.0, Cfc::Cfc1000).unwrap_err();
        assert_eq!(e.field, "sample_rate_hz");
        assert!(e.message.contains("4155"), "{}", e.message);
        let mut x = vec![0.0; 100];
        x[7] = f64::NAN;
        assert_eq!(
            filter(&x, 10_000.0, Cfc::Cfc60).unwrap_err().field,
            "force_n[7]"
        );
        assert!(Cfc::from_class_hz(100.0).is_err());
    }

    #[test]
    fn two_channels_at_once_are_filtered_as_each_alone() {
        let a: Vec<f64> = (0..3000)
            .map(|i| ((i as f64) * 0.013).sin() * 100.0 + (i % 7) as f64)
            .collect();
        let b: Vec<f64> = (0..3000)
            .map(|i| ((i as f64) * 0.0021).cos() * 3.0 - (i % 5) as f64)
            .collect();
        for cfc in [Cfc::Cfc60, Cfc::Cfc1000] {
            let (fa, fb) = filter_pair(&a, &b, 50e3, cfc, ["a", "b"]).unwrap();
            assert_eq!(fa, filter(&a, 50e3, cfc).unwrap());
            assert_eq!(fb, filter(&b, 50e3, cfc).unwrap());
        }
        let e = filter_pair(&a, &b[..10], 50e3, Cfc::Cfc60, ["a", "b"]).unwrap_err();
        assert_eq!(e.field, "b");
        let mut c = b.clone();
        c[5] = f64::NAN;
        assert_eq!(
            filter_pair(&a, &c, 50e3, Cfc::Cfc60, ["a", "b"])
                .unwrap_err()
                .field,
            "b[5]"
        );
    }
}
