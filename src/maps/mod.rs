//! Response-map files: a versioned, self-describing, checksummed JSON format, built from
//! simulations of the project's simulator or from labelled measured traces, and loaded
//! from bytes (only the CLI and the server open files).
//!
//! # Format (version 1)
//!
//! ```text
//! { "format": "impactometer-response-map", "format_version": 1,
//!   "id", "description",
//!   "rig":        the full rig the map was made for (reference-rig JSON names),
//!   "features":   the extractor's options and the feature names, in value order,
//!   "axes":       { "initial_gauge_pressure_pa": [...], "mass_kg": [...], "velocity_m_s": [...] },
//!   "values":     flat, pressure-major, then mass, velocity, feature; null = feature absent,
//!   "peak_to_peak": the calibrated time shifts of Section 5.2,
//!   "generation": how it was made (simulation settings, or the source measurements),
//!   "checksum":   "sha256:<hex>" of the document with "checksum": "", keys sorted, compact }
//! ```
//!
//! Feature values are rounded to 6 significant digits (exact in f32, how they are held in
//! memory), other numbers to 7, so a document re-serialises to the same bytes and the checksum
//! is reproducible.

//!
//! # Code
//!
//! `format.rs` reads and writes the format above, `build.rs` builds a map by simulation (on
//! one machine or in shards that merge into the same bytes), `measured.rs` from labelled lab
//! traces, [`uncertainty`] calibrates the stated uncertainties on held-out impacts.

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::identify::features::FeatureConfig;
use crate::identify::peak_to_peak::Calibration;
use crate::identify::response_map::ResponseMap;
use crate::identify::{TraceInput, UncertaintyCalibration};
use crate::rig::{velocity_from_drop_height, Rig};
use crate::solver::Tolerances;

mod build;
mod calibrated;
mod format;
mod measured;
pub mod uncertainty;

pub use build::{
    build_from_simulation, build_shard, merge_parts, shard_nodes, MapPart, Shard, PART_FORMAT,
    PART_FORMAT_VERSION,
};
pub use calibrated::{build_calibrated, ParameterDerivative};
pub(crate) use format::{checksum_of_value, open_envelope, round_sig, serialisation_error};
pub use measured::build_from_measurements;

/// The `format` string of a map file.
pub const FORMAT: &str = "impactometer-response-map";
/// The format version this build reads and writes.
pub const FORMAT_VERSION: u32 = 1;

/// A map file that failed to load: which file and what is wrong.
#[derive(Debug, Clone, PartialEq, Error)]
#[error("map {file}: {problem}")]
pub struct MapError {
    /// File name (or `embedded`).
    pub file: String,
    /// What is wrong with it.
    pub problem: String,
}

/// A grid axis given as (min, max, count), evenly spaced.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Range {
    /// Lowest node.
    pub min: f64,
    /// Highest node.
    pub max: f64,
    /// Number of nodes.
    pub count: usize,
}

impl Range {
    pub fn nodes(&self) -> Vec<f64> {
        if self.count <= 1 {
            return vec![self.min];
        }
        (0..self.count)
            .map(|i| self.min + (self.max - self.min) * i as f64 / (self.count - 1) as f64)
            .collect()
    }
}

/// Settings of a map built by simulation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct SimulationSpec {
    /// Initial gauge pressure nodes (Pa), strictly increasing.
    pub pressure_nodes_pa: Vec<f64>,
    /// Mass axis (kg).
    pub mass_kg: Range,
    /// Velocity axis (m/s).
    pub velocity_m_s: Range,
    /// Sampling rate of the simulated traces (Hz).
    pub sample_rate_hz: f64,
    /// Simulated time after contact (s).
    pub duration_s: f64,
    /// Pre-trigger baseline before contact (s), so maps see the same onset detection.
    pub pretrigger_s: f64,
    /// Integrator tolerances.
    pub tolerances: Tolerances,
    /// The measurement chain's dynamics the map is built for (sensor, front end, anti-alias,
    /// software filter: [`crate::identify::chain::Chain::dynamics`]); absent: the ideal chain.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub chain: Option<Box<crate::identify::chain::Chain>>,
}

impl SimulationSpec {
    /// The default map: the paper's experimental range (mass 10-55 kg, drop 0.05-0.5 m,
    /// 0-400 kPa), 19 masses x 19 velocities, 50 kHz, on [`reference_pressures`].
    pub fn reference(rig: &Rig) -> SimulationSpec {
        SimulationSpec {
            pressure_nodes_pa: reference_pressures(rig, 400_000.0),
            mass_kg: Range {
                min: 10.0,
                max: 55.0,
                count: 19,
            },
            velocity_m_s: Range {
                min: velocity_from_drop_height(0.05),
                max: velocity_from_drop_height(0.5),
                count: 19,
            },
            sample_rate_hz: 50_000.0,
            duration_s: 0.06,
            pretrigger_s: 0.002,
            tolerances: Tolerances::default(),
            chain: None,
        }
    }

