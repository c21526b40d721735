//! The track's linearisation: resumable runs of the rig's model, the channels' model values
//! and sensitivities on the simulation grid, and the normal equations at three alignments of
//! the contact instant (see the parent module).

use super::{M5, MAX_CONTACT_SHIFTS, V5};
use crate::model::{self, ClosedValve, Model};
use crate::rig::Rig;
use crate::solver::{self, Control, Span, Start, Tolerances};

/// The integration's tolerances: ten times the simulator's default, far below the noise of
/// any trace (the model's relative error is ~1e-5 of the force, the noise 1e-2) and, through
/// forward differences of [`super::REL_STEP`], about 1% of the sensitivities, which only set the
/// Gauss-Newton steps and the covariance to that fraction.
const TRACK_TOLERANCES: Tolerances = Tolerances {
    rtol: 1e-5,
    atol: 2e-6,
    max_step_s: 1e-3,
    max_steps: 2_000_000,
};
/// One run of the model (valve closed) on a grid of `dt` from contact, resumable: the
/// contact force and piston acceleration so far and where the integration stopped.
#[derive(Debug, Clone)]
pub(super) struct Trajectory {
    pub(super) mass: f64,
    pub(super) velocity: f64,
    pub(super) force: Vec<f64>,
    pub(super) accel: Vec<f64>,
    pub(super) end: Start<{ model::N }, { model::EVENTS }>,
}

impl Trajectory {
    pub(super) fn new(rig: &Rig, mass: f64, velocity: f64) -> Option<Trajectory> {
        let m = Model::new(rig, mass, velocity, &ClosedValve);
        let y = m.initial_state().ok()?;
        let active = m.initial_active(&y);
        Some(Trajectory {
            mass,
            velocity,
            force: Vec::new(),
            accel: Vec::new(),
            end: Start { t: 0.0, y, active },
        })
    }

    /// Integrates on until the grid holds its point at `horizon` (s after contact).
    pub(super) fn extend(&mut self, rig: &Rig, horizon: f64, dt: f64) -> Option<()> {
        let n_end = (horizon / dt + 1e-9).floor() as usize + 1;
        if self.force.len() >= n_end {
            return Some(());
        }
        let m = Model::new(rig, self.mass, self.velocity, &ClosedValve);
        let span = Span {
            t_end: (n_end - 1) as f64 * dt,
            tstops: &[],
        };
        let (force, accel) = (&mut self.force, &mut self.accel);
        let mut k = force.len();
        let tol = TRACK_TOLERANCES;
        let (t, y, active, _) =
            solver::integrate_from(&m, self.end, span, &tol, |d, _, tb, act| {
                let tb_eps = tb + 1e-9 * dt;
                while k < n_end {
                    let t = k as f64 * dt;
                    if t > tb_eps {
                        break;
                    }
                    let (f, a) = m.channels(&d.eval(t.min(tb)), act);
                    force.push(f.max(0.0));
                    accel.push(a);
                    k += 1;
                }
                Control::Continue
            })
            .ok()?;
        self.end = Start { t, y, active };
        (self.force.len() >= n_end).then_some(())
    }
}

/// A channel's model at the model's point and its sensitivities, on the grid from contact.
#[derive(Debug, Clone, Default)]
pub(super) struct Channel {
    pub(super) s: Vec<f64>,
    pub(super) dm: Vec<f64>,
    pub(super) dv: Vec<f64>,
}

/// The normal equations at one alignment of the model (its contact instant `t0`), the
/// offsets at the baseline's.
#[derive(Debug, Clone)]
pub(super) struct Acc {
    pub(super) t0: f64,
    pub(super) a: M5,
    pub(super) b: V5,
    pub(super) rr: f64,
}

/// One alignment's least-squares answer.
#[derive(Debug, Clone, Copy)]
pub(super) struct Solved {
    pub(super) delta: V5,
    pub(super) cov: M5,
    pub(super) cost: f64,
}

#[derive(Debug, Clone)]
pub(super) struct Linearisation {
    pub(super) dt: f64,
    /// The sensitivities' point and their steps.
    pub(super) base: Trajectory,
    pub(super) pm: Trajectory,
    pub(super) pv: Trajectory,
    /// The model's point when it is not the sensitivities' own.
    pub(super) nom: Option<Trajectory>,
    pub(super) force: Channel,
    pub(super) accel: Option<Channel>,
    /// The grid's last point fitted, and whether the mass came back there (the samples after
    /// are never fitted).
    pub(super) last: usize,
    pub(super) complete: bool,
    /// The alignments: contact one trace sample earlier, as fitted, one later.
    pub(super) acc: [Acc; 3],
    /// Trace samples (from the first) accumulated into every alignment.
    pub(super) used: usize,
}

