//! The right-hand side of the seed's Eqs. 1-11: two rigid bodies coupled by a unilateral
//! contact, a double-chamber pneumatic cylinder, seal friction, stops and the exhaust valve.
//!
//! # State
//!
//! `y = [x, dx/dt, u2, du2/dt, p1, m1, p2, m2, o]` with x = u1 - u2 - d0 the bumper indentation
//! (d0 = 0: t = 0 is first contact). Integrating x rather than u1 puts the error control on
//! the quantity the contact force is made of (a few mm), not on u1 (up to the stroke).
//! Chamber states are (pressure, gas mass); the temperature follows from Eq. 7. o is the valve's
//! actual opening: with a lag time constant tau > 0 it follows the command as
//! do/dt = (command - o) / tau (a piezo valve's first-order response); with tau = 0 the opening
//! is the command itself and o stays unused.
//!
//! # Modes and events
//!
//! The right-hand side changes form when contact is made or lost and when a stop engages
//! or releases. Each of these is the sign of one smooth event function ([`EVENTS`]): the
//! integrator holds the mode fixed during a step (using the smooth continuation of each
//! branch), locates the sign change on the dense output and restarts there.

pub mod gas;

use crate::error::{InvalidField, SimError};
use crate::rig::{ContactModel, FrictionModel, Rig, GRAVITY_M_S2};
use crate::solver::OdeSystem;

/// Number of state variables.
pub const N: usize = 9;
/// Number of event functions.
pub const EVENTS: usize = 4;

/// Index of the indentation x = u1 - u2 in the state.
pub const X: usize = 0;
/// Index of the relative velocity dx/dt.
pub const XD: usize = 1;
/// Index of the piston displacement u2.
pub const U2: usize = 2;
/// Index of the piston velocity du2/dt.
pub const V2: usize = 3;
/// Index of the upper-chamber pressure p1.
pub const P1: usize = 4;
/// Index of the upper-chamber gas mass m1.
pub const M1: usize = 5;
/// Index of the lower-chamber pressure p2.
pub const P2: usize = 6;
/// Index of the lower-chamber gas mass m2.
pub const M2: usize = 7;
/// Index of the valve's actual opening (used when the valve has a lag).
pub const VALVE: usize = 8;

/// Event 0: x (contact geometrically possible while > 0).
pub const EV_GAP: usize = 0;
/// Event 1: the bumper's raw force factor (it would pull when < 0; never for `hertz`).
pub const EV_PULL: usize = 1;
/// Event 2: u2 (top stop engaged while < 0).
pub const EV_TOP: usize = 2;
/// Event 3: u2 - u2_crit (bottom stop engaged while > 0).
pub const EV_BOTTOM: usize = 3;

/// The exhaust valve's opening in [0, 1] as a function of time and state: the seam where a
/// schedule or a feedback controller drives the valve.
pub trait ValveControl: Sync {
    /// Commanded opening at time t (s) in state y; clamped to [0, 1] by the model.
    fn opening(&self, t: f64, y: &[f64; N]) -> f64;
    /// Times at which the opening has a kink or jump; the integrator stops exactly there.
    fn breakpoints(&self) -> Vec<f64> {
        Vec::new()
    }
}

/// The valve stays shut: the closed gas spring of the identification stage.
pub struct ClosedValve;

impl ValveControl for ClosedValve {
    fn opening(&self, _t: f64, _y: &[f64; N]) -> f64 {
        0.0
    }
}