    /// How long each node is simulated: `duration_s`, but no longer than
    /// [`MAP_SIMULATION_HORIZON_S`], past which nothing a map stores is read.
    pub fn simulated_s(&self) -> f64 {
        self.duration_s.min(MAP_SIMULATION_HORIZON_S)
    }

    /// Peak memory of a build (bytes), computed before it starts: per worker thread one node's
    /// trace (11 channels, twice for the pre-trigger copy), the peak-to-peak subset's two
    /// channels (at most 125 nodes), and every node's features (`features` values each).
    pub fn memory_budget_bytes(&self, threads: usize, features: usize) -> u64 {
        let samples = ((self.simulated_s() + self.pretrigger_s.max(0.0)) * self.sample_rate_hz)
            .max(0.0)
            .ceil() as u64
            + 2;
        let k = self
            .chain
            .as_ref()
            .map_or(1, |c| c.oversampling(self.sample_rate_hz)) as u64;
        let per_trace = samples * 11 * 8 * (2 * k + 1);
        let subset = (self.scenarios().min(125) as u64) * samples * 2 * 8;
        let feats = self.scenarios() as u64 * features as u64 * 8 * 2;
        threads.max(1) as u64 * per_trace + subset + feats
    }

    /// Number of simulated scenarios.
    pub fn scenarios(&self) -> usize {
        self.pressure_nodes_pa.len() * self.mass_kg.count * self.velocity_m_s.count
    }

    fn validate(&self) -> Result<(), String> {
        let p = &self.pressure_nodes_pa;
        if p.is_empty()
            || p.len() > 400
            || p.iter().any(|v| !v.is_finite() || *v <= -1.0e5)
            || p.windows(2).any(|w| w[1] <= w[0])
        {
            return Err(
                "pressure_nodes_pa: need 1 to 400 finite, strictly increasing values > -1e5".into(),
            );
        }
        for (name, r, lo) in [
            ("mass_kg", &self.mass_kg, 0.0),
            ("velocity_m_s", &self.velocity_m_s, 0.0),
        ] {
            if !(r.min.is_finite() && r.max.is_finite() && r.min > lo && r.max >= r.min) {
                return Err(format!("{name}: need finite {lo} < min <= max"));
            }
            let need = 2;
            if r.count < need || r.count > 200 || (r.count > 1 && r.max <= r.min) {
                return Err(format!(
                    "{name}: count must be {need} to 200 over a non-empty range"
                ));
            }
        }
        if let Some(c) = &self.chain {
            c.validate().map_err(|e| e.to_string())?;
            if c.dynamics() != **c {
                return Err("chain: a map is built for the chain's dynamics only (sensor, front_end, daq.anti_alias, software_filter); leave out sensitivities, the converter and mains_hz".into());
            }
            for ch in [
                crate::identify::chain::Channel::Force,
                crate::identify::chain::Channel::Acceleration,
            ] {
                let k = c.oversampling(self.sample_rate_hz) as f64;
                c.analog(ch, self.sample_rate_hz * k)
                    .map_err(|e| e.to_string())?;
            }
            if let Some(cfc) = c.software_filter {
                crate::signal::cfc::coefficients(self.sample_rate_hz, cfc, Default::default())
                    .map_err(|e| format!("chain.software_filter: {}", e.message))?;
            }
        }
        if self.scenarios() > 200_000 {
            return Err(format!("{} scenarios; at most 200000", self.scenarios()));
        }
        Ok(())
    }
}

/// Longest stretch of a node's simulation a map build computes (s). The extractor reads at
/// most `lead_s + max(window_s, 40 ms) + 1.5 ms` after the trigger and the peak-to-peak
/// calibration the same, so simulating further changes no byte of the map.
pub const MAP_SIMULATION_HORIZON_S: f64 = 0.1;

/// Pressure nodes of the reference map, denser where the features change fastest with the
/// charge. Below p* = M2 g / A2 the charge cannot lift the piston to the top stop: the
/// piston floats lower, the upper chamber's dead volume grows and the stage-A waveform changes
/// quickly; p* is a node, so the kink between the two regimes sits on the grid. Nodes:
/// 9 on [0, p*], 10 intervals on [p*, 30 kPa], 2.5 kPa steps to 100 kPa, 10 kPa steps above.
pub fn reference_pressures(rig: &Rig, max_pa: f64) -> Vec<f64> {
    let p_star = rig.piston_mass_kg * crate::rig::GRAVITY_M_S2 / rig.lower_area_m2();
    let mut v: Vec<f64> = (0..8).map(|i| p_star * i as f64 / 8.0).collect();
    v.extend((0..10).map(|i| p_star + (30_000.0 - p_star) * i as f64 / 10.0));
    v.extend((0..28).map(|i| 30_000.0 + 2_500.0 * i as f64));
    let mut p = 100_000.0;
    while p <= max_pa + 1e-6 {
        v.push(p);
        p += 10_000.0;
    }
    v.retain(|&x| x <= max_pa);
    v.iter().map(|&x| round_sig(x)).collect()
}

