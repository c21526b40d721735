//! An identification's options: as the entrances receive them, resolved once.

use serde::{Deserialize, Serialize};

use super::{Service, ServiceError};
use crate::analysis::cfc::Cfc;
use crate::analysis::impact::{AnalysisOptions, Estimate};
use crate::analysis::known::Known;
use crate::error::InvalidField;
use crate::identify::anytime::{self, AnytimeOptions, Decide};
use crate::identify::chain::Chain;
use crate::identify::features::FeatureSet;
use crate::identify::{Method, Options};
use crate::record::Tags;

/// The options of one identification, as any entrance receives them: the JSON body, the
/// query string, the stream's start message and the command line fill this one type, and
/// [`Service::resolve`] turns it into [`IdentifyOptions`] under one set of rules.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IdentifyParams {
    /// Map id (default: the service's default map).
    #[serde(default)]
    pub map_id: Option<String>,
    /// `auto` (default), `response_map` or `peak_to_peak`.
    #[serde(default)]
    pub method: Option<Method>,
    /// Features of the response map's objective (default `waveform`).
    #[serde(default)]
    pub feature_set: Option<FeatureSet>,
    /// Initial gauge pressure (Pa); default: the trace's, else the map rig's.
    #[serde(default)]
    pub initial_gauge_pressure_pa: Option<f64>,
    /// `window` or `anytime`; the default depends on the entrance ([`DefaultDecide`]).
    #[serde(default)]
    pub decide: Option<Decide>,
    /// Anytime: the mass's 2-sigma relative tolerance (0.04).
    #[serde(default)]
    pub mass_tolerance: Option<f64>,
    /// Anytime: the velocity's (0.005).
    #[serde(default)]
    pub velocity_tolerance: Option<f64>,
    /// Anytime: decide at the first estimate at or after this time after contact (s).
    #[serde(default)]
    pub deadline_s: Option<f64>,
    /// Anytime: what makes the estimates, `bins` (the default) or `waveform`.
    #[serde(default)]
    pub estimator: Option<crate::identify::anytime::Estimator>,
    /// The lab's test id, for the impact record.
    #[serde(default)]
    pub test_id: Option<String>,
    /// Labels for the impact record.
    #[serde(default)]
    pub labels: Option<Vec<String>>,
    /// Keep the identification in the impact record (default true).
    #[serde(default)]
    pub record: Option<bool>,
    /// The instrumented-impact analysis in the answer (default: on for a whole trace, off
    /// for a stream, which decides before the contact ends).
    #[serde(default)]
    pub analysis: Option<bool>,
    /// The CFC filter applied to the force before the analysis (default none).
    #[serde(default)]
    pub analysis_cfc: Option<Cfc>,
    /// The analysis's histories (time, force, velocity, deflection, energy) in the answer
    /// (default false: the quantities only).
    #[serde(default)]
    pub analysis_curves: Option<bool>,
    /// The striking mass as the lab knows it (kg, weighed).
    #[serde(default)]
    pub known_mass_kg: Option<f64>,
    /// Its one-sigma uncertainty (kg; default 0: exact).
    #[serde(default)]
    pub known_mass_sigma_kg: Option<f64>,
    /// The contact velocity as the lab knows it (m/s, down positive; a light gate).
    #[serde(default)]
    pub known_velocity_m_s: Option<f64>,
    /// Its one-sigma uncertainty (m/s; default 0: exact).
    #[serde(default)]
    pub known_velocity_sigma_m_s: Option<f64>,
    /// The measurement chain (the query gives only its mains frequency).
    #[serde(default)]
    pub chain: Option<Chain>,
}

/// When an entrance decides if the request does not say.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DefaultDecide {
    /// At the end of the feature window (a whole trace: HTTP, CLI).
    Window,
    /// As early as the stopping rule allows, where the anytime decision applies (the
    /// response map's waveform features and a pressure inside the map): a live stream.
    AnytimeWhereItApplies,
}

/// What [`Service::resolve`] makes of [`IdentifyParams`].
#[derive(Debug, Clone, PartialEq)]
pub struct Resolved {
    /// The options the door identifies with.
    pub options: IdentifyOptions,
    /// Test id and labels, validated.
    pub tags: Tags,
    /// Whether the identification is kept in the record.
    pub record: bool,
}

fn same<T: PartialEq + Clone + std::fmt::Debug>(
    field: &str,
    a: &Option<T>,
    b: &Option<T>,
    from: &str,
) -> Result<Option<T>, InvalidField> {
    match (a, b) {
        (Some(x), Some(y)) if x != y => Err(InvalidField::new(
            field,
            format!(
                "given twice with different values ({x:?} and {y:?} in the {from}): give it once"
            ),
        )),
        (Some(x), _) => Ok(Some(x.clone())),
        (None, y) => Ok(y.clone()),
    }
}

