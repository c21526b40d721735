//! The rig: every physical parameter of the impactometer, with the defaults of
//! `docs/rig.md`, and its validation.
//!
//! A rig is one serde struct. Any field may be left out of a JSON document to take its
//! default, so `{}` is the reference rig and `{"piston_mass_kg": 3.0}` changes one value.
//! Validation names the offending field with its JSON path (`contact.stiffness_n_m`) and
//! says what would be accepted.

use serde::{Deserialize, Serialize};

use crate::error::InvalidField;

/// Gravitational acceleration used everywhere (reference rig: g = 9.81 m/s^2).
pub const GRAVITY_M_S2: f64 = 9.81;

/// Contact force model between the falling mass and the rod (seed Eqs. 3a, 3b, 16).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum ContactModel {
    /// Eq. 3a / 18: F = k x + c dx/dt.
    KelvinVoigt,
    /// Eq. 3b: F = k x + c x dx/dt.
    NonlinearDashpot,
    /// Eq. 16: F = k x^n (purely elastic).
    Hertz,
}

/// The rubber bumper between the falling mass and the rod.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct Contact {
    /// Which constitutive law the bumper follows.
    pub model: ContactModel,
    /// k of Eqs. 3a/3b/16 (N/m, or N/m^n for `hertz`).
    pub stiffness_n_m: f64,
    /// c of Eq. 3a (N s/m) or Eq. 3b (N s/m^2); unused by `hertz`.
    pub damping_n_s_m: f64,
    /// n of Eq. 16; unused by the other models.
    pub exponent: f64,
}

impl Default for Contact {
    fn default() -> Self {
        Contact {
            model: ContactModel::KelvinVoigt,
            stiffness_n_m: 7.0e5,
            damping_n_s_m: 200.0,
            exponent: 1.5,
        }
    }
}

/// Friction law of the piston seal (seed Eq. 5).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum FrictionModel {
    /// F_F = c_F du2/dt.
    Viscous,
    /// F_F = F sign(du2/dt), smoothed as F tanh(v / v_eps) so the equations stay integrable.
    Coulomb,
    /// No seal friction.
    None,
}

/// The piston seal friction.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct Friction {
    /// Which friction law applies.
    pub model: FrictionModel,
    /// c_F of the viscous law (N s/m).
    pub coefficient_n_s_m: f64,
    /// F of the Coulomb law (N).
    pub force_n: f64,
    /// v_eps of the tanh smoothing of the Coulomb law (m/s).
    pub smoothing_velocity_m_s: f64,
}

impl Default for Friction {
    fn default() -> Self {
        Friction {
            model: FrictionModel::Viscous,
            coefficient_n_s_m: 40.0,
            force_n: 30.0,
            smoothing_velocity_m_s: 1e-3,
        }
    }
}

/// Flow resistance between the upper chamber and the ambient (seed Eq. 8).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct UpperFlow {
    /// C_V of Eq. 8 (Pa s/kg).
    pub linear_resistance_pa_s_kg: f64,
    /// C_H of Eq. 8 (Pa s^2/kg^2).
    pub quadratic_resistance_pa_s2_kg2: f64,
}

impl Default for UpperFlow {
    fn default() -> Self {
        UpperFlow {
            linear_resistance_pa_s_kg: 1.0e6,
            quadratic_resistance_pa_s2_kg2: 5.0e9,
        }
    }
}

/// The controllable exhaust valve of the lower chamber (seed Sections 2 and 7).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct Valve {
    /// A_max: the geometric area at full opening (m^2).
    pub max_area_m2: f64,
    /// C_d: effective area = opening * A_max * C_d.
    pub discharge_coefficient: f64,
}

impl Default for Valve {
    fn default() -> Self {
        Valve {
            max_area_m2: 5.0e-5,
            discharge_coefficient: 0.8,
        }
    }
}

