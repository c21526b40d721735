//! Scenario in, sampled [`Trace`] out: the model of [`crate::model`] integrated by
//! [`crate::solver`], sampled from the dense output at the requested rate.

use serde::{Deserialize, Serialize};

use crate::error::{InvalidField, SimError};
use crate::model::{self, Model, ValveControl, N};
use crate::rig::{Impact, Rig};
use crate::signal::{self, Noise, Trace};
use crate::solver::{self, Control, Stats, Tolerances};

/// Longest simulated duration accepted (s).
pub const MAX_DURATION_S: f64 = 5.0;
/// Sampling rates accepted (Hz).
pub const SAMPLE_RATE_RANGE_HZ: (f64, f64) = (1.0e3, 1.0e6);
/// Most samples per channel one simulation may produce (memory bound).
pub const MAX_SAMPLES: usize = 500_000;
/// Most points of a valve schedule.
pub const MAX_SCHEDULE_POINTS: usize = 1000;

/// How the exhaust valve opens over time.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(tag = "mode", rename_all = "snake_case", deny_unknown_fields)]
pub enum ValveSpec {
    /// Shut throughout: the gas spring.
    #[default]
    Closed,
    /// One opening in [0, 1], applied from `from_s` on (0 before).
    Constant {
        /// Opening fraction of the valve's area.
        opening: f64,
        /// When the valve opens (s after first contact).
        #[serde(default)]
        from_s: f64,
    },
    /// Piecewise-linear in time through `points` = [[t_s, opening], ...], held constant
    /// before the first and after the last point.
    Schedule {
        /// Breakpoints, strictly increasing in time.
        points: Vec<[f64; 2]>,
    },
}

impl ValveSpec {
    /// Validates openings in [0, 1] and times >= 0, increasing.
    pub fn validate(&self) -> Result<(), InvalidField> {
        let opening_ok = |o: f64| o.is_finite() && (0.0..=1.0).contains(&o);
        match self {
            ValveSpec::Closed => Ok(()),
            ValveSpec::Constant { opening, from_s } => {
                if !opening_ok(*opening) {
                    return Err(InvalidField::new(
                        "valve.opening",
                        format!("got {opening}, accepted: [0, 1]"),
                    ));
                }
                if !(from_s.is_finite() && *from_s >= 0.0) {
                    return Err(InvalidField::new(
                        "valve.from_s",
                        format!("got {from_s}, accepted: a time >= 0"),
                    ));
                }
                Ok(())
            }
            ValveSpec::Schedule { points } => {
                if points.is_empty() || points.len() > MAX_SCHEDULE_POINTS {
                    return Err(InvalidField::new(
                        "valve.points",
                        format!(
                            "got {} points, accepted: 1 to {MAX_SCHEDULE_POINTS}",
                            points.len()
                        ),
                    ));
                }
                for (i, [t, o]) in points.iter().enumerate() {
                    if !(t.is_finite() && *t >= 0.0) {
                        return Err(InvalidField::new(
                            format!("valve.points[{i}][0]"),
                            format!("got {t}, accepted: a time >= 0"),
                        ));
                    }
                    if i > 0 && *t <= points[i - 1][0] {
                        return Err(InvalidField::new(
                            format!("valve.points[{i}][0]"),
                            "times must increase strictly",
                        ));
                    }
                    if !opening_ok(*o) {
                        return Err(InvalidField::new(
                            format!("valve.points[{i}][1]"),
                            format!("got {o}, accepted: [0, 1]"),
                        ));
                    }
                }
                Ok(())
            }
        }
    }
}

impl ValveControl for ValveSpec {
    fn opening(&self, t: f64, _y: &[f64; N]) -> f64 {
        match self {
            ValveSpec::Closed => 0.0,
            ValveSpec::Constant { opening, from_s } => {
                if t >= *from_s {
                    *opening
                } else {
                    0.0
                }
            }
            ValveSpec::Schedule { points } => {
                let first = points[0];
                if t <= first[0] {
                    return first[1];
                }
                let j = points.partition_point(|p| p[0] <= t);
                if j >= points.len() {
                    return points[points.len() - 1][1];
                }
                let ([t0, o0], [t1, o1]) = (points[j - 1], points[j]);
                o0 + (o1 - o0) * (t - t0) / (t1 - t0)
            }
        }
    }

