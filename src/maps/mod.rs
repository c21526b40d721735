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

use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use thiserror::Error;

use crate::identify::features::{self, FeatureConfig};
use crate::identify::peak_to_peak::{self, Calibration, Labelled};
use crate::identify::response_map::{Axis, ResponseMap};
use crate::identify::{TraceInput, UncertaintyCalibration};

pub mod uncertainty;
use crate::rig::{velocity_from_drop_height, Rig};
use crate::simulate::{self, StopRule, ValveSpec};
use crate::solver::Tolerances;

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
        let per_trace = samples * 11 * 8 * 2;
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
        if self.scenarios() > 200_000 {
            return Err(format!("{} scenarios; at most 200000", self.scenarios()));
        }
        Ok(())
    }
}

/// A node's contact force and piston acceleration, what the peak-to-peak calibration reads.
type ForceAccel = (Vec<f64>, Vec<f64>);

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
    },
    /// From labelled measured traces.
    Measurements {
        /// The traces, one entry each.
        traces: Vec<SourceTrace>,
    },
}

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
    checksum: String,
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
    /// The file's checksum.
    pub checksum: String,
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
                peak_to_peak: u.peak_to_peak.map(|r| r.map(round_sig)),
                peak_to_peak_correlation: round_sig(u.peak_to_peak_correlation),
                impacts: u.impacts,
                anytime: u.anytime.iter().map(|r| r.map(round_sig)).collect(),
            }),
            generation: self.generation.clone(),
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
        let nodes = expected_len / k;
        for node in 0..nodes {
            if doc.values[node * k + features::F_FIRST_PEAK].is_none() {
                return Err(err(format!(
                    "node {node} has no first peak: every node needs one"
                )));
            }
        }
        Ok(MapFile {
            id: doc.id,
            description: doc.description,
            rig: doc.rig,
            features: doc.features.config,
            map: ResponseMap {
                pressure: Axis(doc.axes.initial_gauge_pressure_pa),
                mass: Axis(doc.axes.mass_kg),
                velocity: Axis(doc.axes.velocity_m_s),
                features: k,
                values: doc
                    .values
                    .into_iter()
                    .map(|v| v.map_or(f32::NAN, |x| x as f32))
                    .collect(),
            },
            peak_to_peak: doc.peak_to_peak,
            uncertainty: doc.uncertainty,
            generation: doc.generation,
            checksum: doc.checksum,
        })
    }

    /// The map after a round trip through its file format (values rounded as stored).
    pub fn normalized(&self) -> Result<MapFile, MapError> {
        MapFile::from_bytes(&self.to_bytes()?, &self.id)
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

/// The grid of a simulation spec: pressure, mass and velocity nodes.
struct Grid {
    ps: Vec<f64>,
    ms: Vec<f64>,
    vs: Vec<f64>,
}

impl Grid {
    fn of(spec: &SimulationSpec) -> Grid {
        Grid {
            ps: spec.pressure_nodes_pa.clone(),
            ms: spec.mass_kg.nodes(),
            vs: spec.velocity_m_s.nodes(),
        }
    }
}

fn cancelled() -> BuildError {
    BuildError(
        "cancelled: the map is no longer wanted (time limit, closed connection or shutdown)".into(),
    )
}

/// Simulates node `node` of the grid (index (ip * nm + im) * nv + iv), extracts its features
/// with the one extractor, and keeps the two channels the peak-to-peak calibration reads; in the
/// cancellation scope `token` (rayon runs nodes on other threads).
fn simulate_node(
    rig: &Rig,
    cfg: &FeatureConfig,
    spec: &SimulationSpec,
    g: &Grid,
    node: usize,
    token: Option<&crate::cancel::Cancel>,
) -> Result<(Vec<f64>, ForceAccel), BuildError> {
    crate::cancel::scope(token, || {
        if crate::cancel::requested() {
            return Err(cancelled());
        }
        let (ps, ms, vs) = (&g.ps, &g.ms, &g.vs);
        let (nm, nv) = (ms.len(), vs.len());
        let (ip, im, iv) = (node / (nm * nv), (node / nv) % nm, node % nv);
        let mut r = *rig;
        r.initial_gauge_pressure_pa = ps[ip];
        let sim = simulate::run(
            &r,
            ms[im],
            vs[iv],
            &ValveSpec::Closed,
            spec.simulated_s(),
            spec.sample_rate_hz,
            &spec.tolerances,
            StopRule::Duration,
        )
        .map_err(|e| {
            BuildError(format!(
                "node p = {} Pa, m = {} kg, v = {} m/s: {e}",
                ps[ip], ms[im], vs[iv]
            ))
        })?;
        let trace = crate::signal::with_pretrigger(&sim.trace, spec.pretrigger_s);
        let mut f =
            features::extract(&trace.contact_force_n, spec.sample_rate_hz, cfg).map_err(|e| {
                BuildError(format!(
                    "node p = {} Pa, m = {} kg, v = {} m/s: {e}",
                    ps[ip], ms[im], vs[iv]
                ))
            })?;
        features::extend_second_peak(&trace.contact_force_n, spec.sample_rate_hz, cfg, &mut f);
        // Only the two channels the peak-to-peak calibration reads are kept.
        Ok((
            f.values,
            (trace.contact_force_n, trace.piston_acceleration_m_s2),
        ))
    })
}

/// Simulates `nodes` (in parallel) and returns their features, in the order given.
fn simulate_nodes<P: Fn() + Sync>(
    rig: &Rig,
    cfg: &FeatureConfig,
    spec: &SimulationSpec,
    nodes: &[usize],
    progress: P,
) -> Result<Vec<Vec<f64>>, BuildError> {
    let g = Grid::of(spec);
    let token = crate::cancel::current();
    nodes
        .par_iter()
        .map(|&node| {
            let r = simulate_node(rig, cfg, spec, &g, node, token.as_ref()).map(|(v, _)| v);
            progress();
            r
        })
        .collect()
}

fn validate_build(rig: &Rig, cfg: &FeatureConfig, spec: &SimulationSpec) -> Result<(), BuildError> {
    rig.validate().map_err(|e| BuildError(format!("rig.{e}")))?;
    cfg.validate().map_err(|e| BuildError(e.to_string()))?;
    spec.validate().map_err(BuildError)
}

/// Builds a map by simulating every node of `spec` on `rig` (in parallel), extracting the
/// features with the one extractor, and calibrating the peak-to-peak shifts on a 5 x 5 x 5
/// subset of the same impacts. `progress` is called once per simulated node.
pub fn build_from_simulation<P: Fn() + Sync>(
    id: &str,
    description: &str,
    rig: &Rig,
    cfg: &FeatureConfig,
    spec: &SimulationSpec,
    progress: P,
) -> Result<MapFile, BuildError> {
    validate_build(rig, cfg, spec)?;
    let all: Vec<usize> = (0..spec.scenarios()).collect();
    let values = simulate_nodes(rig, cfg, spec, &all, progress)?;
    finish_map(id, description, rig, cfg, spec, values)
}

/// Calibrates the peak-to-peak shifts on the 5 x 5 x 5 subset (the paper's 125 cases) and
/// assembles the map from every node's features (in node order).
fn finish_map(
    id: &str,
    description: &str,
    rig: &Rig,
    cfg: &FeatureConfig,
    spec: &SimulationSpec,
    values: Vec<Vec<f64>>,
) -> Result<MapFile, BuildError> {
    let g = Grid::of(spec);
    let (nm, nv) = (g.ms.len(), g.vs.len());
    let pick = |n: usize| -> Vec<usize> {
        let k = n.min(5);
        (0..k)
            .map(|i| if k == 1 { 0 } else { i * (n - 1) / (k - 1) })
            .collect()
    };
    let mut subset = Vec::new();
    for ip in pick(g.ps.len()) {
        for im in pick(nm) {
            for iv in pick(nv) {
                subset.push((ip * nm + im) * nv + iv);
            }
        }
    }
    let token = crate::cancel::current();
    let sims: Vec<(usize, ForceAccel)> = subset
        .par_iter()
        .map(|&node| {
            simulate_node(rig, cfg, spec, &g, node, token.as_ref()).map(|(_, s)| (node, s))
        })
        .collect::<Result<_, _>>()?;
    let labelled: Vec<Labelled> = sims
        .iter()
        .map(|(node, (force, accel))| Labelled {
            force,
            accel,
            sample_rate_hz: spec.sample_rate_hz,
            mass_kg: g.ms[(node / nv) % nm],
            velocity_m_s: g.vs[node % nv],
        })
        .collect();
    // A failed calibration is stored as the elastic one with `impacts: 0`; identifications with
    // such a map say so in their warnings.
    let calibration = peak_to_peak::calibrate(&labelled).unwrap_or_else(|_| Calibration::elastic());
    let map = MapFile {
        id: id.into(),
        description: description.into(),
        rig: *rig,
        features: *cfg,
        map: ResponseMap {
            pressure: Axis(g.ps),
            mass: Axis(g.ms),
            velocity: Axis(g.vs),
            features: cfg.len(),
            values: values.into_iter().flatten().map(|v| v as f32).collect(),
        },
        peak_to_peak: calibration,
        uncertainty: None,
        generation: Generation::Simulation {
            settings: spec.clone(),
            built_by: format!("impactometer {}", env!("CARGO_PKG_VERSION")),
        },
        checksum: String::new(),
    };
    let mut map = map.normalized().map_err(|e| BuildError(e.to_string()))?;
    // The stated uncertainties, measured on held-out impacts of the map as stored.
    map.uncertainty = uncertainty::calibrate(&map);
    map.normalized().map_err(|e| BuildError(e.to_string()))
}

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

/// Format name of a map part file.
pub const PART_FORMAT: &str = "impactometer-map-part";
/// Version of the part format.
pub const PART_FORMAT_VERSION: u32 = 1;

/// One share of a sharded map build: nodes `index, index + count, index + 2 count, ...` of
/// the grid (an interleaved share, so every shard gets light and heavy impacts alike), with
/// everything needed to check that the parts of one map belong together.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MapPart {
    /// Always [`PART_FORMAT`].
    pub format: String,
    /// [`PART_FORMAT_VERSION`].
    pub format_version: u32,
    /// The map's id.
    pub id: String,
    /// The map's description.
    pub description: String,
    /// The rig.
    pub rig: Rig,
    /// Extractor options.
    pub features: FeatureConfig,
    /// The grid and simulation settings.
    pub settings: SimulationSpec,
    /// This shard's index, 0-based.
    pub shard_index: usize,
    /// Number of shards.
    pub shard_count: usize,
    /// Features of this shard's nodes, in node order (`null` where a feature does not exist).
    #[serde(with = "nan_as_null")]
    pub values: Vec<Vec<f64>>,
    /// The program that built it.
    pub built_by: String,
    /// SHA-256 of the canonical document (as for map files).
    pub checksum: String,
}