/// All forces and rates at one instant; the right-hand side and the output channels are
/// both read from it, so the two can never disagree.
#[derive(Debug, Clone, Copy, Default)]
pub struct Evaluation {
    /// F_C, contact force (N), >= 0.
    pub contact_force_n: f64,
    /// F_P of Eq. 4 (N).
    pub pneumatic_force_n: f64,
    /// F_F of Eq. 5 (N).
    pub friction_force_n: f64,
    /// F_D^TOP of Eq. 6 (N).
    pub top_stop_force_n: f64,
    /// F_D^BOT of Eq. 6 (N).
    pub bottom_stop_force_n: f64,
    /// d2u1/dt2 (m/s^2), Eq. 1.
    pub mass_acceleration_m_s2: f64,
    /// d2u2/dt2 (m/s^2), Eq. 2.
    pub piston_acceleration_m_s2: f64,
    /// Valve opening actually applied, in [0, 1].
    pub valve_opening: f64,
    /// dm1/dt into the upper chamber (kg/s), Eq. 8.
    pub upper_inflow_kg_s: f64,
    /// dm2/dt into the lower chamber (kg/s), through the valve.
    pub lower_inflow_kg_s: f64,
    /// dp1/dt (Pa/s), Eqs. 9-10.
    pub upper_pressure_rate_pa_s: f64,
    /// dp2/dt (Pa/s), Eqs. 9-10.
    pub lower_pressure_rate_pa_s: f64,
    /// do/dt of the lagged valve (1/s).
    pub valve_opening_rate_s: f64,
}

/// The mechanical forces at one state (N): contact, the two stops, friction, pneumatic.
#[derive(Clone, Copy)]
struct Forces {
    fc: f64,
    f_top: f64,
    f_bot: f64,
    f_fric: f64,
    fp: f64,
}

impl Forces {
    /// d2u2/dt2 (m/s^2) of Eq. 2 for a piston of `piston_mass_kg`.
    fn piston_acceleration(&self, piston_mass_kg: f64) -> f64 {
        GRAVITY_M_S2 + (self.fc - self.fp - self.f_fric + self.f_top - self.f_bot) / piston_mass_kg
    }
}

/// The rig and one impact, ready to be integrated.
pub struct Model<'a> {
    rig: Rig,
    /// M1, the striking mass (kg).
    pub mass_kg: f64,
    /// V0 (m/s).
    pub velocity_m_s: f64,
    a1: f64,
    a2: f64,
    valve: &'a dyn ValveControl,
    scale: [f64; N],
    /// False only for limiting-case checks: no pneumatic force, frozen chamber states.
    gas: bool,
    /// First-order lag of the valve (s); 0 = the opening is the command.
    valve_lag_s: f64,
}

impl<'a> Model<'a> {
    /// A model of `rig` struck by `mass_kg` at `velocity_m_s`, with the valve driven by `valve`.
    pub fn new(rig: &Rig, mass_kg: f64, velocity_m_s: f64, valve: &'a dyn ValveControl) -> Self {
        let mut m = Model {
            rig: *rig,
            mass_kg,
            velocity_m_s,
            a1: rig.upper_area_m2(),
            a2: rig.lower_area_m2(),
            valve,
            scale: [1.0; N],
            gas: true,
            valve_lag_s: 0.0,
        };
        if let Ok(y0) = m.initial_state() {
            // The Coulomb seal's force turns over within a few v_eps of rest (Eq. 5, smoothed):
            // the piston velocity is then resolved on that scale, not the impact's.
            let piston_velocity_scale = match rig.friction.model {
                FrictionModel::Coulomb => velocity_m_s
                    .max(0.1)
                    .min(100.0 * rig.friction.smoothing_velocity_m_s),
                _ => velocity_m_s.max(0.1),
            };
            // Characteristic magnitudes for the absolute error tolerance of each component.
            m.scale = [
                1e-3,
                velocity_m_s.max(0.1),
                1e-3,
                piston_velocity_scale,
                rig.ambient_pressure_pa,
                y0[M1],
                rig.ambient_pressure_pa,
                y0[M2],
                f64::INFINITY,
            ];
        }
        m
    }

    /// The same model with a first-order valve lag of `tau_s` seconds (the opening follows the
    /// command as do/dt = (command - o) / tau).
    pub fn with_valve_lag(mut self, tau_s: f64) -> Self {
        self.valve_lag_s = tau_s.max(0.0);
        // The opening state joins the error control only when it moves.
        self.scale[VALVE] = if self.valve_lag_s > 0.0 {
            1.0
        } else {
            f64::INFINITY
        };
        self
    }

