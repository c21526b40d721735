//! Response maps: `map build` and `map check`.

use super::*;

// Parsed once per run: the size of its largest variant does not matter.
#[allow(clippy::large_enum_variant)]
#[derive(Subcommand)]
pub enum MapCommand {
    /// Build a response map by simulation (default: the reference map) or from labelled traces.
    Build {
        /// Where to write the map.
        #[arg(long, short, default_value = DEFAULT_MAP_PATH)]
        output: PathBuf,
        /// Map id.
        #[arg(long, default_value = "reference")]
        id: String,
        /// Rig file (JSON, partial).
        #[arg(long)]
        rig: Option<PathBuf>,
        /// Build from labelled measured traces instead: a JSON array of
        /// {"name", "mass_kg", "velocity_m_s" | "drop_height_m", "trace": {...}}.
        #[arg(long)]
        from_traces: Option<PathBuf>,
        /// Pressure axis MIN,MAX,N (Pa), evenly spaced (default: the reference nodes).
        #[arg(long, value_parser = parse_axis)]
        pressure_pa: Option<(f64, f64, usize)>,
        /// Mass axis MIN,MAX,N (kg).
        #[arg(long, value_parser = parse_axis)]
        mass_kg: Option<(f64, f64, usize)>,
        /// Drop-height axis MIN,MAX,N (m), converted to evenly spaced velocities.
        #[arg(long, value_parser = parse_axis)]
        drop_height_m: Option<(f64, f64, usize)>,
        /// Measurement chain file (JSON, the identification's `chain` object): the map is
        /// built for its dynamics (sensor, front end, anti-alias, software filter), so that
        /// traces through that chain are compared like with like. Default: the ideal chain.
        #[arg(long)]
        chain: Option<PathBuf>,
        /// Which share of the grid to build.
        #[command(flatten)]
        shard: ShardArgs,
    },
    /// Assemble the part files of a sharded build into the map (byte-identical to building it
    /// on one machine): checks that they belong together and that every shard is there once.
    Merge(MergeArgs),
    /// Load a map file, check it and print its header.
    Check {
        /// The map file.
        file: PathBuf,
    },
}

/// Runs one `MapCommand`.
pub fn run(command: MapCommand) -> Result<(), String> {
    match command {
        MapCommand::Check { file } => check(file),
        MapCommand::Merge(args) => merge(args),
        MapCommand::Build {
            output,
            id,
            rig,
            from_traces,
            pressure_pa,
            mass_kg,
            drop_height_m,
            chain,
            shard,
        } => {
            let shard = shard.resolve()?;
            if chain.is_some() && from_traces.is_some() {
                return Err("--chain: a map from labelled traces is the lab's own chain already; --chain is for simulated maps".into());
            }
            if shard.is_some() && from_traces.is_some() {
                return Err("--shard: only simulated maps are built in shards".into());
            }
            let rig = read_rig(&rig)?;
            let cfg = identify::features::FeatureConfig::default();
            let t0 = std::time::Instant::now();
            let map = match from_traces {
                Some(p) => from_traces_file(&id, &rig, &cfg, &p)?,
                None => {
                    let mut spec = simulation_spec(&rig, pressure_pa, mass_kg, drop_height_m)?;
                    spec.chain = map_chain(&chain)?.map(Box::new);
                    if let Some((k, n)) = shard {
                        let shard = maps::Shard { index: k, count: n };
                        return write_shard(&id, &rig, &cfg, &spec, shard, &output, t0);
                    }
                    simulated(&id, &rig, &cfg, &spec)?
                }
            };
            write_atomically(&output, &map.to_bytes().map_err(|e| e.to_string())?)?;
            eprintln!(
                "wrote {} ({}) in {:.2} s",
                output.display(),
                map.checksum,
                t0.elapsed().as_secs_f64()
            );
            Ok(())
        }
    }
}

/// `map check`: loads the map and prints its header.
fn check(file: PathBuf) -> Result<(), String> {
    let m = load_map(&Some(file))?;
    let r = &m.map;
    println!(
            "{}: {} | pressure {}..{} Pa ({}), mass {}..{} kg ({}), velocity {:.4}..{:.4} m/s ({}), {} features | {}",
            m.id, m.description, r.pressure.min(), r.pressure.max(), r.pressure.len(), r.mass.min(), r.mass.max(), r.mass.len(),
            r.velocity.min(), r.velocity.max(), r.velocity.len(), r.features, m.checksum
        );
    Ok(())
}