impl IdentifyParams {
    /// These parameters with `other`'s (from the `from` part of the request, e.g. `query`):
    /// every option of either is applied; one given in both with different values is refused,
    /// naming it. Nothing is dropped.
    pub fn merge(self, other: IdentifyParams, from: &str) -> Result<IdentifyParams, InvalidField> {
        Ok(IdentifyParams {
            map_id: same("map_id", &self.map_id, &other.map_id, from)?,
            method: same("method", &self.method, &other.method, from)?,
            feature_set: same("feature_set", &self.feature_set, &other.feature_set, from)?,
            initial_gauge_pressure_pa: same(
                "initial_gauge_pressure_pa",
                &self.initial_gauge_pressure_pa,
                &other.initial_gauge_pressure_pa,
                from,
            )?,
            decide: same("decide", &self.decide, &other.decide, from)?,
            mass_tolerance: same(
                "mass_tolerance",
                &self.mass_tolerance,
                &other.mass_tolerance,
                from,
            )?,
            velocity_tolerance: same(
                "velocity_tolerance",
                &self.velocity_tolerance,
                &other.velocity_tolerance,
                from,
            )?,
            deadline_s: same("deadline_s", &self.deadline_s, &other.deadline_s, from)?,
            estimator: same("estimator", &self.estimator, &other.estimator, from)?,
            test_id: same("test_id", &self.test_id, &other.test_id, from)?,
            labels: same("labels", &self.labels, &other.labels, from)?,
            record: same("record", &self.record, &other.record, from)?,
            analysis: same("analysis", &self.analysis, &other.analysis, from)?,
            analysis_cfc: same(
                "analysis_cfc",
                &self.analysis_cfc,
                &other.analysis_cfc,
                from,
            )?,
            analysis_curves: same(
                "analysis_curves",
                &self.analysis_curves,
                &other.analysis_curves,
                from,
            )?,
            known_mass_kg: same(
                "known_mass_kg",
                &self.known_mass_kg,
                &other.known_mass_kg,
                from,
            )?,
            known_mass_sigma_kg: same(
                "known_mass_sigma_kg",
                &self.known_mass_sigma_kg,
                &other.known_mass_sigma_kg,
                from,
            )?,
            known_velocity_m_s: same(
                "known_velocity_m_s",
                &self.known_velocity_m_s,
                &other.known_velocity_m_s,
                from,
            )?,
            known_velocity_sigma_m_s: same(
                "known_velocity_sigma_m_s",
                &self.known_velocity_sigma_m_s,
                &other.known_velocity_sigma_m_s,
                from,
            )?,
            chain: match (self.chain, other.chain) {
                (Some(a), Some(b)) => Some(a.merged(&b)?),
                (a, b) => a.or(b),
            },
        })
    }

    /// What the lab states it knows, checked: values finite and > 0, sigmas finite and >= 0,
    /// a sigma only with its value.
    pub fn known(&self) -> Result<Known, InvalidField> {
        fn one(
            name: &str,
            sigma_name: &str,
            value: Option<f64>,
            sigma: Option<f64>,
        ) -> Result<Option<Estimate>, InvalidField> {
            let Some(value) = value else {
                return match sigma {
                    Some(_) => Err(InvalidField::new(
                        sigma_name,
                        format!("a sigma without its value: give {name} too"),
                    )),
                    None => Ok(None),
                };
            };
            if !(value.is_finite() && value > 0.0) {
                return Err(InvalidField::new(
                    name,
                    format!("got {value}, accepted: a finite number > 0"),
                ));
            }
            let sigma = sigma.unwrap_or(0.0);
            if !(sigma.is_finite() && sigma >= 0.0) {
                return Err(InvalidField::new(
                    sigma_name,
                    format!("got {sigma}, accepted: a finite number >= 0"),
                ));
            }
            Ok(Some(Estimate { value, sigma }))
        }
        Ok(Known {
            mass_kg: one(
                "known_mass_kg",
                "known_mass_sigma_kg",
                self.known_mass_kg,
                self.known_mass_sigma_kg,
            )?,
            velocity_m_s: one(
                "known_velocity_m_s",
                "known_velocity_sigma_m_s",
                self.known_velocity_m_s,
                self.known_velocity_sigma_m_s,
            )?,
        })
    }

    /// The analysis asked for, or `None` when it is off (`on_by_default` when not said).
    pub fn analysis_choice(&self, on_by_default: bool) -> Option<AnalysisChoice> {
        if !self.analysis.unwrap_or(on_by_default) {
            return None;
        }
        let curves = self.analysis_curves.unwrap_or(false);
        Some(AnalysisChoice {
            options: AnalysisOptions {
                filter: self.analysis_cfc,
                // Without curves in the answer a few points suffice (the quantities come
                // from every sample either way).
                max_curve_points: if curves {
                    AnalysisOptions::default().max_curve_points
                } else {
                    16
                },
                ..AnalysisOptions::default()
            },
            curves,
        })
    }