impl Linearisation {
    /// The (M1, V0) the model values are at.
    pub(super) fn at(&self) -> (f64, f64) {
        let t = self.nom.as_ref().unwrap_or(&self.base);
        (t.mass, t.velocity)
    }

    pub(super) fn trajectories(&mut self) -> impl Iterator<Item = &mut Trajectory> {
        [&mut self.base, &mut self.pm, &mut self.pv]
            .into_iter()
            .chain(self.nom.as_mut())
    }

    /// The channels rebuilt from grid point `from` on (the model from `nom` or `base`, the
    /// sensitivities from the differences), and the last point fitted.
    pub(super) fn rebuild(&mut self, from: usize, with_accel: bool) {
        let len = self
            .trajectories()
            .map(|t| t.force.len())
            .min()
            .unwrap_or(0);
        let (hm, hv) = (
            self.pm.mass - self.base.mass,
            self.pv.velocity - self.base.velocity,
        );
        let nom = self.nom.as_ref().unwrap_or(&self.base);
        // The mass sensitivity carried to the model's point: the force's dependence on the
        // mass is nearly through F/M1 (dF/dM1 ~ 1/M1^2) and its scale through V0.
        let hm = hm * (nom.mass / self.base.mass).powi(2) * self.base.velocity / nom.velocity;
        let fill = |ch: &mut Channel, pick: fn(&Trajectory) -> &Vec<f64>| {
            let (b, m, v, s) = (pick(&self.base), pick(&self.pm), pick(&self.pv), pick(nom));
            for c in [&mut ch.s, &mut ch.dm, &mut ch.dv] {
                c.truncate(from);
            }
            for k in from.min(len)..len {
                ch.s.push(s[k]);
                ch.dm.push((m[k] - b[k]) / hm);
                ch.dv.push((v[k] - b[k]) / hv);
            }
        };
        fill(&mut self.force, |t| &t.force);
        if with_accel {
            let mut ch = self.accel.take().unwrap_or_default();
            fill(&mut ch, |t| &t.accel);
            self.accel = Some(ch);
        }
        (self.last, self.complete) = last_fitted(&self.force.s);
    }

    /// Trace samples every alignment's model covers (contact as early as the shifts allow).
    pub(super) fn limit(&self, fs: f64) -> usize {
        let t0 = self.acc[0].t0 - MAX_CONTACT_SHIFTS as f64 / fs;
        (((self.last as f64 * self.dt + t0) * fs).floor().max(1.0)) as usize
    }

    pub(super) fn horizon(&self) -> f64 {
        (self.force.s.len().saturating_sub(1)) as f64 * self.dt
    }
}

/// The last grid point of a model `s` fitted, and whether it saw the mass come back: the fit
/// stops before a second contact, whose instant hangs on the whole state at the first
/// separation (a jump in the cost the sensitivities do not follow).
pub(super) fn last_fitted(s: &[f64]) -> (usize, bool) {
    let (mut pushed, mut parted) = (false, false);
    let again = s.iter().position(|&f| {
        parted |= pushed && f <= 0.0;
        pushed |= f > 0.0;
        parted && f > 0.0
    });
    let last = again.map_or(s.len().saturating_sub(2), |k| k.saturating_sub(1));
    (last, again.is_some())
}

/// A channel's value and its sensitivities (M1, V0, t0) at `tau` after contact.
pub(super) fn row(ch: &Channel, dt: f64, tau: f64) -> (f64, [f64; 3]) {
    let inv_dt = 1.0 / dt;
    match locate(ch.s.len(), inv_dt, tau) {
        Some((k, w)) => row_at(ch, k, w, inv_dt),
        None => (0.0, [0.0; 3]),
    }
}

/// Where `tau` after contact falls on a grid of `len` points `1 / inv_dt` apart: the point
/// before it and the weight of the next (extrapolated past the last); `None` before contact.
#[inline]
pub(super) fn locate(len: usize, inv_dt: f64, tau: f64) -> Option<(usize, f64)> {
    if tau < 0.0 {
        return None;
    }
    let x = tau * inv_dt;
    let k = (x.floor() as usize).min(len.saturating_sub(2));
    Some((k, x - k as f64))
}