/// The nodes of shard `index` of `count` over `scenarios` nodes.
pub fn shard_nodes(scenarios: usize, index: usize, count: usize) -> Vec<usize> {
    (index..scenarios).step_by(count.max(1)).collect()
}

/// Builds shard `index` of `count` of the map [`build_from_simulation`] would build.
#[allow(clippy::too_many_arguments)]
pub fn build_shard<P: Fn() + Sync>(
    id: &str,
    description: &str,
    rig: &Rig,
    cfg: &FeatureConfig,
    spec: &SimulationSpec,
    index: usize,
    count: usize,
    progress: P,
) -> Result<MapPart, BuildError> {
    validate_build(rig, cfg, spec)?;
    if count == 0 || index >= count {
        return Err(BuildError(format!(
            "shard {index}/{count}: accepted an index from 0 to count - 1 and a count of at least 1"
        )));
    }
    let nodes = shard_nodes(spec.scenarios(), index, count);
    let values = simulate_nodes(rig, cfg, spec, &nodes, progress)?;
    let mut part = MapPart {
        format: PART_FORMAT.into(),
        format_version: PART_FORMAT_VERSION,
        id: id.into(),
        description: description.into(),
        rig: *rig,
        features: *cfg,
        settings: spec.clone(),
        shard_index: index,
        shard_count: count,
        values,
        built_by: format!("impactometer {}", env!("CARGO_PKG_VERSION")),
        checksum: String::new(),
    };
    part.checksum =
        checksum_of_value(&serde_json::to_value(&part).map_err(|e| BuildError(e.to_string()))?)
            .map_err(|e| BuildError(e.to_string()))?;
    Ok(part)
}