/// All parameters of the instrumented pneumatic absorber. Defaults: `docs/rig.md`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct Rig {
    /// M2: piston + rod + force sensor (kg).
    pub piston_mass_kg: f64,
    /// D: bore; A2 = pi D^2 / 4 is the lower, full-bore area (m).
    pub bore_diameter_m: f64,
    /// d: rod; A1 = A2 - pi d^2 / 4 is the upper, annular area (m).
    pub rod_diameter_m: f64,
    /// u2_crit: the bottom delimiter engages beyond it (m).
    pub stroke_m: f64,
    /// h01: V1 = A1 (h01 + u2) (m).
    pub upper_dead_length_m: f64,
    /// h02: V2 = A2 (h02 - u2) (m).
    pub lower_chamber_length_m: f64,
    /// p2(0) - p_A: the regulator's charge of the lower chamber (Pa).
    pub initial_gauge_pressure_pa: f64,
    /// p_A (Pa).
    pub ambient_pressure_pa: f64,
    /// T_A; both chambers start at it (K).
    pub ambient_temperature_k: f64,
    /// R of Eq. 7 (J/(kg K)).
    pub gas_constant_j_kg_k: f64,
    /// gamma = c_p / c_V of Eqs. 9-10.
    pub heat_capacity_ratio: f64,
    /// The bumper (Eqs. 3a, 3b, 16).
    pub contact: Contact,
    /// The seal (Eq. 5).
    pub friction: Friction,
    /// k_D of Eq. 6, both stops (N/m).
    pub stop_stiffness_n_m: f64,
    /// C_V, C_H of Eq. 8.
    pub upper_flow: UpperFlow,
    /// The exhaust valve.
    pub valve: Valve,
}

impl Default for Rig {
    fn default() -> Self {
        Rig {
            piston_mass_kg: 2.0,
            bore_diameter_m: 0.063,
            rod_diameter_m: 0.020,
            stroke_m: 0.25,
            upper_dead_length_m: 0.005,
            lower_chamber_length_m: 0.27,
            initial_gauge_pressure_pa: 100_000.0,
            ambient_pressure_pa: 101_325.0,
            ambient_temperature_k: 293.15,
            gas_constant_j_kg_k: 287.05,
            heat_capacity_ratio: 1.4,
            contact: Contact::default(),
            friction: Friction::default(),
            stop_stiffness_n_m: 1.0e7,
            upper_flow: UpperFlow::default(),
            valve: Valve::default(),
        }
    }
}

fn check(ok: bool, field: &str, accepted: &str, value: f64) -> Result<(), InvalidField> {
    if ok && value.is_finite() {
        Ok(())
    } else {
        Err(InvalidField::new(
            field,
            format!("got {value}, accepted: {accepted}"),
        ))
    }
}

fn positive(field: &str, v: f64) -> Result<(), InvalidField> {
    check(v > 0.0, field, "a finite number > 0", v)
}

fn non_negative(field: &str, v: f64) -> Result<(), InvalidField> {
    check(v >= 0.0, field, "a finite number >= 0", v)
}

impl Rig {
    /// A2 = pi D^2 / 4, the lower (full-bore) piston area (m^2).
    pub fn lower_area_m2(&self) -> f64 {
        std::f64::consts::PI * self.bore_diameter_m.powi(2) / 4.0
    }

    /// A1 = A2 - pi d^2 / 4, the upper (annular) piston area (m^2).
    pub fn upper_area_m2(&self) -> f64 {
        self.lower_area_m2() - std::f64::consts::PI * self.rod_diameter_m.powi(2) / 4.0
    }

