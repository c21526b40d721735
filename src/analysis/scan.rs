//! The one pass over the force from contact that the impact analysis reads everything
//! from: the cumulative trapezoids (velocity, deflection, energy), the end of contact, the
//! peak and the largest deflection ([`scan`]).

use crate::error::InvalidField;
use crate::rig::GRAVITY_M_S2;

use super::impact::Grad;

/// The force's running sums at one sample `k`: X_k = x_0 + ... + x_k of the force as given
/// (before its offset is subtracted) and Y_k = X_0 + ... + X_k. Every history at `k` follows
/// from them in closed form ([`Histories::integrals`]).
#[derive(Clone, Copy)]
pub(super) struct Sums {
    k: usize,
    x: f64,
    y: f64,
}

/// The histories from the contact sample: the force less its offset, its trapezoid integrals
/// I (impulse) and J (impulse's integral), and from them the velocity, deflection and energy
/// (see the module docs for the equations), at the samples the scan kept (the peak, the
/// largest deflection, the end of contact) or at every sample when the curves are wanted.
pub(super) struct Histories<'a> {
    /// The force from contact on, before the offset is subtracted.
    pub(super) force: &'a [f64],
    pub(super) offset: f64,
    pub(super) dt: f64,
    pub(super) m: f64,
    pub(super) v0: f64,
    /// The running sums at every sample (curves wanted), else empty.
    every: Vec<(f64, f64)>,
    /// The running sums at the samples kept.
    kept: Vec<Sums>,
}

impl<'a> Histories<'a> {
    /// No sums kept yet; room for every sample's when `curves`.
    fn new(force: &'a [f64], offset: f64, dt: f64, (m, v0): (f64, f64), curves: bool) -> Self {
        Histories {
            force,
            offset,
            dt,
            m,
            v0,
            every: Vec::with_capacity(if curves { force.len() } else { 0 }),
            kept: Vec::with_capacity(3),
        }
    }

    /// The trapezoid integrals (I_k, J_k) of the force less its offset, from the running
    /// sums: with S_k = X_k - (k + 1) o and f_i = x_i - o, I_k = c (2 S_k - f_0 - f_k) and
    /// J_k = c (2 Q_k - I_k), Q_k = I_0 + ... + I_k = c (2 (S_0 + ... + S_k) - (k + 1) f_0 - S_k),
    /// where S_0 + ... + S_k = Y_k - o (k + 1)(k + 2) / 2 and c = dt / 2.
    pub(super) fn integrals(&self, k: usize) -> (f64, f64) {
        let sums = match self.every.get(k) {
            Some(&(x, y)) => Sums { k, x, y },
            None => *self
                .kept
                .iter()
                .find(|s| s.k == k)
                .expect("the scan keeps the sums of every sample it reports"),
        };
        self.integrals_at(sums)
    }

    /// [`Histories::integrals`] from the sums at one sample.
    fn integrals_at(&self, sums: Sums) -> (f64, f64) {
        let Sums { k, x, y } = sums;
        let (o, c, kf) = (self.offset, 0.5 * self.dt, k as f64);
        let (f0, fk) = (self.force[0] - o, self.force[k] - o);
        let s = x - (kf + 1.0) * o;
        let i = c * (2.0 * s - f0 - fk);
        let sum_s = y - o * (kf + 1.0) * (kf + 2.0) / 2.0;
        let q = c * (2.0 * sum_s - (kf + 1.0) * f0 - s);
        (i, c * (2.0 * q - i))
    }

    /// The deflection at the sample of `sums`.
    fn defl_at(&self, sums: Sums) -> f64 {
        let (g, t) = (GRAVITY_M_S2, self.t(sums.k));
        self.v0 * t + 0.5 * g * t * t - self.integrals_at(sums).1 / self.m
    }

    /// The impulse I_k at sample `k`.
    pub(super) fn impulse(&self, k: usize) -> f64 {
        self.integrals(k).0
    }

    /// The force used at sample `k` (its offset subtracted).
    pub(super) fn f(&self, k: usize) -> f64 {
        self.force[k] - self.offset
    }

    /// Time since contact of sample `k`.
    pub(super) fn t(&self, k: usize) -> f64 {
        k as f64 * self.dt
    }

    /// Velocity at sample `k`.
    pub(super) fn vel(&self, k: usize) -> f64 {
        self.v0 + GRAVITY_M_S2 * self.t(k) - self.impulse(k) / self.m
    }

    /// Deflection at sample `k`.
    pub(super) fn defl(&self, k: usize) -> f64 {
        let (g, t) = (GRAVITY_M_S2, self.t(k));
        self.v0 * t + 0.5 * g * t * t - self.integrals(k).1 / self.m
    }

    /// The gradient of the deflection at sample `k`.
    pub(super) fn grad_defl(&self, k: usize) -> Grad {
        let m = self.m;
        Grad {
            m: self.integrals(k).1 / (m * m),
            v0: self.t(k),
            i: 0.0,
            j: -1.0 / m,
        }
    }

    /// The gradient of the energy at sample `k`.
    pub(super) fn grad_energy(&self, k: usize) -> Grad {
        let (m, ii) = (self.m, self.impulse(k));
        Grad {
            m: ii * ii / (2.0 * m * m),
            v0: ii,
            i: self.vel(k),
            j: -GRAVITY_M_S2,
        }
    }

