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
    /// Y at every sample up to the last read (the curves wanted), else only at the samples
    /// the scan reports (sample, Y).
    ys: Vec<f64>,
    kept: Vec<(usize, f64)>,
}

impl Histories<'_> {
    /// The trapezoid integrals (I_k, J_k) of the force less its offset, from the running
    /// sums: with S_k = X_k - (k + 1) o and f_i = x_i - o, I_k = c (2 S_k - f_0 - f_k) and
    /// J_k = c (2 Q_k - I_k), Q_k = I_0 + ... + I_k = c (2 (S_0 + ... + S_k) - (k + 1) f_0 - S_k),
    /// where S_0 + ... + S_k = Y_k - o (k + 1)(k + 2) / 2 and c = dt / 2.
    pub(super) fn integrals(&self, k: usize) -> (f64, f64) {
        // The reported samples' Y first, so that the quantities are the same with or
        // without the curves (the two sums round differently in the last digit).
        let y = match self.kept.iter().find(|s| s.0 == k) {
            Some(&(_, y)) => y,
            None => *self
                .ys
                .get(k)
                .expect("the scan keeps Y at every sample it reports, or every sample read"),
        };
        self.integrals_xy(k, self.xs[k], y)
    }

    /// [`Histories::integrals`] from X_k and Y_k.
    fn integrals_xy(&self, k: usize, x: f64, y: f64) -> (f64, f64) {
        let (o, c, kf) = (self.offset, 0.5 * self.dt, k as f64);
        let (f0, fk) = (self.force[0] - o, self.force[k] - o);
        let s = x - (kf + 1.0) * o;
        let i = c * (2.0 * s - f0 - fk);
        let sum_s = y - o * (kf + 1.0) * (kf + 2.0) / 2.0;
        let q = c * (2.0 * sum_s - (kf + 1.0) * f0 - s);
        (i, c * (2.0 * q - i))
    }

    /// The deflection at sample `k` with Y_k given (the scan's own, before it keeps it).
    fn defl_with(&self, k: usize, y: f64) -> f64 {
        let (g, t) = (GRAVITY_M_S2, self.t(k));
        self.v0 * t + 0.5 * g * t * t - self.integrals_xy(k, self.xs[k], y).1 / self.m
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

/// The running sums X_k = x_0 + ... + x_k of `x`, four samples a step: within a step the
/// partial sums are independent of the chain, so the chain of additions carries one addition
/// per four samples (the rounding differs from the sample-by-sample sums by a few ulps).
fn running_sums(x: &[f64]) -> Vec<f64> {
    let mut xs = Vec::with_capacity(x.len());
    let mut cx = 0.0;
    let mut blocks = x.chunks_exact(4);
    for b in &mut blocks {
        let s2 = b[0] + b[1];
        let s3 = s2 + b[2];
        let s4 = s3 + b[3];
        xs.extend_from_slice(&[cx + b[0], cx + s2, cx + s3, cx + s4]);
        cx += s4;
    }
    for &v in blocks.remainder() {
        cx += v;
        xs.push(cx);
    }
    xs
}

/// The sum of `x`, four running sums (Y_k from the X's: Y_k = X_0 + ... + X_k).
fn four_lane_sum(x: &[f64]) -> f64 {
    let mut s = [0.0; 4];
    let mut blocks = x.chunks_exact(4);
    for b in &mut blocks {
        for j in 0..4 {
            s[j] += b[j];
        }
    }
    (s[0] + s[1]) + (s[2] + s[3]) + blocks.remainder().iter().sum::<f64>()
}

/// The straight line of the velocity: v_k = intercept + k slope - b (2 X_k - x_k).
#[derive(Clone, Copy)]
struct Line {
    intercept: f64,
    slope: f64,
    b: f64,
}

/// The smoothed force's window (+-`half` samples, 1 / its width) and the end-of-contact
/// thresholds in the force's units as given (offset `o` added back).
#[derive(Clone, Copy)]
struct Smooth {
    half: usize,
    inv_width: f64,
    floor: f64,
    o: f64,
    rises_raw: f64,
}

/// What the walk from contact finds ([`walk`]).
struct Walked {
    end: Option<usize>,
    /// The deflection still rising at the last sample read.
    rising: bool,
    /// The local maxima of the deflection.
    candidates: Vec<usize>,
    run_max: f64,
    threshold_raw: f64,
}

/// The walk from contact over the running sums `xs` of `force` (see [`scan`]): the end of
/// contact and the local maxima of the deflection. Everything it reads is a local or a slice
/// and no call is made in the loop, so that its values stay in registers (Y carried along, or
/// a push in the loop, put a store and a load in a chain at every sample; Y is summed where
/// it is needed instead, [`four_lane_sum`]).
#[inline(never)]
fn walk(xs: &[f64], force: &[f64], line: Line, sm: Smooth) -> Walked {
    let len = xs.len();
    let Smooth {
        half,
        inv_width,
        floor,
        o,
        rises_raw,
    } = sm;
    let Line {
        intercept,
        slope,
        b,
    } = line;
    let cut = |k: usize| {
        let hi = (k + half).min(len - 1);
        let sum = xs[hi] - if k > half { xs[k - half - 1] } else { 0.0 };
        sum / (hi + 1 - k.saturating_sub(half)) as f64
    };
    let inner = (half + 1)..len.saturating_sub(half).max(half + 1);
    let (mut run_max, mut threshold_raw) = (f64::NEG_INFINITY, floor + o);
    let (mut v_prev, mut rising) = (intercept, true);
    // Room for a few local maxima without a call in the loop (a call there made the loop keep
    // its chains on the stack); more than that and the caller walks them again.
    let mut few = [0usize; FEW];
    let mut found = 0usize;
    let mut end = None;
    for k in 0..len {
        let mean = if inner.contains(&k) {
            (xs[k + half] - xs[k - half - 1]) * inv_width
        } else {
            cut(k)
        };
        let v = intercept + k as f64 * slope - b * (2.0 * xs[k] - force[k]);
        let up = v_prev + v > 0.0;
        // Non-short-circuit: one branch, rarely taken.
        if rising & !up & (k > 0) {
            if found < FEW {
                few[found] = k - 1;
            }
            found += 1;
        }
        (rising, v_prev) = (up | (k == 0), v);
        if mean > run_max {
            run_max = mean;
            threshold_raw = (0.01 * (mean - o)).max(floor) + o;
        } else if (mean < threshold_raw) & (run_max > rises_raw) & (v <= 0.0) {
            end = Some(k);
            break;
        }
    }
    let candidates = if found <= FEW {
        few[..found].to_vec()
    } else {
        maxima(xs, force, line, end.unwrap_or(len - 1))
    };
    Walked {
        end,
        rising,
        candidates,
        run_max,
        threshold_raw,
    }
}

/// Local maxima of the deflection the walk keeps without a call.
const FEW: usize = 8;

/// Every local maximum of the deflection up to `last`: the walk's rule
/// again, for a trace with more than [`FEW`] of them.
fn maxima(xs: &[f64], force: &[f64], line: Line, last: usize) -> Vec<usize> {
    let mut out = Vec::new();
    let (mut v_prev, mut rising) = (line.intercept, true);
    for k in 0..=last {
        let v = line.intercept + k as f64 * line.slope - line.b * (2.0 * xs[k] - force[k]);
        let up = v_prev + v > 0.0;
        if rising && !up && k > 0 {
            out.push(k - 1);
        }
        (rising, v_prev) = (up || k == 0, v);
    }
    out
}

/// The largest of `x` (not empty, finite): four running maxima, so that no chain of
/// comparisons runs through every sample.
fn largest(x: &[f64]) -> f64 {
    let mut m = [f64::NEG_INFINITY; 4];
    let mut blocks = x.chunks_exact(4);
    for b in &mut blocks {
        for j in 0..4 {
            m[j] = if b[j] > m[j] { b[j] } else { m[j] };
        }
    }
    let tail = blocks.remainder().iter().copied();
    m.into_iter()
        .chain(tail)
        .fold(f64::NEG_INFINITY, |a, b| if b > a { b } else { a })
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
/// is reported. Y is kept at every sample read when `curves`, else where it is reported.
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
    let xs = running_sums(force);
    let mut h = Histories {
        force,
        offset,
        dt,
        m,
        v0,
        xs,
        ys: Vec::new(),
        kept: Vec::with_capacity(4),
    };
    let xs = &h.xs[..];
    // v_k = v0 + g k dt - I_k / m with I_k = (dt / 2)(2 X_k - x_k - x_0 - 2 k o).
    let b = 0.5 * dt / m;
    let (slope, intercept) = (GRAVITY_M_S2 * dt + 2.0 * b * o, v0 + b * force[0]);
    let inv_width = 1.0 / width as f64;
    let rises_raw = 8.0 * sigma_s + o;
    let w = walk(
        xs,
        force,
        Line {
            intercept,
            slope,
            b,
        },
        Smooth {
            half,
            inv_width,
            floor,
            o,
            rises_raw,
        },
    );
    let end = w.end;
    let (run_max, threshold_raw) = (w.run_max, w.threshold_raw);
    let last = end.unwrap_or(len - 1);
    let (mut d_max, mut kd, mut y_kd) = (0.0, 0, 0.0); // d_0
    for &k in &w.candidates {
        let yk = four_lane_sum(&h.xs[..=k]);
        let d = h.defl_with(k, yk);
        if d > d_max {
            (d_max, kd, y_kd) = (d, k, yk);
        }
    }
    // The peak up to the end of contact: the first sample of the largest force.
    let read = &force[..=last];
    let peak_raw = largest(read);
    let kp = read.iter().position(|&f| f == peak_raw).unwrap_or(0);
    let y = four_lane_sum(&h.xs[..=last]);
    if w.rising && last > 0 && h.defl_with(last, y) > d_max {
        (kd, y_kd) = (last, y);
    }
    let y_kp = four_lane_sum(&h.xs[..=kp]);
    if curves {
        let mut acc = 0.0;
        h.ys = h.xs[..=last]
            .iter()
            .map(|&x| {
                acc += x;
                acc
            })
            .collect();
    }
    h.kept.extend([(kd, y_kd), (last, y), (kp, y_kp)]);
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

#[cfg(test)]
mod tests {
    use super::*;

    /// The four-a-step sums equal the sample-by-sample ones to rounding, for every length
    /// around the step (the remainder); the largest is the first maximum's value.
    #[test]
    fn running_sums_and_largest_equal_the_plain_loops() {
        let mut state = 12_345u64;
        let mut next = || {
            state = state
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1);
            (state >> 11) as f64 / (1u64 << 53) as f64 * 2000.0 - 500.0
        };
        for n in 1..40 {
            let x: Vec<f64> = (0..n).map(|_| next()).collect();
            let xs = running_sums(&x);
            let (mut cx, mut cy) = (0.0, 0.0);
            for k in 0..n {
                cx += x[k];
                cy += cx;
                assert!(
                    (xs[k] - cx).abs() <= 1e-12 * (1.0 + cx.abs()),
                    "X_{k} of {n}"
                );
                let y = four_lane_sum(&xs[..=k]);
                assert!((y - cy).abs() <= 1e-11 * (1.0 + cy.abs()), "Y_{k} of {n}");
            }
            let plain = x.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            assert_eq!(largest(&x), plain, "{n}");
        }
    }
}