    /// Checks every field; the error names the first offending one by its JSON path.
    pub fn validate(&self) -> Result<(), InvalidField> {
        positive("piston_mass_kg", self.piston_mass_kg)?;
        positive("bore_diameter_m", self.bore_diameter_m)?;
        positive("rod_diameter_m", self.rod_diameter_m)?;
        check(
            self.rod_diameter_m < self.bore_diameter_m,
            "rod_diameter_m",
            &format!(
                "a diameter smaller than bore_diameter_m ({})",
                self.bore_diameter_m
            ),
            self.rod_diameter_m,
        )?;
        positive("stroke_m", self.stroke_m)?;
        positive("upper_dead_length_m", self.upper_dead_length_m)?;
        check(
            self.lower_chamber_length_m > self.stroke_m,
            "lower_chamber_length_m",
            &format!("a length greater than stroke_m ({})", self.stroke_m),
            self.lower_chamber_length_m,
        )?;
        positive("ambient_pressure_pa", self.ambient_pressure_pa)?;
        check(
            self.initial_gauge_pressure_pa > -self.ambient_pressure_pa
                && self.initial_gauge_pressure_pa <= 1.0e8,
            "initial_gauge_pressure_pa",
            "a gauge pressure giving a positive absolute pressure, at most 1e8 Pa",
            self.initial_gauge_pressure_pa,
        )?;
        positive("ambient_temperature_k", self.ambient_temperature_k)?;
        positive("gas_constant_j_kg_k", self.gas_constant_j_kg_k)?;
        check(
            self.heat_capacity_ratio > 1.0 && self.heat_capacity_ratio <= 5.0 / 3.0 + 1e-12,
            "heat_capacity_ratio",
            "a ratio in (1, 5/3]",
            self.heat_capacity_ratio,
        )?;
        positive("contact.stiffness_n_m", self.contact.stiffness_n_m)?;
        non_negative("contact.damping_n_s_m", self.contact.damping_n_s_m)?;
        check(
            (1.0..=3.0).contains(&self.contact.exponent),
            "contact.exponent",
            "an exponent in [1, 3]",
            self.contact.exponent,
        )?;
        non_negative(
            "friction.coefficient_n_s_m",
            self.friction.coefficient_n_s_m,
        )?;
        non_negative("friction.force_n", self.friction.force_n)?;
        positive(
            "friction.smoothing_velocity_m_s",
            self.friction.smoothing_velocity_m_s,
        )?;
        positive("stop_stiffness_n_m", self.stop_stiffness_n_m)?;
        let f = &self.upper_flow;
        non_negative(
            "upper_flow.linear_resistance_pa_s_kg",
            f.linear_resistance_pa_s_kg,
        )?;
        non_negative(
            "upper_flow.quadratic_resistance_pa_s2_kg2",
            f.quadratic_resistance_pa_s2_kg2,
        )?;
        check(
            f.linear_resistance_pa_s_kg > 0.0 || f.quadratic_resistance_pa_s2_kg2 > 0.0,
            "upper_flow",
            "at least one of linear_resistance_pa_s_kg, quadratic_resistance_pa_s2_kg2 > 0",
            0.0,
        )?;
        non_negative("valve.max_area_m2", self.valve.max_area_m2)?;
        check(
            self.valve.max_area_m2 < self.lower_area_m2(),
            "valve.max_area_m2",
            "an area smaller than the bore area",
            self.valve.max_area_m2,
        )?;
        check(
            self.valve.discharge_coefficient > 0.0 && self.valve.discharge_coefficient <= 1.0,
            "valve.discharge_coefficient",
            "a coefficient in (0, 1]",
            self.valve.discharge_coefficient,
        )?;
        Ok(())
    }
}

/// What hits the absorber: `mass_kg` with either `velocity_m_s` or `drop_height_m`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct Impact {
    /// M1, the striking mass (kg).
    pub mass_kg: f64,
    /// V0 at first contact (m/s, downwards).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub velocity_m_s: Option<f64>,
    /// Free-fall height; V0 = sqrt(2 g h).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub drop_height_m: Option<f64>,
}

impl Impact {
    /// An impact given by its velocity.
    pub fn with_velocity(mass_kg: f64, velocity_m_s: f64) -> Impact {
        Impact {
            mass_kg,
            velocity_m_s: Some(velocity_m_s),
            drop_height_m: None,
        }
    }

    /// An impact given by its free-fall drop height.
    pub fn with_drop_height(mass_kg: f64, drop_height_m: f64) -> Impact {
        Impact {
            mass_kg,
            velocity_m_s: None,
            drop_height_m: Some(drop_height_m),
        }
    }