/// `map merge`: the parts of a sharded build into the map.
fn merge(args: MergeArgs) -> Result<(), String> {
    let loaded = args.read(maps::MapPart::from_bytes)?;
    let output = args.output;
    let t0 = std::time::Instant::now();
    let map = maps::merge_parts(&loaded).map_err(|e| e.to_string())?;
    write_atomically(&output, &map.to_bytes().map_err(|e| e.to_string())?)?;
    eprintln!(
        "merged {} parts into {} ({}) in {:.2} s",
        loaded.len(),
        output.display(),
        map.checksum,
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}

/// `map build --from-traces FILE`: the map of a JSON array of labelled traces.
fn from_traces_file(
    id: &str,
    rig: &Rig,
    cfg: &identify::features::FeatureConfig,
    p: &std::path::Path,
) -> Result<MapFile, String> {
    let text = std::fs::read_to_string(p).map_err(|e| format!("{}: {e}", p.display()))?;
    let set: Vec<maps::LabelledTrace> =
        serde_json::from_str(&text).map_err(|e| format!("{}: {e}", p.display()))?;
    maps::build_from_measurements(
        id,
        &format!(
            "built from {} labelled traces in {}",
            set.len(),
            p.display()
        ),
        rig,
        cfg,
        &set,
    )
    .map_err(|e| e.to_string())
}

/// The reference spec of `rig` with the axes the flags give (pressure and mass evenly
/// spaced, drop heights converted to evenly spaced velocities).
fn simulation_spec(
    rig: &Rig,
    pressure_pa: Option<(f64, f64, usize)>,
    mass_kg: Option<(f64, f64, usize)>,
    drop_height_m: Option<(f64, f64, usize)>,
) -> Result<SimulationSpec, String> {
    let mut spec = SimulationSpec::reference(rig);
    if let Some((a, b, n)) = pressure_pa {
        spec.pressure_nodes_pa = maps::Range {
            min: a,
            max: b,
            count: n,
        }
        .nodes();
    }
    if let Some((a, b, n)) = mass_kg {
        spec.mass_kg = maps::Range {
            min: a,
            max: b,
            count: n,
        };
    }
    if let Some((a, b, n)) = drop_height_m {
        if !(a > 0.0 && b >= a) {
            return Err("--drop-height-m: need 0 < MIN <= MAX".into());
        }
        spec.velocity_m_s = maps::Range {
            min: impactometer::rig::velocity_from_drop_height(a),
            max: impactometer::rig::velocity_from_drop_height(b),
            count: n,
        };
    }
    Ok(spec)
}

/// The chain's dynamics a map is built for (`None`: the ideal chain), from `--chain`; says
/// on stderr what of the file a map does not use.
fn map_chain(path: &Option<PathBuf>) -> Result<Option<identify::chain::Chain>, String> {
    let Some(c) = read_chain(path)? else {
        return Ok(None);
    };
    let d = c.dynamics();
    if d != c {
        eprintln!(
            "note: the map is built for the chain's dynamics only; its sensitivities, converter and mains frequency are declared on each identification"
        );
    }
    Ok((!d.is_ideal()).then_some(d))
}

/// The description a simulated map carries: its axes' ranges (and its chain's dynamics).
fn description(spec: &SimulationSpec) -> String {
    let chain = spec.chain.as_ref().map_or(String::new(), |c| {
        format!(
            ", for the chain {}",
            serde_json::to_string(&c).unwrap_or_default()
        )
    });
    format!(
        "simulated response map: {}-{} kPa, {}-{} kg, {:.3}-{:.3} m/s{chain}",
        spec.pressure_nodes_pa[0] / 1e3,
        spec.pressure_nodes_pa[spec.pressure_nodes_pa.len() - 1] / 1e3,
        spec.mass_kg.min,
        spec.mass_kg.max,
        spec.velocity_m_s.min,
        spec.velocity_m_s.max
    )
}

/// The map built by simulation on this machine, with a progress bar.
fn simulated(
    id: &str,
    rig: &Rig,
    cfg: &identify::features::FeatureConfig,
    spec: &SimulationSpec,
) -> Result<MapFile, String> {
    let bar = progress_bar(spec.scenarios(), "scenarios")?;
    let description = description(spec);
    let m = maps::build_from_simulation(id, &description, rig, cfg, spec, || bar.inc(1))
        .map_err(|e| e.to_string())?;
    bar.finish();
    Ok(m)
}

/// `map build --shard K/N`: builds one shard and writes its part file to `output`.
fn write_shard(
    id: &str,
    rig: &Rig,
    cfg: &identify::features::FeatureConfig,
    spec: &SimulationSpec,
    shard: maps::Shard,
    output: &std::path::Path,
    t0: std::time::Instant,
) -> Result<(), String> {
    let bar = progress_bar(
        maps::shard_nodes(spec.scenarios(), shard.index, shard.count).len(),
        "scenarios",
    )?;
    let description = description(spec);
    let part = maps::build_shard(id, &description, rig, cfg, spec, shard, || bar.inc(1))
        .map_err(|e| e.to_string())?;
    bar.finish();
    if let Some(dir) = output.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    }
    write_atomically(output, &part.to_bytes().map_err(|e| e.to_string())?)?;
    eprintln!(
        "wrote shard {}/{} ({} nodes) to {} in {:.2} s",
        shard.index,
        shard.count,
        part.values.len(),
        output.display(),
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}
