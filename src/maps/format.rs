//! The map file format of the module's docs: the document, its checksum and rounding, and
//! [`MapFile`]'s bytes.

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::calibrated::{self, DerivativeDoc};
use super::{Generation, MapError, MapFile, FORMAT, FORMAT_VERSION};
use crate::identify::features::{self, FeatureConfig};
use crate::identify::peak_to_peak::Calibration;
use crate::identify::response_map::{Axis, ResponseMap};
use crate::identify::UncertaintyCalibration;
use crate::rig::Rig;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct FeatureDoc {
    #[serde(flatten)]
    config: FeatureConfig,
    names: Vec<String>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Axes {
    initial_gauge_pressure_pa: Vec<f64>,
    mass_kg: Vec<f64>,
    velocity_m_s: Vec<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Document {
    format: String,
    format_version: u32,
    id: String,
    description: String,
    rig: Rig,
    features: FeatureDoc,
    axes: Axes,
    values: Vec<Option<f64>>,
    peak_to_peak: Calibration,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    uncertainty: Option<UncertaintyCalibration>,
    generation: Generation,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    parameter_derivatives: Vec<DerivativeDoc>,
    checksum: String,
}

pub(crate) fn round_sig(x: f64) -> f64 {
    if !x.is_finite() || x == 0.0 {
        return x;
    }
    format!("{x:.6e}").parse().unwrap_or(x)
}

/// Six significant digits: what an f32 holds exactly through a decimal round trip.
fn round_sig6(x: f64) -> f64 {
    if !x.is_finite() || x == 0.0 {
        return x;
    }
    format!("{x:.5e}").parse().unwrap_or(x)
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// SHA-256 of the canonical form: the document with `"checksum": ""`, keys sorted, compact
/// JSON (what any JSON tool gives with sorted keys), so the checksum can be checked without
/// this program.
pub(crate) fn checksum_of_value(v: &serde_json::Value) -> Result<String, MapError> {
    let mut v = v.clone();
    if let Some(o) = v.as_object_mut() {
        o.insert("checksum".into(), serde_json::Value::String(String::new()));
    }
    let text = serde_json::to_vec(&v).map_err(|e| serialisation_error("the document", e))?;
    Ok(format!("sha256:{}", hex(&Sha256::digest(&text))))
}

/// A map that cannot be written as JSON (a bug, never silently an empty or `null` file).
pub(crate) fn serialisation_error(what: &str, e: serde_json::Error) -> MapError {
    MapError {
        file: what.to_string(),
        problem: format!("could not be serialised as JSON: {e}"),
    }
}

/// Parses a map file's JSON and checks the envelope every map file of the project shares: the
/// `format` string, the `format_version`, and the checksum of the canonical document.
pub(crate) fn open_envelope(
    bytes: &[u8],
    file: &str,
    format: &str,
    version: u32,
    what: &str,
    rebuild: &str,
) -> Result<serde_json::Value, MapError> {
    let err = |problem: String| MapError {
        file: file.to_string(),
        problem,
    };
    let value: serde_json::Value = serde_json::from_slice(bytes)
        .map_err(|e| err(format!("corrupt or truncated JSON ({e})")))?;
    let found = value.get("format").and_then(|v| v.as_str());
    if found != Some(format) {
        return Err(err(format!(
            "not {what} (format {found:?}, expected \"{format}\")"
        )));
    }
    let v = value.get("format_version").and_then(|v| v.as_u64());
    if v != Some(version as u64) {
        return Err(err(format!(
            "format_version {v:?} is not supported (this build reads {version}); rebuild with `{rebuild}`"
        )));
    }
    let expected = checksum_of_value(&value)?;
    let stated = value.get("checksum").and_then(|v| v.as_str()).unwrap_or("");
    if stated != expected {
        return Err(err(format!(
            "checksum mismatch (file says {stated}, content gives {expected}): the file is corrupt or was edited"
        )));
    }
    Ok(value)
}

fn checksum_of(doc: &Document) -> Result<String, MapError> {
    checksum_of_value(&serde_json::to_value(doc).map_err(|e| serialisation_error(&doc.id, e))?)
}

impl MapFile {
    fn to_document(&self) -> Result<Document, MapError> {
        let mut doc = Document {
            format: FORMAT.into(),
            format_version: FORMAT_VERSION,
            id: self.id.clone(),
            description: self.description.clone(),
            rig: self.rig,
            features: FeatureDoc {
                config: self.features,
                names: self.features.names(),
            },
            axes: Axes {
                initial_gauge_pressure_pa: self
                    .map
                    .pressure
                    .0
                    .iter()
                    .map(|&v| round_sig(v))
                    .collect(),
                mass_kg: self.map.mass.0.iter().map(|&v| round_sig(v)).collect(),
                velocity_m_s: self.map.velocity.0.iter().map(|&v| round_sig(v)).collect(),
            },
            values: self
                .map
                .values
                .iter()
                .map(|&v| v.is_finite().then(|| round_sig6(v as f64)))
                .collect(),
            peak_to_peak: Calibration {
                first_shift_s: round_sig(self.peak_to_peak.first_shift_s),
                second_shift_s: round_sig(self.peak_to_peak.second_shift_s),
                impacts: self.peak_to_peak.impacts,
                mean_mass_error: round_sig(self.peak_to_peak.mean_mass_error),
            },
            uncertainty: self.uncertainty.as_ref().map(|u| UncertaintyCalibration {
                response_map: u.response_map.map(|r| r.map(round_sig)),
                response_map_floor: u.response_map_floor.map(|r| r.map(round_sig)),
                peak_to_peak: u.peak_to_peak.map(|r| r.map(round_sig)),
                peak_to_peak_correlation: round_sig(u.peak_to_peak_correlation),
                impacts: u.impacts,
                anytime: u.anytime.iter().map(|r| r.map(round_sig)).collect(),
            }),
            generation: self.generation.clone(),
            parameter_derivatives: self
                .parameter_derivatives
                .iter()
                .map(|d| DerivativeDoc {
                    path: d.path.clone(),
                    step: round_sig(d.step),
                    values: d
                        .map
                        .values
                        .iter()
                        .map(|&v| v.is_finite().then(|| round_sig6(v as f64)))
                        .collect(),
                })
                .collect(),
            checksum: String::new(),
        };
        doc.checksum = checksum_of(&doc)?;
        Ok(doc)
    }

    /// The file's bytes (compact JSON), checksum included.
    pub fn to_bytes(&self) -> Result<Vec<u8>, MapError> {
        let mut v = serde_json::to_vec(&self.to_document()?)
            .map_err(|e| serialisation_error(&self.id, e))?;
        v.push(b'\n');
        Ok(v)
    }

    /// Loads and validates a map from bytes; `file` names it in errors.
    pub fn from_bytes(bytes: &[u8], file: &str) -> Result<MapFile, MapError> {
        let err = |problem: String| MapError {
            file: file.to_string(),
            problem,
        };
        let value = open_envelope(
            bytes,
            file,
            FORMAT,
            FORMAT_VERSION,
            "a response map",
            "impactometer map build",
        )?;
        let doc: Document =
            serde_json::from_value(value).map_err(|e| err(format!("invalid document: {e}")))?;
        doc.rig.validate().map_err(|e| err(format!("rig.{e}")))?;
        doc.features
            .config
            .validate()
            .map_err(|e| err(e.to_string()))?;
        if doc.features.names != doc.features.config.names() {
            return Err(err("features.names do not match the feature options".into()));
        }
        for (name, a, min_len) in [
            (
                "initial_gauge_pressure_pa",
                &doc.axes.initial_gauge_pressure_pa,
                1,
            ),
            ("mass_kg", &doc.axes.mass_kg, 2),
            ("velocity_m_s", &doc.axes.velocity_m_s, 2),
        ] {
            if a.len() < min_len
                || a.iter().any(|v| !v.is_finite())
                || a.windows(2).any(|w| w[1] <= w[0])
            {
                return Err(err(format!(
                    "axes.{name} must hold at least {min_len} finite, strictly increasing values"
                )));
            }
        }
        if doc.axes.mass_kg[0] <= 0.0 || doc.axes.velocity_m_s[0] <= 0.0 {
            return Err(err(
                "axes.mass_kg and axes.velocity_m_s must be positive".into()
            ));
        }
        let k = doc.features.config.len();
        let expected_len = doc.axes.initial_gauge_pressure_pa.len()
            * doc.axes.mass_kg.len()
            * doc.axes.velocity_m_s.len()
            * k;
        if doc.values.len() != expected_len {
            return Err(err(format!(
                "values has {} entries, the axes and features need {expected_len}",
                doc.values.len()
            )));
        }
        if doc.values.iter().flatten().any(|v| !v.is_finite()) {
            return Err(err("values must be finite numbers or null".into()));
        }
        let calibration = match &doc.generation {
            Generation::Simulation { calibration, .. } => calibration.as_ref(),
            Generation::Measurements { .. } => None,
        };
        calibrated::check(calibration, &doc.parameter_derivatives, expected_len).map_err(err)?;
        let nodes = expected_len / k;
        for node in 0..nodes {
            if doc.values[node * k + features::F_FIRST_PEAK].is_none() {
                return Err(err(format!(
                    "node {node} has no first peak: every node needs one"
                )));
            }
        }
        let on_grid = |values: Vec<Option<f64>>| ResponseMap {
            pressure: Axis(doc.axes.initial_gauge_pressure_pa.clone()),
            mass: Axis(doc.axes.mass_kg.clone()),
            velocity: Axis(doc.axes.velocity_m_s.clone()),
            features: k,
            values: values
                .into_iter()
                .map(|v| v.map_or(f32::NAN, |x| x as f32))
                .collect(),
        };
        let parameter_derivatives = doc
            .parameter_derivatives
            .into_iter()
            .map(|d| super::ParameterDerivative {
                path: d.path,
                step: d.step,
                map: on_grid(d.values),
            })
            .collect();
        Ok(MapFile {
            id: doc.id,
            description: doc.description,
            rig: doc.rig,
            features: doc.features.config,
            map: on_grid(doc.values),
            peak_to_peak: doc.peak_to_peak,
            uncertainty: doc.uncertainty,
            generation: doc.generation,
            parameter_derivatives,
            checksum: doc.checksum,
        })
    }

    /// The map after a round trip through its file format (values rounded as stored).
    pub fn normalized(&self) -> Result<MapFile, MapError> {
        MapFile::from_bytes(&self.to_bytes()?, &self.id)
    }
}
