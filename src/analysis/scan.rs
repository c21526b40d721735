//! The one pass over the force from contact that the impact analysis reads everything
//! from: the cumulative trapezoids (velocity, deflection, energy), the end of contact, the
//! peak and the largest deflection ([`scan`]).

use crate::error::InvalidField;
use crate::rig::GRAVITY_M_S2;

use super::impact::Grad;

/// The histories from the contact sample: the force less its offset, its cumulative
/// trapezoid integrals `ii` (impulse) and `jj` (impulse's integral), and from them the
/// velocity, deflection and energy (see the module docs for the equations).
pub(super) struct Histories<'a> {
    /// The force from contact on, before the offset is subtracted.
    pub(super) force: &'a [f64],
    pub(super) offset: f64,
    pub(super) ii: Vec<f64>,
    pub(super) jj: Vec<f64>,
    pub(super) dt: f64,
    pub(super) m: f64,
    pub(super) v0: f64,
}

impl Histories<'_> {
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
        self.v0 + GRAVITY_M_S2 * self.t(k) - self.ii[k] / self.m
    }

    /// Deflection at sample `k`.
    pub(super) fn defl(&self, k: usize) -> f64 {
        let (g, t) = (GRAVITY_M_S2, self.t(k));
        self.v0 * t + 0.5 * g * t * t - self.jj[k] / self.m
    }

    /// The gradient of the deflection at sample `k`.
    pub(super) fn grad_defl(&self, k: usize) -> Grad {
        let m = self.m;
        Grad {
            m: self.jj[k] / (m * m),
            v0: self.t(k),
            i: 0.0,
            j: -1.0 / m,
        }
    }

    /// The gradient of the energy at sample `k`.
    pub(super) fn grad_energy(&self, k: usize) -> Grad {
        let (m, ii) = (self.m, self.ii[k]);
        Grad {
            m: ii * ii / (2.0 * m * m),
            v0: ii,
            i: self.vel(k),
            j: -GRAVITY_M_S2,
        }
    }

    /// Energy absorbed up to sample `k`.
    pub(super) fn energy(&self, k: usize) -> f64 {
        let (g, ii, m) = (GRAVITY_M_S2, self.ii[k], self.m);
        (self.v0 + g * self.t(k)) * ii - ii * ii / (2.0 * m) - g * self.jj[k]
    }
}

/// What the pass from contact finds.
pub(super) struct Scan<'a> {
    /// The histories, filled up to the end of contact (or the last sample).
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

/// One pass over the force from contact (`force`, before its offset is subtracted): the
/// cumulative trapezoids `ii` (impulse) and `jj` (its integral), the end of contact, the peak
/// force and the largest deflection up to it. The end of contact is the first sample after
/// the running maximum of the smoothed force (a moving average over +-0.1 ms) where it falls
/// below the threshold (1 % of the maximum, at least 5 sigma of the smoothed noise) while the
/// mass moves back; an error when the force never rises above 8 sigma of its smoothed noise.
/// The pass stops there: nothing after the contact is read twice.
pub(super) fn scan<'a>(
    force: &'a [f64],
    offset: f64,
    dt: f64,
    (m, v0): (f64, f64),
    sigma_raw: f64,
    fs: f64,
) -> Result<Scan<'a>, InvalidField> {
    let len = force.len();
    // Prefix sums of the force used, for the moving average.
    let mut prefix = Vec::with_capacity(len + 1);
    let mut acc = 0.0;
    prefix.push(acc);
    for &x in force {
        acc += x - offset;
        prefix.push(acc);
    }
    let mut h = Histories {
        force,
        offset,
        ii: vec![0.0; len],
        jj: vec![0.0; len],
        dt,
        m,
        v0,
    };
    let half = ((1e-4 * fs).round() as usize).max(1);
    let sigma_s = sigma_raw / ((2 * half + 1) as f64).sqrt();
    let (mut run_max, mut run_idx) = (f64::NEG_INFINITY, 0usize);
    let mut end = None;
    let mut threshold = 5.0 * sigma_s;
    let (mut kp, mut peak) = (0usize, f64::NEG_INFINITY);
    let (mut kd, mut d_max) = (0usize, f64::NEG_INFINITY);
    for k in 0..len {
        let fk = force[k] - offset;
        if k > 0 {
            let (ii, jj) = (&mut h.ii, &mut h.jj);
            ii[k] = ii[k - 1] + 0.5 * dt * ((force[k - 1] - offset) + fk);
            jj[k] = jj[k - 1] + 0.5 * dt * (ii[k - 1] + ii[k]);
        }
        if fk > peak {
            (kp, peak) = (k, fk);
        }
        let d = h.defl(k);
        if d > d_max {
            (kd, d_max) = (k, d);
        }
        let (a, b) = (k.saturating_sub(half), (k + half + 1).min(len));
        let sk = (prefix[b] - prefix[a]) / (b - a) as f64;
        if sk > run_max {
            run_max = sk;
            run_idx = k;
        }
        threshold = (0.01 * run_max).max(5.0 * sigma_s);
        if k > run_idx && run_max > 8.0 * sigma_s && sk < threshold && h.vel(k) <= 0.0 {
            end = Some(k);
            break;
        }
    }
    if !(run_max > 8.0 * sigma_s && run_max > 0.0) {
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
        threshold,
        kp,
        peak,
        kd,
    })
}
