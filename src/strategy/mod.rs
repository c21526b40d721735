//! Adaptive impact absorption (seed Section 7, Fig. 17): once the impact is identified during
//! stage A, the exhaust valve shapes stage B so that the striking mass is stopped with the
//! smallest peak force the stroke allows.
//!
//! # Strategies
//!
//! 1. **closed**: the valve stays shut (the gas spring of the identification stage);
//! 2. **constant opening**: one opening commanded from the decision instant (a 0.1 grid, then
//!    0.025 steps around the best), chosen to minimise
//!    the peak contact force after the decision while the piston stays `margin` short of the
//!    stroke end;
//! 3. **real-time control**: from the decision instant the valve is driven from the measured
//!    lower-chamber pressure, `command = o* + gain max(0, (p2 - p_set) / p_set)`, on top of the best
//!    constant opening o*. The set point aims at the constant deceleration that would use the
//!    remaining stroke, p_set = p_A + M1 (g + v^2 / (2 s)) / A2 (v the mass velocity at the
//!    decision, s the remaining stroke), times a factor chosen per impact; "no regulation" is
//!    among the candidates, so real-time control is never worse than the constant opening.
//!
//! The valve is modelled as the rig's: it can act only after the decision instant, follows its
//! command with a first-order lag (default 3 ms, as piezo valves do) and its area is bounded by
//! the rig's valve.

pub mod map;

use serde::{Deserialize, Serialize};

use crate::error::{InvalidField, SimError};
use crate::model::{Model, ValveControl, N, P2};
use crate::rig::{Rig, GRAVITY_M_S2};
use crate::signal::Trace;
use crate::simulate::{self, StopRule};
use crate::solver::Tolerances;

/// Options of the strategy computation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct StrategyOptions {
    /// When the valve may first act (s after contact): the identification's decision instant.
    pub decision_time_s: f64,
    /// Time constant of the valve's first-order lag (s).
    pub valve_lag_s: f64,
    /// How far short of the stroke end the piston must stop (m).
    pub stroke_margin_m: f64,
    /// Proportional gain of the pressure regulator (opening per relative pressure error).
    pub regulator_gain: f64,
}

impl Default for StrategyOptions {
    fn default() -> Self {
        StrategyOptions {
            decision_time_s: 0.0193,
            valve_lag_s: 0.003,
            stroke_margin_m: 0.01,
            regulator_gain: 10.0,
        }
    }
}

impl StrategyOptions {
    /// Validates the options.
    pub fn validate(&self, rig: &Rig) -> Result<(), InvalidField> {
        let bad = |f: &str, v: f64, acc: &str| {
            Err(InvalidField::new(f, format!("got {v}, accepted: {acc}")))
        };
        if !(self.decision_time_s.is_finite() && (0.0..=0.2).contains(&self.decision_time_s)) {
            return bad(
                "options.decision_time_s",
                self.decision_time_s,
                "[0, 0.2] s",
            );
        }
        if !(self.valve_lag_s.is_finite() && (0.0..=0.1).contains(&self.valve_lag_s)) {
            return bad("options.valve_lag_s", self.valve_lag_s, "[0, 0.1] s");
        }
        if !(self.stroke_margin_m.is_finite()
            && self.stroke_margin_m >= 0.0
            && self.stroke_margin_m < 0.5 * rig.stroke_m)
        {
            return bad(
                "options.stroke_margin_m",
                self.stroke_margin_m,
                "[0, stroke_m / 2)",
            );
        }
        if !(self.regulator_gain.is_finite() && (0.1..=1000.0).contains(&self.regulator_gain)) {
            return bad("options.regulator_gain", self.regulator_gain, "[0.1, 1000]");
        }
        Ok(())
    }
}

/// A valve command: constant from the decision instant, optionally regulating p2.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Command {
    /// The decision instant (s).
    pub from_s: f64,
    /// Base opening from then on.
    pub opening: f64,
    /// Pressure set point (Pa), when regulating.
    pub set_point_pa: Option<f64>,
    /// Regulator gain.
    pub gain: f64,
}

impl ValveControl for Command {
    fn opening(&self, t: f64, y: &[f64; N]) -> f64 {
        if t < self.from_s {
            return 0.0;
        }
        match self.set_point_pa {
            None => self.opening,
            // Opens further only while p2 exceeds the set point; below it, the base opening.
            Some(p) => (self.opening + self.gain * ((y[P2] - p) / p).max(0.0)).clamp(0.0, 1.0),
        }
    }

    fn breakpoints(&self) -> Vec<f64> {
        vec![self.from_s]
    }
}

/// What one strategy achieves on one impact.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Prediction {
    /// Largest contact force after the decision instant (N).
    pub peak_force_n: f64,
    /// Largest deceleration of the striking mass (m/s^2).
    pub peak_deceleration_m_s2: f64,
    /// Largest piston displacement (m).
    pub stroke_used_m: f64,
    /// Whether the piston went onto the bottom stop.
    pub bottomed_out: bool,
    /// 1 - peak / closed peak.
    pub reduction: f64,
}