    /// The method and feature set (defaults filled in).
    pub fn method_options(&self) -> Options {
        Options {
            method: self.method.unwrap_or_default(),
            feature_set: self.feature_set.unwrap_or_default(),
        }
    }
}

impl Service {
    /// The one resolver of an identification's options: the decision rule (the entrance's
    /// default when the request does not say), its settings checked against the method, the
    /// map looked up where the default depends on it, the record's tags validated.
    /// `input_warnings` are what reading the trace's file gave to know.
    pub fn resolve(
        &self,
        p: &IdentifyParams,
        default: DefaultDecide,
        input_warnings: Vec<String>,
    ) -> Result<Resolved, ServiceError> {
        let options = p.method_options();
        let default_anytime = match default {
            DefaultDecide::Window => false,
            DefaultDecide::AnytimeWhereItApplies => {
                let map = self.map_for(p.map_id.as_deref(), &p.chain.unwrap_or_default())?;
                options.method != Method::PeakToPeak
                    && options.feature_set == FeatureSet::Waveform
                    && anytime::pressure_of(
                        p.initial_gauge_pressure_pa,
                        &crate::identify::HasReference::reference(map.as_ref()),
                    )
                    .is_ok()
            }
        };
        let anytime = anytime::resolve(
            p.decide,
            p.mass_tolerance,
            p.velocity_tolerance,
            p.deadline_s,
            p.estimator,
            default_anytime,
        )?;
        if let Some(a) = &anytime {
            Service::check_anytime(&options, a)?;
        }
        let tags = Tags::new(p.test_id.clone(), p.labels.clone().unwrap_or_default())?;
        let known = p.known()?;
        let chain = p.chain.unwrap_or_default();
        chain.validate()?;
        Ok(Resolved {
            options: IdentifyOptions {
                map_id: p.map_id.clone(),
                options,
                input_warnings,
                anytime,
                analysis: p.analysis_choice(default == DefaultDecide::Window),
                known,
                chain,
            },
            tags,
            record: p.record.unwrap_or(true),
        })
    }
}
/// Options of one identification as an entrance receives them.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct IdentifyOptions {
    /// Map to use (default: the service's default map).
    pub map_id: Option<String>,
    /// Method and feature set.
    pub options: Options,
    /// What reading the trace's file gave to know (for example a record read in SI units
    /// because it had no unit label); they lead the identification's warnings.
    pub input_warnings: Vec<String>,
    /// Decide as early as the answer is good enough ([`identify::anytime`]); `None`: at the
    /// end of the feature window.
    pub anytime: Option<AnytimeOptions>,
    /// The instrumented-impact analysis in the answer; `None`: none.
    pub analysis: Option<AnalysisChoice>,
    /// What the lab knows of the impact (the answer conditions on it and checks it).
    pub known: Known,
    /// The measurement chain declared (default: the ideal chain).
    pub chain: Chain,
}

/// The analysis an identification's answer carries.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AnalysisChoice {
    /// Its options.
    pub options: AnalysisOptions,
    /// Whether the answer carries the histories (else they are left empty).
    pub curves: bool,
}

/// The options of an identification as the record keeps them (and a re-identification
/// reads them back with [`IdentifyOptions::from_record`]).
pub fn options_json(opts: &IdentifyOptions) -> serde_json::Value {
    let mut v = serde_json::json!({
        "map_id": opts.map_id,
        "method": opts.options.method,
        "feature_set": opts.options.feature_set,
        "decide": if opts.anytime.is_some() { "anytime" } else { "window" },
        "anytime": opts.anytime,
        "input_warnings": opts.input_warnings,
        "analysis": opts.analysis,
        "known": opts.known,
    });
    if !opts.chain.is_ideal() {
        v["chain"] = serde_json::json!(opts.chain);
    }
    v
}

impl IdentifyOptions {
    /// The options a record kept ([`options_json`]), with another map.
    pub fn from_record(v: &serde_json::Value, map_id: Option<String>) -> IdentifyOptions {
        let get = |k: &str| v.get(k).cloned().unwrap_or(serde_json::Value::Null);
        IdentifyOptions {
            map_id,
            options: Options {
                method: serde_json::from_value(get("method")).unwrap_or_default(),
                feature_set: serde_json::from_value(get("feature_set")).unwrap_or_default(),
            },
            input_warnings: Vec::new(),
            anytime: serde_json::from_value(get("anytime")).unwrap_or(None),
            // Records made before the analysis have none.
            analysis: serde_json::from_value(get("analysis")).unwrap_or(None),
            known: serde_json::from_value(get("known")).unwrap_or_default(),
            // Records made before the chain have none (the ideal chain).
            chain: serde_json::from_value(get("chain")).unwrap_or_default(),
        }
    }
}