impl MapPart {
    /// The part file's bytes (compact JSON, checksummed).
    pub fn to_bytes(&self) -> Result<Vec<u8>, MapError> {
        let mut v = serde_json::to_vec(self).map_err(|e| serialisation_error(&self.id, e))?;
        v.push(b'\n');
        Ok(v)
    }

    /// Loads and checks a part file; `file` names it in errors.
    pub fn from_bytes(bytes: &[u8], file: &str) -> Result<MapPart, MapError> {
        let value = open_envelope(
            bytes,
            file,
            PART_FORMAT,
            PART_FORMAT_VERSION,
            "a map part file",
            "impactometer map build --shard-count N",
        )?;
        serde_json::from_value(value).map_err(|e| MapError {
            file: file.into(),
            problem: format!("not a valid part file ({e})"),
        })
    }
}

/// Assembles the parts of one sharded build into the map: they must agree on id,
/// description, rig, extractor and settings, come from one shard count, hold every shard
/// exactly once and the right number of nodes each. The result is byte-identical to
/// [`build_from_simulation`] with the same inputs (the peak-to-peak subset is simulated here).
pub fn merge_parts(parts: &[MapPart]) -> Result<MapFile, BuildError> {
    let first = parts
        .first()
        .ok_or_else(|| BuildError("no part files to merge".into()))?;
    let count = first.shard_count;
    for p in parts {
        let same = p.id == first.id
            && p.description == first.description
            && p.rig == first.rig
            && p.features == first.features
            && p.settings == first.settings
            && p.shard_count == count;
        if !same {
            return Err(BuildError(format!(
                "shard {}/{} of map {:?} does not belong with shard {}/{} of map {:?} (id, description, rig, extractor, settings and shard count must agree)",
                p.shard_index, p.shard_count, p.id, first.shard_index, first.shard_count, first.id
            )));
        }
    }
    let mut by_index: Vec<Option<&MapPart>> = vec![None; count];
    for p in parts {
        match by_index.get_mut(p.shard_index) {
            Some(slot @ None) => *slot = Some(p),
            Some(Some(_)) => {
                return Err(BuildError(format!(
                    "shard {}/{count} is given twice",
                    p.shard_index
                )))
            }
            None => {
                return Err(BuildError(format!(
                    "shard index {} is out of range for {count} shards",
                    p.shard_index
                )))
            }
        }
    }
    if let Some(missing) = by_index.iter().position(|p| p.is_none()) {
        return Err(BuildError(format!(
            "shard {missing}/{count} is missing ({} of {count} given)",
            parts.len()
        )));
    }
    let spec = &first.settings;
    validate_build(&first.rig, &first.features, spec)?;
    let n = spec.scenarios();
    let mut values: Vec<Option<Vec<f64>>> = vec![None; n];
    for (k, p) in by_index.iter().flatten().enumerate() {
        let nodes = shard_nodes(n, k, count);
        if nodes.len() != p.values.len() {
            return Err(BuildError(format!(
                "shard {k}/{count} holds {} nodes, the grid gives it {}",
                p.values.len(),
                nodes.len()
            )));
        }
        for (node, v) in nodes.into_iter().zip(&p.values) {
            if v.len() != first.features.len() {
                return Err(BuildError(format!(
                    "shard {k}/{count}: node {node} has {} features, the extractor gives {}",
                    v.len(),
                    first.features.len()
                )));
            }
            values[node] = Some(v.clone());
        }
    }
    let values: Vec<Vec<f64>> = values.into_iter().map(|v| v.unwrap_or_default()).collect();
    finish_map(
        &first.id,
        &first.description,
        &first.rig,
        &first.features,
        spec,
        values,
    )
}