    /// The same model with the pneumatics switched off (F_P = 0, chambers frozen): the
    /// two-body limiting case with closed-form answers, for verification.
    pub fn without_gas(mut self) -> Self {
        self.gas = false;
        self
    }

    /// The rig this model integrates.
    pub fn rig(&self) -> &Rig {
        &self.rig
    }

    /// Eq. 11 with the reference rig's conventions: t = 0 at first contact (x = 0,
    /// dx/dt = V0), piston at rest in static equilibrium, upper chamber at (p_A, T_A).
    ///
    /// The lower chamber is charged to p_A + gauge with the piston at the top stop. If the
    /// gauge force exceeds the piston's weight the piston rests against the top stop, where
    /// the delimiter spring balances it (u2 < 0). Otherwise the charge settles isothermally
    /// until the lower chamber carries the piston's weight.
    pub fn initial_state(&self) -> Result<[f64; N], InvalidField> {
        let r = &self.rig;
        let (pa, ta, rg) = (
            r.ambient_pressure_pa,
            r.ambient_temperature_k,
            r.gas_constant_j_kg_k,
        );
        let weight = r.piston_mass_kg * GRAVITY_M_S2;
        let p_charge = pa + r.initial_gauge_pressure_pa;
        let (u2, p2) = if r.initial_gauge_pressure_pa * self.a2 >= weight {
            (
                (weight - r.initial_gauge_pressure_pa * self.a2) / r.stop_stiffness_n_m,
                p_charge,
            )
        } else {
            let p2 = pa + weight / self.a2;
            (r.lower_chamber_length_m * (1.0 - p_charge / p2), p2)
        };
        if u2 >= r.stroke_m {
            return Err(InvalidField::new(
                "initial_gauge_pressure_pa",
                "too low to hold the piston above the bottom stop; raise the charge",
            ));
        }
        if u2 <= -r.upper_dead_length_m {
            return Err(InvalidField::new(
                "stop_stiffness_n_m",
                "the charge pushes the piston through the top stop; stiffen the stop",
            ));
        }
        let v1 = self.a1 * (r.upper_dead_length_m + u2);
        let v2 = self.a2 * (r.lower_chamber_length_m - u2);
        Ok([
            0.0,
            self.velocity_m_s,
            u2,
            0.0,
            pa,
            pa * v1 / (rg * ta),
            p2,
            p2 * v2 / (rg * ta),
            0.0,
        ])
    }

    /// The sign pattern of the event functions at t = 0: in contact (approaching), top stop
    /// as the initial state has it, bottom stop free.
    pub fn initial_active(&self, y0: &[f64; N]) -> [bool; EVENTS] {
        [true, true, y0[U2] >= 0.0, false]
    }

    /// Contact force of the active branch, continued smoothly past its zero (the
    /// integrator only uses the continuation up to the located event).
    fn contact_raw(&self, x: f64, xd: f64) -> f64 {
        let c = &self.rig.contact;
        match c.model {
            ContactModel::KelvinVoigt => c.stiffness_n_m * x + c.damping_n_s_m * xd,
            ContactModel::NonlinearDashpot => c.stiffness_n_m * x + c.damping_n_s_m * x * xd,
            ContactModel::Hertz => c.stiffness_n_m * x.abs().powf(c.exponent).copysign(x),
        }
    }

    /// The contact force a sensor on the rod measures at state y (unilateral: F >= 0).
    pub fn contact_force(&self, y: &[f64; N]) -> f64 {
        let mut g = [0.0; EVENTS];
        self.event_values(y, &mut g);
        if g[EV_GAP] > 0.0 && g[EV_PULL] > 0.0 {
            self.contact_raw(y[X], y[XD]).max(0.0)
        } else {
            0.0
        }
    }

