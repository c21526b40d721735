//! The linear dynamics of a measurement chain, as digital filters that approximate the analog
//! ones: a sensor's second-order resonance and the analog low-pass filters of an amplifier's
//! front end or a DAQ's anti-alias stage (Butterworth or Bessel, orders 1 to 8).
//!
//! # The method
//!
//! Every link is all-pole in the analog domain, H(s) = prod(-p_k) / prod(s - p_k):
//!
//! - **Butterworth** of order n, -3 dB at 1 rad/s: p_k = exp(j pi (2k + n - 1) / (2n)),
//!   k = 1..n;
//! - **Bessel** of order n: the roots of the reverse Bessel polynomial
//!   theta_n(s) = sum_k (2n - k)! / (2^(n-k) k! (n-k)!) s^k (found by the Aberth-Ehrlich
//!   iteration), which give a group delay of 1 s at DC, then scaled so that |H(j)| = 1/sqrt(2)
//!   (-3 dB at 1 rad/s, what "cutoff" means here for both kinds);
//! - **a sensor's resonance**, x'' + 2 zeta w x' + w^2 x = w^2 F: p = w (-zeta +- j sqrt(1 -
//!   zeta^2)) (two real poles when zeta >= 1), unit-normalised at w = 1.
//!
//! The normalised poles are scaled to the pre-warped frequency W = 2 fs tan(pi f0 / fs) (f0 the
//! cutoff or the natural frequency) and mapped by the bilinear transform z = (1 + s / 2fs) /
//! (1 - s / 2fs), each analog zero at infinity going to z = -1. Conjugate pairs give biquads,
//! a real pole a first-order section, each scaled to unit gain at DC. At f0 the digital
//! response is exactly the analog one; well below fs / 2 (a simulator's high rate) it is close
//! everywhere.
//!
//! A section is run in direct form II transposed, its state started at the steady state of
//! the first sample (the analog filter has been running long before the record starts).

use serde::{Deserialize, Serialize};

use crate::error::InvalidField;

/// The shape of an analog low-pass filter.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum FilterKind {
    /// Maximally flat magnitude.
    Butterworth,
    /// Maximally flat group delay (little overshoot).
    Bessel,
}

/// An analog low-pass filter: its kind, order and -3 dB frequency.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct LowPass {
    /// Butterworth or Bessel.
    pub kind: FilterKind,
    /// Number of poles, 1 to 8.
    pub order: u8,
    /// The -3 dB frequency (Hz), for either kind.
    pub cutoff_hz: f64,
}

/// A sensor's second-order resonance: x'' + 2 zeta w x' + w^2 x = w^2 F, w = 2 pi natural_hz.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct Resonance {
    /// Undamped natural frequency (Hz).
    pub natural_hz: f64,
    /// Damping ratio zeta (0.005 to 10).
    pub damping_ratio: f64,
}

/// Highest order of a [`LowPass`].
pub const MAX_ORDER: u8 = 8;

/// Lowest and highest frequencies (Hz) a link may have.
pub const FREQUENCY_RANGE_HZ: (f64, f64) = (1.0, 1.0e6);

fn check_frequency(field: &str, f: f64) -> Result<(), InvalidField> {
    let (lo, hi) = FREQUENCY_RANGE_HZ;
    if !(f.is_finite() && (lo..=hi).contains(&f)) {
        return Err(InvalidField::new(
            field,
            format!("got {f}, accepted: a frequency from {lo} to {hi} Hz"),
        ));
    }
    Ok(())
}

impl LowPass {
    /// Validates the filter; `at` is its JSON path (e.g. `chain.force.front_end`).
    pub fn validate(&self, at: &str) -> Result<(), InvalidField> {
        if !(1..=MAX_ORDER).contains(&self.order) {
            return Err(InvalidField::new(
                format!("{at}.order"),
                format!("got {}, accepted: 1 to {MAX_ORDER}", self.order),
            ));
        }
        check_frequency(&format!("{at}.cutoff_hz"), self.cutoff_hz)
    }

    /// The normalised analog poles (-3 dB at 1 rad/s).
    pub fn poles(&self) -> Vec<(f64, f64)> {
        match self.kind {
            FilterKind::Butterworth => butterworth_poles(self.order as usize),
            FilterKind::Bessel => bessel_poles(self.order as usize),
        }
    }