    fn breakpoints(&self) -> Vec<f64> {
        match self {
            ValveSpec::Closed => vec![],
            ValveSpec::Constant { from_s, .. } => vec![*from_s],
            ValveSpec::Schedule { points } => points.iter().map(|p| p[0]).collect(),
        }
    }
}

/// When a simulation ends.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
// Its own name in the documents: `StopRule` is the anytime decision's rule, and two schemas of
// one name overwrite each other.
#[cfg_attr(feature = "openapi", schema(as = SimulationStop))]
#[serde(rename_all = "snake_case")]
pub enum StopRule {
    /// At `duration_s`.
    #[default]
    Duration,
    /// At the first instant the striking mass moves up again (maximum compression, where
    /// the stage-B force peaks), or at `duration_s` if that comes first.
    MassReversal,
}

/// One simulated impact test.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    /// What hits the absorber.
    pub impact: Impact,
    /// The rig; partial JSON takes the reference rig's defaults.
    #[serde(default)]
    pub rig: Rig,
    /// Simulated time after first contact (s).
    #[serde(default = "default_duration")]
    pub duration_s: f64,
    /// Output sampling rate (Hz).
    #[serde(default = "default_rate")]
    pub sample_rate_hz: f64,
    /// The exhaust valve's opening over time.
    #[serde(default)]
    pub valve: ValveSpec,
    /// Integrator tolerances.
    #[serde(default)]
    pub tolerances: Tolerances,
    /// Measurement noise added to the sampled channels.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub noise: Option<Noise>,
    /// Baseline recorded before first contact, as a DAQ's pre-trigger (s).
    #[serde(default)]
    pub pretrigger_s: f64,
    /// When to stop.
    #[serde(default)]
    pub stop: StopRule,
}

fn default_duration() -> f64 {
    0.15
}

fn default_rate() -> f64 {
    50_000.0
}

impl Scenario {
    /// The reference rig struck by `impact`, with every other option at its default.
    pub fn new(impact: Impact) -> Scenario {
        Scenario {
            impact,
            rig: Rig::default(),
            duration_s: default_duration(),
            sample_rate_hz: default_rate(),
            valve: ValveSpec::Closed,
            tolerances: Tolerances::default(),
            noise: None,
            pretrigger_s: 0.0,
            stop: StopRule::Duration,
        }
    }

    /// Samples per channel the simulation returns, pre-trigger included (`None` when the
    /// duration, pre-trigger or rate is not a finite, non-negative number).
    pub fn sample_count(&self) -> Option<usize> {
        let x = (self.duration_s + self.pretrigger_s) * self.sample_rate_hz;
        (0.0..1e15).contains(&x).then(|| x.floor() as usize + 1)
    }

    /// Validates every field; returns (M1, V0) on success.
    pub fn validate(&self) -> Result<(f64, f64), InvalidField> {
        self.rig
            .validate()
            .map_err(|e| InvalidField::new(format!("rig.{}", e.field), e.message))?;
        let mv = self.impact.resolve()?;
        if !(self.duration_s.is_finite()
            && self.duration_s > 0.0
            && self.duration_s <= MAX_DURATION_S)
        {
            return Err(InvalidField::new(
                "duration_s",
                format!("got {}, accepted: (0, {MAX_DURATION_S}] s", self.duration_s),
            ));
        }
        let (lo, hi) = SAMPLE_RATE_RANGE_HZ;
        if !(self.sample_rate_hz.is_finite() && (lo..=hi).contains(&self.sample_rate_hz)) {
            return Err(InvalidField::new(
                "sample_rate_hz",
                format!("got {}, accepted: [{lo}, {hi}] Hz", self.sample_rate_hz),
            ));
        }
        if !(self.pretrigger_s.is_finite() && (0.0..=1.0).contains(&self.pretrigger_s)) {
            return Err(InvalidField::new(
                "pretrigger_s",
                format!("got {}, accepted: [0, 1] s", self.pretrigger_s),
            ));
        }
        let samples = self.sample_count().unwrap_or(usize::MAX);
        if samples > MAX_SAMPLES {
            return Err(InvalidField::new(
                "sample_rate_hz",
                format!(
                    "(duration_s + pretrigger_s) * sample_rate_hz gives {samples} samples, accepted: at most {MAX_SAMPLES}"
                ),
            ));
        }
        self.valve.validate()?;
        self.tolerances.validate()?;
        if let Some(n) = &self.noise {
            n.validate()?;
        }
        Ok(mv)
    }
}