fn key(x: f64) -> i64 {
    // Labels equal to 6 significant digits are the same node.
    (round_sig(x) * 1e6).round() as i64
}

/// Builds a map from labelled measured traces that cover a full pressure x mass x velocity
/// grid (repeated tests of one node are averaged).
pub fn build_from_measurements(
    id: &str,
    description: &str,
    rig: &Rig,
    cfg: &FeatureConfig,
    set: &[LabelledTrace],
) -> Result<MapFile, BuildError> {
    rig.validate().map_err(|e| BuildError(format!("rig.{e}")))?;
    cfg.validate().map_err(|e| BuildError(e.to_string()))?;
    if set.is_empty() {
        return Err(BuildError("no labelled traces".into()));
    }
    let mut rows = Vec::with_capacity(set.len());
    for (i, l) in set.iter().enumerate() {
        let at = |what: String| BuildError(format!("traces[{i}] ({}): {what}", l.name));
        l.trace.validate().map_err(|e| at(e.to_string()))?;
        let p = l
            .trace
            .initial_gauge_pressure_pa
            .ok_or_else(|| at("initial_gauge_pressure_pa is required".into()))?;
        let imp = crate::rig::Impact {
            mass_kg: l.mass_kg,
            velocity_m_s: l.velocity_m_s,
            drop_height_m: l.drop_height_m,
        };
        let (m, v) = imp.resolve().map_err(|e| at(e.to_string()))?;
        let mut f = features::extract(&l.trace.force_n, l.trace.sample_rate_hz, cfg)
            .map_err(|e| at(e.to_string()))?;
        features::extend_second_peak(&l.trace.force_n, l.trace.sample_rate_hz, cfg, &mut f);
        rows.push((p, m, v, f.values));
    }
    type Row = (f64, f64, f64, Vec<f64>);
    let axis = |get: fn(&Row) -> f64| -> Vec<f64> {
        let mut v: Vec<f64> = rows.iter().map(get).map(round_sig).collect();
        v.sort_by(f64::total_cmp);
        v.dedup_by(|a, b| key(*a) == key(*b));
        v
    };
    let (ps, ms, vs) = (axis(|r| r.0), axis(|r| r.1), axis(|r| r.2));
    if ms.len() < 2 || vs.len() < 2 {
        return Err(BuildError(
            "need at least two masses and two velocities".into(),
        ));
    }
    let k = cfg.len();
    let mut sum = vec![0.0; ps.len() * ms.len() * vs.len() * k];
    let mut count = vec![0usize; ps.len() * ms.len() * vs.len()];
    let find = |a: &[f64], x: f64| a.iter().position(|&y| key(y) == key(x)).unwrap_or(0);
    for (p, m, v, f) in &rows {
        let node = (find(&ps, *p) * ms.len() + find(&ms, *m)) * vs.len() + find(&vs, *v);
        count[node] += 1;
        for j in 0..k {
            sum[node * k + j] += f[j];
        }
    }
    if let Some(node) = count.iter().position(|&c| c == 0) {
        let (ip, im, iv) = (
            node / (ms.len() * vs.len()),
            (node / vs.len()) % ms.len(),
            node % vs.len(),
        );
        return Err(BuildError(format!(
            "the traces do not cover a full grid: none at {} Pa, {} kg, {} m/s. Scattered drops are for calibration: `impactometer calibrate MANIFEST -o lab-rig.json` fits the rig to them (POST /v1/calibrations over HTTP), then `impactometer map build --rig lab-rig.json` builds the map by simulation",
            ps[ip], ms[im], vs[iv]
        )));
    }
    let values: Vec<f32> = sum
        .iter()
        .enumerate()
        .map(|(i, s)| (s / count[i / k] as f64) as f32)
        .collect();
    let labelled: Vec<Labelled> = set
        .iter()
        .zip(&rows)
        .filter_map(|(l, r)| {
            l.trace.piston_acceleration_m_s2.as_ref().map(|a| Labelled {
                force: &l.trace.force_n,
                accel: a,
                sample_rate_hz: l.trace.sample_rate_hz,
                mass_kg: r.1,
                velocity_m_s: r.2,
            })
        })
        .collect();
    // A failed calibration is stored as the elastic one with `impacts: 0`; identifications with
    // such a map say so in their warnings.
    let calibration = peak_to_peak::calibrate(&labelled).unwrap_or_else(|_| Calibration::elastic());
    let traces = set
        .iter()
        .zip(&rows)
        .map(|(l, r)| SourceTrace {
            name: l.name.clone(),
            mass_kg: r.1,
            velocity_m_s: r.2,
            initial_gauge_pressure_pa: r.0,
        })
        .collect();
    let map = MapFile {
        id: id.into(),
        description: description.into(),
        rig: *rig,
        features: *cfg,
        map: ResponseMap {
            pressure: Axis(ps),
            mass: Axis(ms),
            velocity: Axis(vs),
            features: k,
            values,
        },
        peak_to_peak: calibration,
        uncertainty: None,
        generation: Generation::Measurements { traces },
        checksum: String::new(),
    };
    map.normalized().map_err(|e| BuildError(e.to_string()))
}
