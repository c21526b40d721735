//! The one pass over the force from contact that the impact analysis reads everything
//! from: the cumulative trapezoids (velocity, deflection, energy), the end of contact, the
//! peak and the largest deflection ([`scan`]).

use crate::error::InvalidField;
use crate::rig::GRAVITY_M_S2;

use super::impact::Grad;

/// The histories from the contact sample: the force less its offset, its trapezoid integrals
/// I (impulse) and J (impulse's integral), and from them the velocity, deflection and energy
/// (see the module docs for the equations), at any sample up to the last one the scan read.
pub(super) struct Histories<'a> {
    /// The force from contact on, before the offset is subtracted.
    pub(super) force: &'a [f64],
    pub(super) offset: f64,
    pub(super) dt: f64,
    pub(super) m: f64,
    pub(super) v0: f64,
    /// The running sums of the force as given (before its offset is subtracted):
    /// X_k = x_0 + ... + x_k and Y_k = X_0 + ... + X_k, up to the last sample read.
    xs: Vec<f64>,
    ys: Vec<f64>,
}

impl Histories<'_> {
    /// The trapezoid integrals (I_k, J_k) of the force less its offset, from the running
    /// sums: with S_k = X_k - (k + 1) o and f_i = x_i - o, I_k = c (2 S_k - f_0 - f_k) and
    /// J_k = c (2 Q_k - I_k), Q_k = I_0 + ... + I_k = c (2 (S_0 + ... + S_k) - (k + 1) f_0 - S_k),
    /// where S_0 + ... + S_k = Y_k - o (k + 1)(k + 2) / 2 and c = dt / 2.
    pub(super) fn integrals(&self, k: usize) -> (f64, f64) {
        let (x, y) = (self.xs[k], self.ys[k]);
        let (o, c, kf) = (self.offset, 0.5 * self.dt, k as f64);
        let (f0, fk) = (self.force[0] - o, self.force[k] - o);
        let s = x - (kf + 1.0) * o;
        let i = c * (2.0 * s - f0 - fk);
        let sum_s = y - o * (kf + 1.0) * (kf + 2.0) / 2.0;
        let q = c * (2.0 * sum_s - (kf + 1.0) * f0 - s);
        (i, c * (2.0 * q - i))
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

/// The pass over the force from contact (`force`, before its offset is subtracted): the end
/// of contact, the peak force and the largest deflection up to it. First the two running
/// sums (X_k and Y_k, [`Histories`]) over the whole stretch, two independent chains of
/// additions; then, reading them, the end of contact: the first sample after the running
/// maximum of the smoothed force (a moving average over +-0.1 ms, a difference of two X's)
/// where it falls below the threshold (1 % of the maximum, at least 5 sigma of the smoothed
/// noise) while the mass moves back; an error when the force never rises above 8 sigma of its
/// smoothed noise. The largest deflection is looked for where the deflection stops rising: its
/// step from sample k - 1 to k is exactly (dt / 2)(v_{k-1} + v_k) (the trapezoids), so only
/// where that sum changes sign is the deflection evaluated. Nothing after the end of contact
/// is reported. `curves` is not needed here (every sample's sums are kept); it is the
/// caller's.
pub(super) fn scan<'a>(
    force: &'a [f64],
    offset: f64,
    dt: f64,
    (m, v0): (f64, f64),
    sigma_raw: f64,
    fs: f64,
) -> Result<Scan<'a>, InvalidField> {
    let len = force.len();
    let half = ((1e-4 * fs).round() as usize).max(1);
    let width = 2 * half + 1;
    let sigma_s = sigma_raw / (width as f64).sqrt();
    let floor = 5.0 * sigma_s;
    let o = offset;
    let (mut xs, mut ys) = (Vec::with_capacity(len), Vec::with_capacity(len));
    let (mut x, mut y) = (0.0, 0.0);
    for &xk in force {
        x += xk;
        y += x;
        xs.push(x);
        ys.push(y);
    }
    let h = Histories {
        force,
        offset,
        dt,
        m,
        v0,
        xs,
        ys,
    };
    let xs = &h.xs;
    // v_k = v0 + g k dt - I_k / m with I_k = (dt / 2)(2 X_k - x_k - x_0 - 2 k o).
    let b = 0.5 * dt / m;
    let (slope, intercept) = (GRAVITY_M_S2 * dt + 2.0 * b * o, v0 + b * force[0]);
    let vel = |k: usize| intercept + k as f64 * slope - b * (2.0 * xs[k] - force[k]);
    // The smoothed force in the units of the force as given (its offset added back), so the
    // comparisons need no subtraction per sample: the window [k - half, k + half] cut to the
    // trace, its sum a difference of two X's.
    let mean = |k: usize| {
        let hi = (k + half).min(len - 1);
        let sum = xs[hi] - if k > half { xs[k - half - 1] } else { 0.0 };
        sum / (hi + 1 - k.saturating_sub(half)) as f64
    };
    let rises_raw = 8.0 * sigma_s + o;
    let (mut run_max, mut threshold_raw) = (f64::NEG_INFINITY, floor + o);
    let (mut peak_raw, mut kp) = (f64::NEG_INFINITY, 0);
    let (mut d_max, mut kd) = (0.0, 0); // d_0
    let (mut v_prev, mut rising) = (v0, true);
    let mut end = None;
    for (k, &xk) in force.iter().enumerate() {
        let better = xk > peak_raw;
        peak_raw = if better { xk } else { peak_raw };
        kp = if better { k } else { kp };
        let v = vel(k);
        if k > 0 {
            // The deflection rose into sample k - 1 and does not into k: a local maximum.
            let up = v_prev + v > 0.0;
            if rising && !up {
                let d = h.defl(k - 1);
                if d > d_max {
                    (d_max, kd) = (d, k - 1);
                }
            }
            rising = up;
        }
        let mean = mean(k);
        if mean > run_max {
            run_max = mean;
            threshold_raw = (0.01 * (mean - o)).max(floor) + o;
        } else if mean < threshold_raw && run_max > rises_raw && v <= 0.0 {
            end = Some(k);
            break;
        }
        v_prev = v;
    }
    let last = end.unwrap_or(len - 1);
    // Still rising at the last sample read: it is a candidate too.
    if rising && last > 0 && h.defl(last) > d_max {
        kd = last;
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
    Ok(Scan {
        h,
        end,
        threshold: threshold_raw - o,
        kp,
        peak: peak_raw - o,
        kd,
    })
}