    /// Validates and returns (M1, V0).
    pub fn resolve(&self) -> Result<(f64, f64), InvalidField> {
        check(
            self.mass_kg > 0.0 && self.mass_kg <= 1.0e5,
            "impact.mass_kg",
            "a mass in (0, 1e5] kg",
            self.mass_kg,
        )?;
        let v = match (self.velocity_m_s, self.drop_height_m) {
            (Some(v), None) => {
                check(
                    v > 0.0 && v <= 100.0,
                    "impact.velocity_m_s",
                    "a velocity in (0, 100] m/s",
                    v,
                )?;
                v
            }
            (None, Some(h)) => {
                check(
                    h > 0.0 && h <= 500.0,
                    "impact.drop_height_m",
                    "a height in (0, 500] m",
                    h,
                )?;
                velocity_from_drop_height(h)
            }
            (Some(_), Some(_)) => {
                return Err(InvalidField::new(
                    "impact",
                    "give either velocity_m_s or drop_height_m, not both",
                ))
            }
            (None, None) => {
                return Err(InvalidField::new(
                    "impact",
                    "missing velocity_m_s or drop_height_m",
                ))
            }
        };
        Ok((self.mass_kg, v))
    }
}

/// V0 = sqrt(2 g h).
pub fn velocity_from_drop_height(h_m: f64) -> f64 {
    (2.0 * GRAVITY_M_S2 * h_m).sqrt()
}

/// h = V0^2 / (2 g).
pub fn drop_height_from_velocity(v_m_s: f64) -> f64 {
    v_m_s * v_m_s / (2.0 * GRAVITY_M_S2)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn empty_json_is_the_reference_rig() {
        let rig: Rig = serde_json::from_str("{}").unwrap();
        assert_eq!(rig, Rig::default());
        rig.validate().unwrap();
    }

    #[test]
    fn partial_json_overrides_one_field() {
        let rig: Rig = serde_json::from_str(r#"{"contact": {"model": "hertz"}}"#).unwrap();
        assert_eq!(rig.contact.model, ContactModel::Hertz);
        assert_eq!(rig.contact.stiffness_n_m, 7.0e5);
        assert_eq!(rig.piston_mass_kg, 2.0);
    }

    #[test]
    fn unknown_fields_are_rejected() {
        assert!(serde_json::from_str::<Rig>(r#"{"piston_mass": 2}"#).is_err());
    }

    #[test]
    fn invalid_rigs_name_the_field() {
        let cases: Vec<(Rig, &str)> = vec![
            (
                Rig {
                    piston_mass_kg: 0.0,
                    ..Rig::default()
                },
                "piston_mass_kg",
            ),
            (
                Rig {
                    rod_diameter_m: 0.07,
                    ..Rig::default()
                },
                "rod_diameter_m",
            ),
            (
                Rig {
                    stroke_m: 0.0,
                    ..Rig::default()
                },
                "stroke_m",
            ),
            (
                Rig {
                    initial_gauge_pressure_pa: -2.0e5,
                    ..Rig::default()
                },
                "initial_gauge_pressure_pa",
            ),
            (
                Rig {
                    ambient_temperature_k: f64::NAN,
                    ..Rig::default()
                },
                "ambient_temperature_k",
            ),
            (
                Rig {
                    contact: Contact {
                        stiffness_n_m: f64::INFINITY,
                        ..Contact::default()
                    },
                    ..Rig::default()
                },
                "contact.stiffness_n_m",
            ),
        ];
        for (rig, field) in cases {
            let err = rig.validate().unwrap_err();
            assert_eq!(err.field, field, "{err}");
        }
    }

    #[test]
    fn impact_velocity_and_height_are_exclusive_and_positive() {
        assert!(Impact::with_velocity(10.0, 0.0).resolve().is_err());
        assert!(Impact::with_velocity(-1.0, 1.0).resolve().is_err());
        let both = Impact {
            mass_kg: 1.0,
            velocity_m_s: Some(1.0),
            drop_height_m: Some(1.0),
        };
        assert_eq!(both.resolve().unwrap_err().field, "impact");
        let (_, v) = Impact::with_drop_height(10.0, 0.5).resolve().unwrap();
        assert!((v - (2.0f64 * 9.81 * 0.5).sqrt()).abs() < 1e-15);
        assert!((drop_height_from_velocity(v) - 0.5).abs() < 1e-14);
    }
}