/// The recommended strategy and what each would do.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Recommendation {
    /// `closed`, `constant_opening` or `real_time`.
    pub strategy: String,
    /// Base opening commanded from `act_at_s` (0 when closed).
    pub opening: f64,
    /// Set point of the pressure regulator (Pa), for `real_time`.
    pub set_point_pa: Option<f64>,
    /// When the valve acts (s after contact).
    pub act_at_s: f64,
    /// The best constant opening (what `constant_opening` predicts for).
    pub best_constant_opening: f64,
    /// The best regulator set point on top of it (Pa); null = regulation does not help.
    pub best_set_point_pa: Option<f64>,
    /// The valve's lag time constant assumed (s).
    pub valve_lag_s: f64,
    /// Closed valve.
    pub closed: Prediction,
    /// The best constant opening.
    pub constant_opening: Prediction,
    /// Real-time control.
    pub real_time: Prediction,
    /// Plain words on the choice (at capacity, exceeds the rig, ...).
    pub note: String,
    /// `optimized` (direct simulation) or `strategy_map` (interpolated).
    pub source: String,
}

fn predict(
    rig: &Rig,
    m: f64,
    v: f64,
    cmd: &Command,
    opts: &StrategyOptions,
    with_trace: bool,
) -> Result<(Prediction, Option<Trace>), SimError> {
    let model = Model::new(rig, m, v, cmd).with_valve_lag(opts.valve_lag_s);
    let sim = simulate::run_model(
        &model,
        cmd,
        1.5,
        10_000.0,
        &Tolerances::default(),
        StopRule::MassReversal,
    )?;
    let t = &sim.trace;
    let k0 = t.time_s.partition_point(|&x| x < opts.decision_time_s);
    let peak = t.contact_force_n[k0.min(t.len().saturating_sub(1))..]
        .iter()
        .copied()
        .fold(0.0, f64::max);
    let decel = t
        .mass_acceleration_m_s2
        .iter()
        .map(|a| -a)
        .fold(0.0, f64::max);
    let stroke = t
        .piston_displacement_m
        .iter()
        .copied()
        .fold(f64::NEG_INFINITY, f64::max);
    let p = Prediction {
        peak_force_n: peak,
        peak_deceleration_m_s2: decel,
        stroke_used_m: stroke,
        bottomed_out: stroke > rig.stroke_m,
        reduction: 0.0,
    };
    Ok((p, with_trace.then_some(sim.trace)))
}

/// The set point aiming at the constant deceleration that uses the remaining stroke.
pub fn nominal_set_point(
    rig: &Rig,
    m: f64,
    v: f64,
    opts: &StrategyOptions,
) -> Result<f64, SimError> {
    // The state at the decision instant, valve closed until then.
    let closed = Command {
        from_s: opts.decision_time_s,
        opening: 0.0,
        set_point_pa: None,
        gain: 0.0,
    };
    let model = Model::new(rig, m, v, &closed);
    let sim = simulate::run_model(
        &model,
        &closed,
        opts.decision_time_s.max(1e-4),
        20_000.0,
        &Tolerances::default(),
        StopRule::Duration,
    )?;
    let t = &sim.trace;
    let (vd, ud) = (
        t.mass_velocity_m_s[t.len() - 1].max(0.05),
        t.piston_displacement_m[t.len() - 1],
    );
    let s = (rig.stroke_m - opts.stroke_margin_m - ud).max(0.01);
    Ok(rig.ambient_pressure_pa + m * (GRAVITY_M_S2 + vd * vd / (2.0 * s)) / rig.lower_area_m2())
}

fn feasible(p: &Prediction, rig: &Rig, opts: &StrategyOptions) -> bool {
    p.stroke_used_m <= rig.stroke_m - opts.stroke_margin_m
}

/// The three strategies optimised for one impact by direct simulation.
pub fn optimize(
    rig: &Rig,
    m: f64,
    v: f64,
    opts: &StrategyOptions,
) -> Result<Recommendation, SimError> {
    let base = |o: f64, sp: Option<f64>| Command {
        from_s: opts.decision_time_s,
        opening: o,
        set_point_pa: sp,
        gain: opts.regulator_gain,
    };
    let (closed, _) = predict(rig, m, v, &base(0.0, None), opts, false)?;
    // Constant opening: a grid over [0, 1], then a golden-section refinement around the best.
    let mut best_o = (0.0, closed);
    let try_o = |o: f64, best: &mut (f64, Prediction)| -> Result<(), SimError> {
        let (p, _) = predict(rig, m, v, &base(o, None), opts, false)?;
        if feasible(&p, rig, opts)
            && (p.peak_force_n < best.1.peak_force_n || !feasible(&best.1, rig, opts))
        {
            *best = (o, p);
        }
        Ok(())
    };
    for i in 1..=10 {
        try_o(i as f64 / 10.0, &mut best_o)?;
    }
    let centre = best_o.0;
    for k in [-3.0, -2.0, -1.0, 1.0, 2.0, 3.0] {
        let o = centre + 0.025 * k;
        if (0.0..=1.0).contains(&o) {
            try_o(o, &mut best_o)?;
        }
    }
    // Real-time: regulate p2 on top of o*, set point = factor x nominal; "no regulation" (the
    // constant opening itself) is a candidate, so this is never worse.
    let nominal = nominal_set_point(rig, m, v, opts)?;
    let mut best_rt = (None, best_o.1);
    for f in [0.7, 0.8, 0.9, 1.0, 1.1, 1.25, 1.5, 2.0] {
        let sp = rig.ambient_pressure_pa + f * (nominal - rig.ambient_pressure_pa);
        let (p, _) = predict(rig, m, v, &base(best_o.0, Some(sp)), opts, false)?;
        if feasible(&p, rig, opts) && p.peak_force_n < best_rt.1.peak_force_n {
            best_rt = (Some(sp), p);
        }
    }
    Ok(assemble(rig, opts, closed, best_o, best_rt, "optimized"))
}