    /// The digital filter at `fs` (Hz); an error naming `at` when the cutoff is not below
    /// the Nyquist frequency.
    pub fn design(&self, fs: f64, at: &str) -> Result<Cascade, InvalidField> {
        Cascade::from_poles(
            &self.poles(),
            self.cutoff_hz,
            fs,
            &format!("{at}.cutoff_hz"),
        )
    }
}

impl Resonance {
    /// Validates the resonance; `at` is its JSON path (e.g. `chain.force.sensor`).
    pub fn validate(&self, at: &str) -> Result<(), InvalidField> {
        check_frequency(&format!("{at}.natural_hz"), self.natural_hz)?;
        let z = self.damping_ratio;
        if !(z.is_finite() && (0.005..=10.0).contains(&z)) {
            return Err(InvalidField::new(
                format!("{at}.damping_ratio"),
                format!("got {z}, accepted: 0.005 to 10"),
            ));
        }
        Ok(())
    }

    /// The normalised analog poles (w = 1).
    pub fn poles(&self) -> Vec<(f64, f64)> {
        let z = self.damping_ratio;
        if z < 1.0 {
            let w = (1.0 - z * z).sqrt();
            vec![(-z, w), (-z, -w)]
        } else {
            let r = (z * z - 1.0).sqrt();
            vec![(-z + r, 0.0), (-z - r, 0.0)]
        }
    }

    /// The digital filter at `fs` (Hz), pre-warped at the natural frequency.
    pub fn design(&self, fs: f64, at: &str) -> Result<Cascade, InvalidField> {
        Cascade::from_poles(
            &self.poles(),
            self.natural_hz,
            fs,
            &format!("{at}.natural_hz"),
        )
    }
}

/// The Butterworth poles of order `n`, -3 dB at 1 rad/s, as (re, im).
pub fn butterworth_poles(n: usize) -> Vec<(f64, f64)> {
    (1..=n)
        .map(|k| {
            let th = std::f64::consts::PI * (2 * k + n - 1) as f64 / (2 * n) as f64;
            (th.cos(), th.sin())
        })
        .collect()
}

/// Coefficients of the reverse Bessel polynomial of order `n`, lowest power first.
fn bessel_coefficients(n: usize) -> Vec<f64> {
    let fact = |k: usize| (1..=k).fold(1.0f64, |a, i| a * i as f64);
    (0..=n)
        .map(|k| fact(2 * n - k) / (2f64.powi((n - k) as i32) * fact(k) * fact(n - k)))
        .collect()
}

type C = (f64, f64);
fn cmul(a: C, b: C) -> C {
    (a.0 * b.0 - a.1 * b.1, a.0 * b.1 + a.1 * b.0)
}
fn cdiv(a: C, b: C) -> C {
    let d = b.0 * b.0 + b.1 * b.1;
    ((a.0 * b.0 + a.1 * b.1) / d, (a.1 * b.0 - a.0 * b.1) / d)
}
fn csub(a: C, b: C) -> C {
    (a.0 - b.0, a.1 - b.1)
}

/// The polynomial `c` (lowest power first) and its derivative at `z`.
fn poly_at(c: &[f64], z: C) -> (C, C) {
    let (mut p, mut d) = ((0.0, 0.0), (0.0, 0.0));
    for &a in c.iter().rev() {
        d = (cmul(d, z).0 + p.0, cmul(d, z).1 + p.1);
        p = cmul(p, z);
        p.0 += a;
    }
    (p, d)
}

/// The roots of the real polynomial `c` (lowest power first, degree >= 1) by the
/// Aberth-Ehrlich iteration.
fn roots(c: &[f64]) -> Vec<C> {
    let n = c.len() - 1;
    let lead = c[n];
    let c: Vec<f64> = c.iter().map(|a| a / lead).collect();
    let radius = 1.0 + c[..n].iter().fold(0.0f64, |a, v| a.max(v.abs()));
    let mut z: Vec<C> = (0..n)
        .map(|k| {
            let th = 2.0 * std::f64::consts::PI * (k as f64 + 0.25) / n as f64 + 0.4;
            (0.5 * radius * th.cos(), 0.5 * radius * th.sin())
        })
        .collect();
    for _ in 0..500 {
        let mut moved = 0.0f64;
        for i in 0..n {
            let (p, d) = poly_at(&c, z[i]);
            let ratio = cdiv(p, d);
            let mut s = (0.0, 0.0);
            for (j, zj) in z.iter().enumerate() {
                if j != i {
                    let q = cdiv((1.0, 0.0), csub(z[i], *zj));
                    s = (s.0 + q.0, s.1 + q.1);
                }
            }
            let w = cdiv(ratio, csub((1.0, 0.0), cmul(ratio, s)));
            z[i] = csub(z[i], w);
            moved = moved.max((w.0 * w.0 + w.1 * w.1).sqrt());
        }
        if moved < 1e-15 {
            break;
        }
    }
    z
}