/// [`row`] at a located point (the force and acceleration channels share one).
#[inline]
pub(super) fn row_at(ch: &Channel, k: usize, w: f64, inv_dt: f64) -> (f64, [f64; 3]) {
    let lerp = |y: &[f64]| y[k] + w * (y[k + 1] - y[k]);
    let slope = (ch.s[k + 1] - ch.s[k]) * inv_dt;
    (lerp(&ch.s), [lerp(&ch.dm), lerp(&ch.dv), -slope])
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The contact force of the reference rig over the first 3 ms at `mass`, `velocity`.
    fn early(mass: f64, velocity: f64) -> Vec<f64> {
        let rig = Rig::default();
        let mut t = Trajectory::new(&rig, mass, velocity).unwrap();
        t.extend(&rig, 0.003, 1e-5).unwrap();
        t.force
    }

    fn rms(x: impl Iterator<Item = f64>) -> f64 {
        let v: Vec<f64> = x.collect();
        (v.iter().map(|e| e * e).sum::<f64>() / v.len() as f64).sqrt()
    }

    /// What the track's steps and its reused sensitivities rest on: the early force depends
    /// on the mass nearly linearly in 1/M1 (through the acceleration F/M1), so the force at
    /// 25 kg interpolated in 1/M1 between 15 and 45 kg is ten times nearer the simulated
    /// one than interpolated in M1.
    #[test]
    fn the_early_force_is_nearly_linear_in_the_inverse_mass() {
        let (lo, mid, hi) = (early(15.0, 2.0), early(25.0, 2.0), early(45.0, 2.0));
        let w_inv = (1.0 / 25.0 - 1.0 / 15.0) / (1.0 / 45.0 - 1.0 / 15.0);
        let w_lin = (25.0 - 15.0) / (45.0 - 15.0);
        let err = |w: f64| rms((0..mid.len()).map(|k| lo[k] + w * (hi[k] - lo[k]) - mid[k]));
        let (e_inv, e_lin) = (err(w_inv), err(w_lin));
        assert!(e_inv < e_lin / 10.0, "in 1/M1 {e_inv} N, in M1 {e_lin} N");
    }

    /// A linearisation reused at another point: its mass sensitivity carried there as
    /// M1^-2 V0 is nearer the sensitivity simulated at that point than the one taken as is.
    #[test]
    fn a_reused_mass_sensitivity_is_carried_as_the_inverse_square() {
        let rig = Rig::default();
        let run = |m: f64, v: f64| {
            let mut t = Trajectory::new(&rig, m, v).unwrap();
            t.extend(&rig, 0.003, 1e-5).unwrap();
            t
        };
        let (m0, v0, m1, v1) = (25.0, 2.0, 30.0, 2.08);
        let lin = |nom: Option<Trajectory>| {
            let mut l = Linearisation {
                dt: 1e-5,
                base: run(m0, v0),
                pm: run(m0 * 1.001, v0),
                pv: run(m0, v0 * 1.001),
                nom,
                force: Channel::default(),
                accel: None,
                last: 0,
                complete: false,
                acc: [0.0, 0.0, 0.0].map(|t0| Acc {
                    t0,
                    a: M5::zeros(),
                    b: V5::zeros(),
                    rr: 0.0,
                }),
                used: 0,
            };
            l.rebuild(0, false);
            l.force.dm
        };
        let carried = lin(Some(run(m1, v1)));
        let at_base = lin(None);
        let (b, p) = (run(m1, v1), run(m1 * 1.001, v1));
        let fresh: Vec<f64> = (0..b.force.len())
            .map(|k| (p.force[k] - b.force[k]) / (m1 * 0.001))
            .collect();
        let n = carried.len().min(fresh.len());
        let err = |d: &[f64]| rms((0..n).map(|k| d[k] - fresh[k]));
        let scale = rms(fresh[..n].iter().copied());
        let (e_carried, e_as_is) = (err(&carried), err(&at_base));
        assert!(
            e_carried < 0.1 * e_as_is && e_carried < 0.02 * scale,
            "carried {e_carried}, as is {e_as_is}, scale {scale}"
        );
    }
}