/// Builds the recommendation from the three predictions.
pub fn assemble(
    rig: &Rig,
    opts: &StrategyOptions,
    mut closed: Prediction,
    (opening, mut constant): (f64, Prediction),
    (set_point, mut real_time): (Option<f64>, Prediction),
    source: &str,
) -> Recommendation {
    let (opening_best, set_point_best) = (opening, set_point);
    let red = |p: &Prediction| {
        if closed.peak_force_n > 0.0 {
            1.0 - p.peak_force_n / closed.peak_force_n
        } else {
            0.0
        }
    };
    closed.reduction = 0.0;
    constant.reduction = red(&constant);
    real_time.reduction = red(&real_time);
    let limit = rig.stroke_m - opts.stroke_margin_m;
    let (strategy, opening, set_point, note) = if closed.bottomed_out {
        ("closed", 0.0, None, "the impact exceeds the rig: even the closed gas spring bottoms out; keep the valve closed".to_string())
    } else if closed.stroke_used_m > limit {
        ("closed", 0.0, None, "the absorber is at capacity for this impact: the closed spring already uses the stroke; no venting helps".to_string())
    } else if real_time.reduction < 0.01 {
        (
            "closed",
            0.0,
            None,
            "no strategy reduces the peak force measurably; keep the valve closed".to_string(),
        )
    } else if set_point.is_some() && real_time.reduction > constant.reduction + 0.005 {
        (
            "real_time",
            opening,
            set_point,
            format!(
                "regulate the lower chamber from {:.1} ms: {:.0}% less peak force than closed",
                opts.decision_time_s * 1e3,
                100.0 * real_time.reduction
            ),
        )
    } else {
        (
            "constant_opening",
            opening,
            None,
            format!(
                "open to {:.2} from {:.1} ms: {:.0}% less peak force than closed",
                opening,
                opts.decision_time_s * 1e3,
                100.0 * constant.reduction
            ),
        )
    };
    Recommendation {
        strategy: strategy.into(),
        opening,
        set_point_pa: set_point,
        act_at_s: opts.decision_time_s,
        best_constant_opening: opening_best,
        best_set_point_pa: set_point_best,
        valve_lag_s: opts.valve_lag_s,
        closed,
        constant_opening: constant,
        real_time,
        note,
        source: source.into(),
    }
}

/// The history of `m` at `v` on `rig` under the valve command `c` (lagged by the options'
/// valve lag), as the strategies' predictions simulate it: until the mass reverses.
fn run_command(
    rig: &Rig,
    m: f64,
    v: f64,
    c: &Command,
    opts: &StrategyOptions,
) -> Result<Trace, SimError> {
    let model = Model::new(rig, m, v, c).with_valve_lag(opts.valve_lag_s);
    Ok(simulate::run_model(
        &model,
        c,
        1.5,
        10_000.0,
        &Tolerances::default(),
        StopRule::MassReversal,
    )?
    .trace)
}

/// The closed valve's history of `m` at `v` on `rig`, as the strategies' predictions simulate
/// it (the whole impact: the contact force before any decision instant too).
pub fn closed_history(rig: &Rig, m: f64, v: f64) -> Result<Trace, SimError> {
    let closed = Command {
        from_s: 0.0,
        opening: 0.0,
        set_point_pa: None,
        gain: 0.0,
    };
    run_command(rig, m, v, &closed, &StrategyOptions::default())
}

/// The force histories of the three strategies of a recommendation (Fig. 17b).
pub fn histories(
    rig: &Rig,
    m: f64,
    v: f64,
    rec: &Recommendation,
    opts: &StrategyOptions,
) -> Result<[Trace; 3], SimError> {
    let cmd = |o: f64, sp: Option<f64>| Command {
        from_s: opts.decision_time_s,
        opening: o,
        set_point_pa: sp,
        gain: opts.regulator_gain,
    };
    let run = |c: Command| run_command(rig, m, v, &c, opts);
    let (o, sp) = (rec.best_constant_opening, rec.best_set_point_pa);
    Ok([run(cmd(0.0, None))?, run(cmd(o, None))?, run(cmd(o, sp))?])
}