/// |H(j w)|^2 of the all-pole filter with unit DC gain and poles `p`.
fn all_pole_gain2(p: &[C], w: f64) -> f64 {
    p.iter()
        .map(|&(re, im)| {
            let dc = re * re + im * im;
            let at = re * re + (w - im) * (w - im);
            dc / at
        })
        .product()
}

/// The Bessel poles of order `n`, -3 dB at 1 rad/s, as (re, im).
pub fn bessel_poles(n: usize) -> Vec<(f64, f64)> {
    let mut p = roots(&bessel_coefficients(n));
    // Clean the conjugate symmetry: a real root's imaginary part is zero.
    for z in &mut p {
        if z.1.abs() < 1e-12 {
            z.1 = 0.0;
        }
    }
    // The -3 dB frequency of the delay-normalised filter, by bisection (the gain falls
    // monotonically).
    let (mut lo, mut hi) = (1e-3, 100.0);
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if all_pole_gain2(&p, mid) > 0.5 {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    let wc = 0.5 * (lo + hi);
    p.iter().map(|&(re, im)| (re / wc, im / wc)).collect()
}

/// One second- (or first-, `b[2] = a[1] = 0`) order section, a0 = 1:
/// y = b0 x + b1 x1 + b2 x2 - a1 y1 - a2 y2.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Section {
    /// Numerator.
    pub b: [f64; 3],
    /// Denominator without its leading 1.
    pub a: [f64; 2],
}

/// A cascade of sections with unit DC gain.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Cascade {
    /// The sections, applied in order.
    pub sections: Vec<Section>,
}

impl Cascade {
    /// The digital approximation at `fs` of the all-pole analog filter whose normalised poles
    /// are `p` (conjugates paired), scaled to `f0` (Hz) with the bilinear transform pre-warped
    /// there. `field` names the frequency in the error when `f0` is not below 0.45 fs.
    pub fn from_poles(p: &[C], f0: f64, fs: f64, field: &str) -> Result<Cascade, InvalidField> {
        if !(fs.is_finite() && fs > 0.0 && f0 < 0.45 * fs) {
            return Err(InvalidField::new(
                field,
                format!(
                    "got {f0} Hz at a sampling rate of {fs} Hz, accepted: below 0.45 times the rate ({:.0} Hz)",
                    0.45 * fs
                ),
            ));
        }
        let k = 2.0 * fs;
        let big_w = k * (std::f64::consts::PI * f0 / fs).tan();
        let to_z = |(re, im): C| -> C {
            let s = (re * big_w / k, im * big_w / k);
            cdiv((1.0 + s.0, s.1), (1.0 - s.0, -s.1))
        };
        let mut sections = Vec::new();
        for &pole in p {
            let pole = if pole.1.abs() < 1e-12 {
                (pole.0, 0.0)
            } else {
                pole
            };
            if pole.1 < 0.0 {
                continue; // the conjugate of a pair taken with its upper half
            }
            let z = to_z(pole);
            if pole.1 == 0.0 {
                let g = (1.0 - z.0) / 2.0;
                sections.push(Section {
                    b: [g, g, 0.0],
                    a: [-z.0, 0.0],
                });
            } else {
                let (a1, a2) = (-2.0 * z.0, z.0 * z.0 + z.1 * z.1);
                let g = (1.0 + a1 + a2) / 4.0;
                sections.push(Section {
                    b: [g, 2.0 * g, g],
                    a: [a1, a2],
                });
            }
        }
        Ok(Cascade { sections })
    }

    /// This cascade followed by `other`.
    pub fn then(mut self, other: Cascade) -> Cascade {
        self.sections.extend(other.sections);
        self
    }

    /// True when the cascade passes its input unchanged.
    pub fn is_identity(&self) -> bool {
        self.sections.is_empty()
    }