    /// Energy absorbed up to sample `k`.
    pub(super) fn energy(&self, k: usize) -> f64 {
        let (g, m) = (GRAVITY_M_S2, self.m);
        let (ii, jj) = self.integrals(k);
        (self.v0 + g * self.t(k)) * ii - ii * ii / (2.0 * m) - g * jj
    }
}

/// What the pass from contact finds.
pub(super) struct Scan<'a> {
    /// The histories, at the samples below (or at every sample up to the end of contact).
    pub(super) h: Histories<'a>,
    /// The end of contact, if it is within the trace.
    pub(super) end: Option<usize>,
    /// The last threshold of the end of contact (N).
    pub(super) threshold: f64,
    /// The peak force's sample and value.
    pub(super) kp: usize,
    pub(super) peak: f64,
    /// The largest deflection's sample.
    pub(super) kd: usize,
}

/// One pass over the force from contact (`force`, before its offset is subtracted), keeping
/// two running sums in registers: the end of contact, the peak force and the largest
/// deflection up to it, and the sums there (at every sample too when `curves`). The end of
/// contact is the first sample after the running maximum of the smoothed force (a moving
/// average over +-0.1 ms) where it falls below the threshold (1 % of the maximum, at least
/// 5 sigma of the smoothed noise) while the mass moves back; an error when the force never
/// rises above 8 sigma of its smoothed noise. The largest deflection is looked for where the
/// deflection stops rising: its step from sample k - 1 to k is exactly (dt / 2)(v_{k-1} + v_k)
/// (the trapezoids), so only where that sum changes sign is the deflection evaluated. The pass
/// stops at the end of contact: nothing after it is read.
pub(super) fn scan<'a>(
    force: &'a [f64],
    offset: f64,
    dt: f64,
    (m, v0): (f64, f64),
    sigma_raw: f64,
    fs: f64,
    curves: bool,
) -> Result<Scan<'a>, InvalidField> {
    let len = force.len();
    let half = ((1e-4 * fs).round() as usize).max(1);
    let width = 2 * half + 1;
    let sigma_s = sigma_raw / (width as f64).sqrt();
    let floor = 5.0 * sigma_s;
    let o = offset;
    let mut h = Histories::new(force, offset, dt, (m, v0), curves);
    // v_k = v0 + g k dt - I_k / m with I_k = (dt / 2)(2 X_k - x_k - x_0 - 2 k o).
    let b = 0.5 * dt / m;
    let (slope, intercept) = (GRAVITY_M_S2 * dt + 2.0 * b * o, v0 + b * force[0]);
    let vel = |k: usize, x: f64, xk: f64| intercept + k as f64 * slope - b * (2.0 * x - xk);
    // The smoothed force in the units of the force as given (its offset added back), so the
    // comparisons need no subtraction per sample.
    let inv_width = 1.0 / width as f64;
    let rises_raw = 8.0 * sigma_s + o;
    let mut window: f64 = force[..(half + 1).min(len)].iter().sum();
    let (mut run_max, mut threshold_raw) = (f64::NEG_INFINITY, floor + o);
    let (mut peak_raw, mut at_peak) = (
        f64::NEG_INFINITY,
        Sums {
            k: 0,
            x: 0.0,
            y: 0.0,
        },
    );
    let mut at_defl = Sums {
        k: 0,
        x: 0.0,
        y: 0.0,
    };
    let mut d_max = 0.0; // d_0
    let (mut x, mut y) = (0.0, 0.0);
    let (mut prev, mut v_prev, mut rising) = (at_defl, v0, true);
    let mut end = None;
    for (k, &xk) in force.iter().enumerate() {
        x += xk;
        y += x;
        if curves {
            h.every.push((x, y));
        }
        let here = Sums { k, x, y };
        if xk > peak_raw {
            (peak_raw, at_peak) = (xk, here);
        }
        let v = vel(k, x, xk);
        if k > 0 {
            // The deflection rose into sample k - 1 and does not into k: a local maximum.
            let up = v_prev + v > 0.0;
            if rising && !up {
                let d = h.defl_at(prev);
                if d > d_max {
                    (d_max, at_defl) = (d, prev);
                }
            }
            rising = up;
            if k + half < len {
                window += force[k + half];
            }
            if k > half {
                window -= force[k - half - 1];
            }
        }
        let mean = if k >= half && k + half < len {
            window * inv_width
        } else {
            window / ((k + half + 1).min(len) - k.saturating_sub(half)) as f64
        };
        if mean > run_max {
            run_max = mean;
            threshold_raw = (0.01 * (mean - o)).max(floor) + o;
        } else if mean < threshold_raw && run_max > rises_raw && v <= 0.0 {
            end = Some(k);
            break;
        }
        (prev, v_prev) = (here, v);
    }
    let last = match end {
        Some(k) => Sums { k, x, y },
        None => prev,
    };
    // Still rising at the last sample read: it is a candidate too.
    if rising && last.k > 0 {
        let d = h.defl_at(last);
        if d > d_max {
            at_defl = last;
        }
    }
    if !(run_max > rises_raw && run_max - o > 0.0) {
        return Err(InvalidField::new(
            "force_n",
            format!(
                "after the contact sample the force never rises above 8 sigma of its noise ({:.3e} N): no impact to analyse",
                sigma_s
            ),
        ));
    }
    h.kept.extend([at_peak, at_defl, last]);
    Ok(Scan {
        h,
        end,
        threshold: threshold_raw - o,
        kp: at_peak.k,
        peak: peak_raw - o,
        kd: at_defl.k,
    })
}