    fn event_values(&self, y: &[f64; N], g: &mut [f64; EVENTS]) {
        let c = &self.rig.contact;
        g[EV_GAP] = y[X];
        g[EV_PULL] = match c.model {
            // With c = 0 the force is k x and cannot pull; a second function vanishing with
            // x would make two simultaneous events.
            ContactModel::KelvinVoigt if c.damping_n_s_m > 0.0 => {
                c.stiffness_n_m * y[X] + c.damping_n_s_m * y[XD]
            }
            ContactModel::NonlinearDashpot => c.stiffness_n_m + c.damping_n_s_m * y[XD],
            _ => 1.0,
        };
        g[EV_TOP] = y[U2];
        g[EV_BOTTOM] = y[U2] - self.rig.stroke_m;
    }

    /// The forces of Eqs. 3-6 at y in the mode given by `active` (F_P = 0 without the gas).
    fn forces(&self, y: &[f64; N], active: &[bool; EVENTS]) -> Forces {
        let r = &self.rig;
        let (x, xd, u2, v2, p1, p2) = (y[X], y[XD], y[U2], y[V2], y[P1], y[P2]);
        // Eqs. 3a/3b/16, unilateral.
        let fc = if active[EV_GAP] && active[EV_PULL] {
            self.contact_raw(x, xd)
        } else {
            0.0
        };
        // Eq. 6.
        let f_top = if active[EV_TOP] {
            0.0
        } else {
            -r.stop_stiffness_n_m * u2
        };
        let f_bot = if active[EV_BOTTOM] {
            r.stop_stiffness_n_m * (u2 - r.stroke_m)
        } else {
            0.0
        };
        // Eq. 5.
        let f_fric = match r.friction.model {
            FrictionModel::Viscous => r.friction.coefficient_n_s_m * v2,
            FrictionModel::Coulomb => {
                r.friction.force_n * (v2 / r.friction.smoothing_velocity_m_s).tanh()
            }
            FrictionModel::None => 0.0,
        };
        // Eq. 4.
        let fp = if self.gas {
            p2 * self.a2 - p1 * self.a1 - r.ambient_pressure_pa * (self.a2 - self.a1)
        } else {
            0.0
        };
        Forces {
            fc,
            f_top,
            f_bot,
            f_fric,
            fp,
        }
    }

    /// The measured channels alone at y: the contact force F_C (N) and the piston's
    /// acceleration (m/s^2, Eq. 2), as [`Model::evaluate`] gives them without the chambers'
    /// rates (what a fit reads at every output sample).
    pub fn channels(&self, y: &[f64; N], active: &[bool; EVENTS]) -> (f64, f64) {
        let f = self.forces(y, active);
        (f.fc, f.piston_acceleration(self.rig.piston_mass_kg))
    }