    /// Filters `x` in place, each section started at the steady state of `x[0]`.
    pub fn apply(&self, x: &mut [f64]) {
        let Some(&x0) = x.first() else {
            return;
        };
        for s in &self.sections {
            let [b0, b1, b2] = s.b;
            let [a1, a2] = s.a;
            // Steady state for a constant input x0 (unit DC gain: the output is x0 too).
            let mut s2 = (b2 - a2) * x0;
            let mut s1 = (b1 - a1) * x0 + s2;
            for v in x.iter_mut() {
                let xi = *v;
                let y = b0 * xi + s1;
                s1 = b1 * xi - a1 * y + s2;
                s2 = b2 * xi - a2 * y;
                *v = y;
            }
        }
    }

    /// The frequency response at `f` (Hz) for the rate `fs`, as (re, im).
    pub fn response(&self, f: f64, fs: f64) -> (f64, f64) {
        let w = 2.0 * std::f64::consts::PI * f / fs;
        let z1 = (w.cos(), -w.sin()); // z^-1
        let z2 = cmul(z1, z1);
        self.sections.iter().fold((1.0, 0.0), |acc, s| {
            let num = (
                s.b[0] + s.b[1] * z1.0 + s.b[2] * z2.0,
                s.b[1] * z1.1 + s.b[2] * z2.1,
            );
            let den = (
                1.0 + s.a[0] * z1.0 + s.a[1] * z2.0,
                s.a[0] * z1.1 + s.a[1] * z2.1,
            );
            cmul(acc, cdiv(num, den))
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const FS: f64 = 200_000.0;

    fn gain(c: &Cascade, f: f64) -> f64 {
        let (re, im) = c.response(f, FS);
        (re * re + im * im).sqrt()
    }

    fn phase(c: &Cascade, f: f64) -> f64 {
        let (re, im) = c.response(f, FS);
        im.atan2(re)
    }

    fn lowpass(kind: FilterKind, order: u8, cutoff_hz: f64) -> Cascade {
        LowPass {
            kind,
            order,
            cutoff_hz,
        }
        .design(FS, "f")
        .unwrap()
    }

    #[test]
    fn every_filter_has_unit_dc_gain_and_minus_3_db_at_its_cutoff() {
        for kind in [FilterKind::Butterworth, FilterKind::Bessel] {
            for order in 1..=MAX_ORDER {
                let c = lowpass(kind, order, 1000.0);
                assert!((gain(&c, 0.0) - 1.0).abs() < 1e-12, "{kind:?} {order}");
                let db = 20.0 * gain(&c, 1000.0).log10();
                assert!((db + 3.0103).abs() < 1e-3, "{kind:?} {order}: {db} dB");
                // The step settles to the input's level.
                let mut x = vec![0.0; 4000];
                x[10..].iter_mut().for_each(|v| *v = 1.0);
                c.apply(&mut x);
                assert!((x[3999] - 1.0).abs() < 1e-6, "{kind:?} {order}");
            }
        }
    }

    #[test]
    fn butterworth_is_maximally_flat_and_rolls_off_at_its_order() {
        // |H|^2 = 1 / (1 + (f / fc)^2n) in the analog domain; at 200 kHz the warp is small
        // below a few fc.
        for order in [2u8, 4, 8] {
            let c = lowpass(FilterKind::Butterworth, order, 1000.0);
            for f in [200.0, 500.0, 2000.0, 4000.0] {
                let want = 1.0 / (1.0 + (f / 1000.0f64).powi(2 * order as i32)).sqrt();
                let got = gain(&c, f);
                assert!((got / want - 1.0).abs() < 0.02, "{order} {f}: {got} {want}");
            }
        }
    }

    #[test]
    fn bessel_poles_match_the_tables_and_its_group_delay_is_flat() {
        // Order 2: theta_2 = s^2 + 3 s + 3, roots -1.5 +- j sqrt(3)/2 (delay-normalised).
        let raw = roots(&bessel_coefficients(2));
        for (re, im) in raw {
            assert!((re + 1.5).abs() < 1e-12 && (im.abs() - 0.75f64.sqrt()).abs() < 1e-12);
        }
        // Order 4, -3 dB normalised (scipy.signal.bessel(4, 1, analog=True, norm='mag')):
        // -0.99520876 +- 1.25710574j, -1.37006783 +- 0.41024972j.
        let p = bessel_poles(4);
        for (re, im) in [(-0.99520876, 1.25710574), (-1.37006783, 0.41024972)] {
            assert!(
                p.iter()
                    .any(|z| (z.0 - re).abs() < 1e-7 && (z.1.abs() - im).abs() < 1e-7),
                "{p:?}"
            );
        }
        // Group delay, -d(phase)/dw: within 1% of its DC value up to half the cutoff for
        // order 4 (a Butterworth's varies by far more).
        let delay = |c: &Cascade, f: f64| {
            let df = 1.0;
            let mut d = phase(c, f + df) - phase(c, f - df);
            if d > std::f64::consts::PI {
                d -= 2.0 * std::f64::consts::PI;
            }
            -d / (2.0 * std::f64::consts::PI * 2.0 * df)
        };
        let bessel = lowpass(FilterKind::Bessel, 4, 1000.0);
        let d0 = delay(&bessel, 5.0);
        for f in [100.0, 250.0, 500.0] {
            let r = delay(&bessel, f) / d0;
            assert!((r - 1.0).abs() < 0.01, "bessel {f}: {r}");
        }
        let butter = lowpass(FilterKind::Butterworth, 4, 1000.0);
        let b0 = delay(&butter, 5.0);
        assert!((delay(&butter, 500.0) / b0 - 1.0).abs() > 0.05);
    }

    #[test]
    fn a_resonance_overshoots_a_step_as_the_second_order_system_does() {
        for zeta in [0.1, 0.3, 0.7] {
            let r = Resonance {
                natural_hz: 2000.0,
                damping_ratio: zeta,
            };
            let c = r.design(FS, "s").unwrap();
            let mut x = vec![0.0; 20_000];
            x[100..].iter_mut().for_each(|v| *v = 1.0);
            c.apply(&mut x);
            let peak = x.iter().copied().fold(f64::MIN, f64::max);
            let want = (-std::f64::consts::PI * zeta / (1.0 - zeta * zeta).sqrt()).exp();
            assert!(
                ((peak - 1.0) - want).abs() < 0.005,
                "zeta {zeta}: {} {want}",
                peak - 1.0
            );
            // The resonance's peak: 1 / (2 zeta sqrt(1 - zeta^2)) near the natural frequency.
            if zeta < 0.5 {
                let fr = 2000.0 * (1.0 - 2.0 * zeta * zeta).sqrt();
                let want = 1.0 / (2.0 * zeta * (1.0 - zeta * zeta).sqrt());
                assert!((gain(&c, fr) / want - 1.0).abs() < 0.01, "zeta {zeta}");
            }
        }
        // Overdamped: no overshoot, and the DC gain is 1.
        let c = Resonance {
            natural_hz: 500.0,
            damping_ratio: 2.0,
        }
        .design(FS, "s")
        .unwrap();
        let mut x = vec![1.0; 5000];
        x[0] = 0.0;
        c.apply(&mut x);
        assert!(x.iter().all(|v| *v <= 1.0 + 1e-12));
    }

    #[test]
    fn a_constant_input_passes_unchanged_from_the_first_sample() {
        let c = lowpass(FilterKind::Bessel, 5, 3000.0).then(
            Resonance {
                natural_hz: 8000.0,
                damping_ratio: 0.05,
            }
            .design(FS, "s")
            .unwrap(),
        );
        let mut x = vec![12.5; 300];
        c.apply(&mut x);
        assert!(x.iter().all(|v| (v - 12.5).abs() < 1e-9));
    }

    #[test]
    fn bad_links_are_refused_naming_the_field() {
        let f = LowPass {
            kind: FilterKind::Butterworth,
            order: 9,
            cutoff_hz: 1000.0,
        };
        assert_eq!(
            f.validate("chain.force.front_end").unwrap_err().field,
            "chain.force.front_end.order"
        );
        let f = LowPass { order: 0, ..f };
        assert!(f.validate("x").is_err());
        let f = LowPass {
            order: 2,
            cutoff_hz: f64::NAN,
            ..f
        };
        assert_eq!(f.validate("x").unwrap_err().field, "x.cutoff_hz");
        let f = LowPass {
            cutoff_hz: 30_000.0,
            ..f
        };
        assert_eq!(f.design(50_000.0, "x").unwrap_err().field, "x.cutoff_hz");
        for z in [0.0, -1.0, 11.0, f64::INFINITY] {
            let r = Resonance {
                natural_hz: 2000.0,
                damping_ratio: z,
            };
            assert_eq!(r.validate("s").unwrap_err().field, "s.damping_ratio");
        }
    }
}
