//! Maps built by simulation: every node of the grid simulated with the project's simulator
//! and read by the one feature extractor, on one machine ([`build_from_simulation`]) or in
//! shards ([`build_shard`], [`MapPart`]) that [`merge_parts`] joins into the same bytes.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::{
    checksum_of_value, open_envelope, serialisation_error, uncertainty, BuildError, Generation,
    MapError, MapFile, SimulationSpec,
};
use crate::identify::features::{self, FeatureConfig};
use crate::identify::peak_to_peak::{self, Calibration, Labelled};
use crate::identify::response_map::{Axis, ResponseMap};
use crate::rig::Rig;
use crate::signal::Trace;
use crate::simulate::{self, StopRule, ValveSpec};

/// A node's contact force and piston acceleration, what the peak-to-peak calibration reads.
type ForceAccel = (Vec<f64>, Vec<f64>);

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
        let at = |e: String| {
            BuildError(format!(
                "node p = {} Pa, m = {} kg, v = {} m/s: {e}",
                ps[ip], ms[im], vs[iv]
            ))
        };
        let trace = node_trace(&r, (ms[im], vs[iv]), spec).map_err(at)?;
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

/// A node's trace as the map's chain delivers it (the ideal chain: as simulated): simulated
/// at the chain's oversampled rate, the pre-trigger prepended, the force and acceleration
/// through the chain's analog links, every k-th sample kept, then its software filter.
fn node_trace(rig: &Rig, impact: (f64, f64), spec: &SimulationSpec) -> Result<Trace, String> {
    let fs = spec.sample_rate_hz;
    let chain = spec.chain.as_deref().copied().unwrap_or_default();
    let k = chain.oversampling(fs);
    let sim = simulate::run_with(
        rig,
        impact,
        &ValveSpec::Closed,
        &simulate::Recording {
            duration_s: spec.simulated_s(),
            sample_rate_hz: fs * k as f64,
            stop: StopRule::Duration,
        },
        &spec.tolerances,
    )
    .map_err(|e| e.to_string())?;
    if spec.chain.is_none() {
        return Ok(crate::signal::with_pretrigger(
            &sim.trace,
            spec.pretrigger_s,
        ));
    }
    // The pre-trigger a whole number of the map's samples, so that the kept samples fall on
    // the ideal map's instants.
    let pre = (spec.pretrigger_s * fs).round() / fs;
    let mut fine = crate::signal::with_pretrigger(&sim.trace, pre);
    chain.apply_analog(&mut fine).map_err(|e| e.to_string())?;
    let mut trace = crate::signal::decimate(&fine, k);
    trace.sample_rate_hz = fs;
    chain
        .software(&mut trace.contact_force_n, fs, "chain.software_filter")
        .map_err(|e| e.to_string())?;
    chain
        .software(
            &mut trace.piston_acceleration_m_s2,
            fs,
            "chain.software_filter",
        )
        .map_err(|e| e.to_string())?;
    Ok(trace)
}

/// Simulates `nodes` (in parallel) and returns their features, in the order given.
pub(super) fn simulate_nodes<P: Fn() + Sync>(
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

pub(super) fn validate_build(
    rig: &Rig,
    cfg: &FeatureConfig,
    spec: &SimulationSpec,
) -> Result<(), BuildError> {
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
            calibration: None,
        },
        parameter_derivatives: Vec::new(),
        checksum: String::new(),
    };
    let mut map = map.normalized().map_err(|e| BuildError(e.to_string()))?;
    // The stated uncertainties, measured on held-out impacts of the map as stored.
    map.uncertainty = uncertainty::calibrate(&map);
    map.normalized().map_err(|e| BuildError(e.to_string()))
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
    #[serde(with = "super::nan_as_null")]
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

/// Which share of a sharded build: nodes `index, index + count, ...` ([`shard_nodes`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    /// This shard's index, from 0 to `count - 1`.
    pub index: usize,
    /// How many shards the build is cut into (at least 1).
    pub count: usize,
}

/// Builds shard `shard` of the map [`build_from_simulation`] would build.
pub fn build_shard<P: Fn() + Sync>(
    id: &str,
    description: &str,
    rig: &Rig,
    cfg: &FeatureConfig,
    spec: &SimulationSpec,
    shard: Shard,
    progress: P,
) -> Result<MapPart, BuildError> {
    let Shard { index, count } = shard;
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