    /// Every force and rate of Eqs. 1-10 at (t, y) in the mode given by `active`.
    pub fn evaluate(&self, t: f64, y: &[f64; N], active: &[bool; EVENTS]) -> Evaluation {
        let r = &self.rig;
        let (u2, v2, p1, m1, p2, m2) = (y[U2], y[V2], y[P1], y[M1], y[P2], y[M2]);
        let (pa, ta, rg, gamma) = (
            r.ambient_pressure_pa,
            r.ambient_temperature_k,
            r.gas_constant_j_kg_k,
            r.heat_capacity_ratio,
        );
        let forces = self.forces(y, active);
        let Forces {
            fc,
            f_top,
            f_bot,
            f_fric,
            fp,
        } = forces;
        // Eq. 7: volumes and temperatures.
        let vol1 = self.a1 * (r.upper_dead_length_m + u2);
        let vol2 = self.a2 * (r.lower_chamber_length_m - u2);
        let t1 = p1 * vol1 / (m1 * rg);
        let t2 = p2 * vol2 / (m2 * rg);
        // Eq. 8: the upper chamber breathes to the ambient.
        let mdot1 = gas::upper_mass_flow_kg_s(
            p1 - pa,
            r.upper_flow.linear_resistance_pa_s_kg,
            r.upper_flow.quadratic_resistance_pa_s2_kg2,
        );
        // The exhaust valve: isentropic nozzle, either direction.
        let command = self.valve.opening(t, y).clamp(0.0, 1.0);
        let (opening, opening_rate) = if self.valve_lag_s > 0.0 {
            (
                y[VALVE].clamp(0.0, 1.0),
                (command - y[VALVE]) / self.valve_lag_s,
            )
        } else {
            (command, 0.0)
        };
        let area = opening * r.valve.max_area_m2 * r.valve.discharge_coefficient;
        let mdot2 = if area > 0.0 {
            if p2 > pa {
                -gas::nozzle_mass_flow_kg_s(area, p2, t2, pa, gamma, rg)
            } else {
                gas::nozzle_mass_flow_kg_s(area, pa, ta, p2, gamma, rg)
            }
        } else {
            0.0
        };
        // Eqs. 9-10.
        let air = gas::Gas { gamma, r_gas: rg };
        let upper = gas::Chamber {
            pressure_pa: p1,
            volume_m3: vol1,
            volume_rate_m3_s: self.a1 * v2,
            temperature_k: t1,
        };
        let lower = gas::Chamber {
            pressure_pa: p2,
            volume_m3: vol2,
            volume_rate_m3_s: -self.a2 * v2,
            temperature_k: t2,
        };
        let dp1 = gas::chamber_pressure_rate(air, &upper, mdot1, ta);
        let dp2 = gas::chamber_pressure_rate(air, &lower, mdot2, ta);
        let (dp1, dp2, mdot1, mdot2) = if self.gas {
            (dp1, dp2, mdot1, mdot2)
        } else {
            (0.0, 0.0, 0.0, 0.0)
        };
        // Eqs. 1-2.
        let acc1 = GRAVITY_M_S2 - fc / self.mass_kg;
        let acc2 = forces.piston_acceleration(r.piston_mass_kg);
        Evaluation {
            contact_force_n: fc,
            pneumatic_force_n: fp,
            friction_force_n: f_fric,
            top_stop_force_n: f_top,
            bottom_stop_force_n: f_bot,
            mass_acceleration_m_s2: acc1,
            piston_acceleration_m_s2: acc2,
            valve_opening: opening,
            upper_inflow_kg_s: mdot1,
            lower_inflow_kg_s: mdot2,
            upper_pressure_rate_pa_s: dp1,
            lower_pressure_rate_pa_s: dp2,
            valve_opening_rate_s: opening_rate,
        }
    }
}

impl OdeSystem<N, EVENTS> for Model<'_> {
    fn rhs(&self, t: f64, y: &[f64; N], active: &[bool; EVENTS], dy: &mut [f64; N]) {
        let e = self.evaluate(t, y, active);
        dy[X] = y[XD];
        dy[XD] = e.mass_acceleration_m_s2 - e.piston_acceleration_m_s2;
        dy[U2] = y[V2];
        dy[V2] = e.piston_acceleration_m_s2;
        dy[P1] = e.upper_pressure_rate_pa_s;
        dy[M1] = e.upper_inflow_kg_s;
        dy[P2] = e.lower_pressure_rate_pa_s;
        dy[M2] = e.lower_inflow_kg_s;
        dy[VALVE] = e.valve_opening_rate_s;
    }

    fn events(&self, _t: f64, y: &[f64; N], g: &mut [f64; EVENTS]) {
        self.event_values(y, g);
    }

    fn scale(&self) -> [f64; N] {
        self.scale
    }

    fn check(&self, t: f64, y: &[f64; N]) -> Result<(), SimError> {
        let r = &self.rig;
        let bad = |what: &str| {
            Err(SimError::Unphysical {
                t_s: t,
                reason: what.to_string(),
            })
        };
        if y.iter().any(|v| !v.is_finite()) {
            return bad("a state variable is not finite");
        }
        if r.upper_dead_length_m + y[U2] <= 0.0 {
            return bad("upper chamber volume <= 0 (piston through the top stop)");
        }
        if r.lower_chamber_length_m - y[U2] <= 0.0 {
            return bad("lower chamber volume <= 0 (piston through the bottom)");
        }
        if y[P1] <= 0.0 || y[P2] <= 0.0 || y[M1] <= 0.0 || y[M2] <= 0.0 {
            return bad("a chamber pressure or gas mass <= 0");
        }
        Ok(())
    }
}