/// A simulation's result: the sampled channels and the integrator's statistics.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Simulation {
    /// The sampled channels.
    pub trace: Trace,
    /// Integrator statistics.
    pub stats: Stats,
}

/// How a simulation is recorded: from first contact (t = 0) for `duration_s` (or until the
/// stop rule ends it), sampled at `sample_rate_hz`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Recording {
    /// Simulated time after first contact (s).
    pub duration_s: f64,
    /// Output sampling rate (Hz).
    pub sample_rate_hz: f64,
    /// When to stop before `duration_s`.
    pub stop: StopRule,
}

/// Runs the model of `rig` struck by `(M1 (kg), V0 (m/s))` with valve control `valve`,
/// recorded as `rec` says. The valve is any [`ValveControl`], so feedback controllers plug
/// in here.
pub fn run_with(
    rig: &Rig,
    (mass_kg, velocity_m_s): (f64, f64),
    valve: &dyn ValveControl,
    rec: &Recording,
    tol: &Tolerances,
) -> Result<Simulation, SimError> {
    run_model(
        &Model::new(rig, mass_kg, velocity_m_s, valve),
        valve,
        rec.duration_s,
        rec.sample_rate_hz,
        tol,
        rec.stop,
    )
}

/// [`run`] for a model already built (for example with a valve lag, see
/// [`Model::with_valve_lag`]); `valve` supplies the time breakpoints.
pub fn run_model(
    model: &Model,
    valve: &dyn ValveControl,
    duration_s: f64,
    sample_rate_hz: f64,
    tol: &Tolerances,
    stop: StopRule,
) -> Result<Simulation, SimError> {
    let y0 = model.initial_state()?;
    let active = model.initial_active(&y0);
    let n = (duration_s * sample_rate_hz + 1e-9).floor() as usize + 1;
    let t_end = (n - 1) as f64 / sample_rate_hz;
    let mut trace = Trace::with_capacity(sample_rate_hz, n);
    let mut k = 0usize;
    let start = solver::Start {
        t: 0.0,
        y: y0,
        active,
    };
    let span = solver::Span {
        t_end,
        tstops: &valve.breakpoints(),
    };
    let (_, _, _, stats) =
        solver::integrate_from(model, start, span, tol, |dense, _ta, tb, act| {
            let tb_eps = tb + 1e-9 / sample_rate_hz;
            while k < n {
                let t = k as f64 / sample_rate_hz;
                if t > tb_eps {
                    break;
                }
                let y = dense.eval(t.min(tb));
                trace.push_state(model, t, &y, act);
                k += 1;
            }
            if stop == StopRule::MassReversal {
                let y = dense.eval(tb);
                if y[model::XD] + y[model::V2] < 0.0 {
                    return Control::Stop;
                }
            }
            Control::Continue
        })?;
    Ok(Simulation { trace, stats })
}

/// Validates and runs a whole scenario, measurement realism (pre-trigger, noise) included.
pub fn simulate(s: &Scenario) -> Result<Simulation, SimError> {
    let (m, v) = s.validate()?;
    let rec = Recording {
        duration_s: s.duration_s,
        sample_rate_hz: s.sample_rate_hz,
        stop: s.stop,
    };
    let mut sim = run_with(&s.rig, (m, v), &s.valve, &rec, &s.tolerances)?;
    if s.pretrigger_s > 0.0 {
        sim.trace = signal::with_pretrigger(&sim.trace, s.pretrigger_s);
    }
    if let Some(noise) = &s.noise {
        signal::add_noise(&mut sim.trace, noise);
    }
    Ok(sim)
}