/// One labelled measured trace of a map built from measurements.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct LabelledTrace {
    /// Where it came from (file name, test id).
    #[serde(default)]
    pub name: String,
    /// Known mass (kg).
    pub mass_kg: f64,
    /// Known impact velocity (m/s); or give `drop_height_m`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub velocity_m_s: Option<f64>,
    /// Known drop height (m).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub drop_height_m: Option<f64>,
    /// The trace; `initial_gauge_pressure_pa` is required here.
    pub trace: TraceInput,
}

/// Provenance of a measured node.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct SourceTrace {
    /// Name given with the trace.
    pub name: String,
    /// Mass (kg).
    pub mass_kg: f64,
    /// Velocity (m/s).
    pub velocity_m_s: f64,
    /// Initial gauge pressure (Pa).
    pub initial_gauge_pressure_pa: f64,
}

/// How a map was made.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(tag = "source", rename_all = "snake_case")]
pub enum Generation {
    /// Simulated on the project's simulator.
    Simulation {
        /// The grid and simulation settings.
        settings: SimulationSpec,
        /// Version of impactometer that built it.
        built_by: String,
        /// The covariance of the calibration the rig (and chain) was fitted by, when the map
        /// was built for a calibrated rig (`calibrate --build-maps`); absent otherwise.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        calibration: Option<crate::identify::chain::CalibrationCovariance>,
    },
    /// From labelled measured traces.
    Measurements {
        /// The traces, one entry each.
        traces: Vec<SourceTrace>,
    },
}

/// A loaded, validated map.
#[derive(Debug, Clone, PartialEq)]
pub struct MapFile {
    /// Identifier (what requests name).
    pub id: String,
    /// Human description.
    pub description: String,
    /// The rig it was made for.
    pub rig: Rig,
    /// The extractor options its features were made with.
    pub features: FeatureConfig,
    /// The numeric map.
    pub map: ResponseMap,
    /// Peak-to-peak calibration for the same rig.
    pub peak_to_peak: Calibration,
    /// How the stated uncertainties are made honest (measured on held-out impacts when the
    /// map was built by simulation); `None` for maps built from lab traces.
    pub uncertainty: Option<UncertaintyCalibration>,
    /// Provenance.
    pub generation: Generation,
    /// Per fitted parameter of the calibration in the provenance (gains excepted), the
    /// features' derivative with respect to ln(parameter) on the map's grid; empty for a map
    /// of an uncalibrated rig.
    pub parameter_derivatives: Vec<ParameterDerivative>,
    /// The file's checksum.
    pub checksum: String,
}

impl MapFile {
    /// The measurement chain's dynamics the map was built for (the ideal chain for a map of
    /// measurements or one built without a chain).
    pub fn chain(&self) -> crate::identify::chain::Chain {
        match &self.generation {
            Generation::Simulation { settings, .. } => {
                settings.chain.as_deref().copied().unwrap_or_default()
            }
            Generation::Measurements { .. } => Default::default(),
        }
    }

    /// The calibration covariance of the map's rig, when it was built for a calibrated one.
    pub fn calibration(&self) -> Option<&crate::identify::chain::CalibrationCovariance> {
        match &self.generation {
            Generation::Simulation { calibration, .. } => calibration.as_ref(),
            Generation::Measurements { .. } => None,
        }
    }
}

impl crate::identify::HasReference for MapFile {
    fn reference(&self) -> crate::identify::Reference<'_> {
        crate::identify::Reference {
            id: &self.id,
            rig: &self.rig,
            features: &self.features,
            map: &self.map,
            peak_to_peak: &self.peak_to_peak,
            uncertainty: self.uncertainty.as_ref(),
        }
    }
}

/// Why a map could not be built.
#[derive(Debug, Clone, PartialEq, Error)]
#[error("map build: {0}")]
pub struct BuildError(pub String);

/// Serde for node values that may hold NaN (a feature that does not exist, a strategy without
/// a set point): JSON has no NaN, so it is written as `null` and read back as NaN.
pub(crate) mod nan_as_null {
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub fn serialize<S: Serializer>(v: &[Vec<f64>], s: S) -> Result<S::Ok, S::Error> {
        let o: Vec<Vec<Option<f64>>> = v
            .iter()
            .map(|r| r.iter().map(|x| x.is_finite().then_some(*x)).collect())
            .collect();
        o.serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<Vec<f64>>, D::Error> {
        let o: Vec<Vec<Option<f64>>> = Vec::deserialize(d)?;
        Ok(o.into_iter()
            .map(|r| r.into_iter().map(|x| x.unwrap_or(f64::NAN)).collect())
            .collect())
    }
}
