//! Valve strategies: `strategy` (one impact, Fig. 17b) and `strategy-map` (build, reduction map).

use super::*;
use impactometer::study::plot;

#[derive(Subcommand)]
pub enum StrategyMapCommand {
    /// Optimise the strategies over the reference grid and write the strategy map.
    Build {
        /// Where to write it (or the part file, with --shard).
        #[arg(long, short, default_value = DEFAULT_STRATEGY_MAP_PATH)]
        output: PathBuf,
        /// Strategy map id.
        #[arg(long, default_value = "reference")]
        id: String,
        /// Rig file (JSON, partial; default: the reference rig), e.g. a calibrated lab rig.
        #[arg(long)]
        rig: Option<PathBuf>,
        /// When the valve may first act (s after contact): the decision instant the strategies
        /// are optimised for (default 0.0193, the full feature window). The service picks, per
        /// identification, the strategy map of its rig made for the instant nearest its
        /// decision (the valve acting from the decision when that instant is earlier).
        #[arg(long)]
        decision_time_s: Option<f64>,
        /// Which share of the grid to build.
        #[command(flatten)]
        shard: ShardArgs,
    },
    /// Assemble the part files of a sharded strategy-map build (byte-identical to one machine's).
    Merge(MergeArgs),
    /// Heat map of the peak-force reduction of the recommended strategy over mass x velocity.
    Reduction {
        /// Initial gauge pressure (Pa).
        #[arg(long, default_value_t = 100_000.0)]
        pressure_pa: f64,
        /// Output prefix: PREFIX.csv and PREFIX.svg.
        #[arg(long, default_value = "strategy-reduction")]
        output: PathBuf,
    },
}

/// Recommend a valve strategy for one impact by direct optimisation and write the three
/// force histories (Fig. 17b) as CSV and SVG.
#[derive(Args)]
pub struct StrategyArgs {
    /// What hits the absorber.
    #[command(flatten)]
    pub impact: ImpactArgs,
    /// Initial gauge pressure (Pa).
    #[arg(long, default_value_t = 100_000.0)]
    pub pressure_pa: f64,
    /// Decision instant (s after contact).
    #[arg(long, default_value_t = 0.0193)]
    pub decision_time_s: f64,
    /// Valve lag time constant (s).
    #[arg(long, default_value_t = 0.003)]
    pub valve_lag_s: f64,
    /// Output prefix: PREFIX.csv and PREFIX.svg.
    #[arg(long, default_value = "strategy")]
    pub output: PathBuf,
}

pub fn strategy_command(args: StrategyArgs) -> Result<(), String> {
    let StrategyArgs {
        impact,
        pressure_pa,
        decision_time_s,
        valve_lag_s,
        output,
    } = args;

    use impactometer::strategy::{self, StrategyOptions};
    let (m, v) = impact.impact().resolve().map_err(|e| e.to_string())?;
    let rig = Rig {
        initial_gauge_pressure_pa: pressure_pa,
        ..Rig::default()
    };
    rig.validate().map_err(|e| format!("rig.{e}"))?;
    let opts = StrategyOptions {
        decision_time_s,
        valve_lag_s,
        ..StrategyOptions::default()
    };
    opts.validate(&rig).map_err(|e| e.to_string())?;
    let rec = strategy::optimize(&rig, m, v, &opts).map_err(|e| e.to_string())?;
    let [c, k, r] = strategy::histories(&rig, m, v, &rec, &opts).map_err(|e| e.to_string())?;
    let mut csv = String::from("time_s,closed_contact_force_n,constant_opening_contact_force_n,real_time_contact_force_n\n");
    let n = c.len().max(k.len()).max(r.len());
    let at = |t: &impactometer::Trace, i: usize| {
        t.contact_force_n
            .get(i)
            .map(|x| x.to_string())
            .unwrap_or_default()
    };
    for i in 0..n {
        csv.push_str(&format!(
            "{},{},{},{}\n",
            i as f64 / c.sample_rate_hz,
            at(&c, i),
            at(&k, i),
            at(&r, i)
        ));
    }
    let pts = |t: &impactometer::Trace| {
        t.time_s
            .iter()
            .zip(&t.contact_force_n)
            .map(|(a, b)| (a * 1e3, *b))
            .collect()
    };
    let svg = impactometer::study::plot::line_plot(
        &format!(
            "Fig. 17b: {m} kg at {v:.2} m/s, {:.0} kPa, valve acts at {:.1} ms",
            pressure_pa / 1e3,
            decision_time_s * 1e3
        ),
        "time after first contact (ms)",
        "contact force (N)",
        &[
            impactometer::study::plot::Series {
                name: format!("closed (peak {:.0} N)", rec.closed.peak_force_n),
                points: pts(&c),
            },
            impactometer::study::plot::Series {
                name: format!(
                    "constant opening {:.2} (peak {:.0} N)",
                    rec.best_constant_opening, rec.constant_opening.peak_force_n
                ),
                points: pts(&k),
            },
            impactometer::study::plot::Series {
                name: format!(
                    "real-time control (peak {:.0} N)",
                    rec.real_time.peak_force_n
                ),
                points: pts(&r),
            },
        ],
    )?;
    let (csvp, svgp) = (suffixed(&output, "csv"), suffixed(&output, "svg"));
    std::fs::write(&csvp, csv).map_err(|e| format!("{}: {e}", csvp.display()))?;
    std::fs::write(&svgp, svg).map_err(|e| format!("{}: {e}", svgp.display()))?;
    let mut s = serde_json::to_string_pretty(&rec).map_err(|e| e.to_string())?;
    s.push('\n');
    write_out(&None, &s)
}

/// Runs one `StrategyMapCommand`.
pub fn run(command: StrategyMapCommand) -> Result<(), String> {
    match command {
        StrategyMapCommand::Merge(args) => merge(args),
        StrategyMapCommand::Build {
            output,
            id,
            rig,
            decision_time_s,
            shard,
        } => build(output, id, rig, decision_time_s, shard),
        StrategyMapCommand::Reduction {
            pressure_pa,
            output,
        } => reduction(pressure_pa, output),
    }
}

/// `strategy-map merge`: the parts of a sharded build into the strategy map.
fn merge(args: MergeArgs) -> Result<(), String> {
    use impactometer::strategy::map::{StrategyMap, StrategyPart};
    let loaded = args.read(StrategyPart::from_bytes)?;
    let output = args.output;
    let m = StrategyMap::merge(&loaded)?;
    write_atomically(&output, &m.to_bytes().map_err(|e| e.to_string())?)?;
    eprintln!(
        "merged {} parts into {} ({})",
        loaded.len(),
        output.display(),
        m.checksum
    );
    Ok(())
}

/// `strategy-map build`: optimises the strategies over the reference grid (or one shard of
/// it) and writes the strategy map (or the part file).
fn build(
    output: PathBuf,
    id: String,
    rig: Option<PathBuf>,
    decision_time_s: Option<f64>,
    shard: ShardArgs,
) -> Result<(), String> {
    use impactometer::strategy::{
        map::{StrategyGrid, StrategyMap},
        StrategyOptions,
    };
    let rig = read_rig(&rig)?;
    let options = StrategyOptions {
        decision_time_s: decision_time_s.unwrap_or(StrategyOptions::default().decision_time_s),
        ..StrategyOptions::default()
    };
    options.validate(&rig).map_err(|e| {
        format!(
            "--{}",
            e.to_string().replace("options.", "").replace('_', "-")
        )
    })?;
    let shard = shard.resolve()?;
    let grid = StrategyGrid::reference();
    let n = grid.pressure_nodes_pa.len() * grid.mass_kg.count * grid.velocity_m_s.count;
    let todo = shard.map_or(n, |(k, c)| impactometer::maps::shard_nodes(n, k, c).len());
    let bar = progress_bar(todo, "impacts optimised")?;
    let t0 = std::time::Instant::now();
    if let Some(dir) = output.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    }
    if let Some(sh) = shard {
        let part = StrategyMap::build_shard(&id, &rig, &options, &grid, sh, || bar.inc(1))?;
        bar.finish();
        write_atomically(&output, &part.to_bytes().map_err(|e| e.to_string())?)?;
        eprintln!(
            "wrote shard {}/{} ({} nodes) to {} in {:.1} s",
            sh.0,
            sh.1,
            part.values.len(),
            output.display(),
            t0.elapsed().as_secs_f64()
        );
        return Ok(());
    }
    let m = StrategyMap::build(&id, &rig, &options, &grid, || bar.inc(1))?;
    bar.finish();
    write_atomically(&output, &m.to_bytes().map_err(|e| e.to_string())?)?;
    eprintln!(
        "wrote {} ({}) in {:.1} s",
        output.display(),
        m.checksum,
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}

/// `strategy-map reduction`: the heat map (CSV and SVG) of the recommended strategy's
/// peak-force reduction over mass x velocity at `pressure_pa`.
fn reduction(pressure_pa: f64, output: PathBuf) -> Result<(), String> {
    let sm = load_strategy_map()?;
    let [_, (m0, m1), (v0, v1)] = sm.ranges();
    let (nm, nv) = (37usize, 37usize);
    let ms: Vec<f64> = (0..nm)
        .map(|i| m0 + (m1 - m0) * i as f64 / (nm - 1) as f64)
        .collect();
    let vs: Vec<f64> = (0..nv)
        .map(|i| v0 + (v1 - v0) * i as f64 / (nv - 1) as f64)
        .collect();
    let mut csv = String::from("mass_kg,velocity_m_s,strategy,peak_force_reduction\n");
    let mut values = vec![vec![0.0; nv]; nm];
    for (i, &m) in ms.iter().enumerate() {
        for (j, &v) in vs.iter().enumerate() {
            let r = sm.recommend(pressure_pa, m, v);
            let red = match r.strategy.as_str() {
                "real_time" => r.real_time.reduction,
                "constant_opening" => r.constant_opening.reduction,
                _ => 0.0,
            };
            values[i][j] = 100.0 * red;
            csv.push_str(&format!("{m},{v},{},{red}\n", r.strategy));
        }
    }
    let title = format!(
        "Peak-force reduction (%) of the recommended valve strategy, {:.0} kPa",
        pressure_pa / 1e3
    );
    let labels = plot::Labels {
        title: &title,
        x: "mass (kg)",
        y: "impact velocity (m/s)",
    };
    let field = plot::Field {
        xs: &ms,
        ys: &vs,
        values: &values,
    };
    let svg = plot::heat_map(&labels, &field, &[10.0, 20.0, 30.0], "reduction %")?;
    let (csvp, svgp) = (suffixed(&output, "csv"), suffixed(&output, "svg"));
    std::fs::write(&csvp, csv).map_err(|e| format!("{}: {e}", csvp.display()))?;
    std::fs::write(&svgp, svg).map_err(|e| format!("{}: {e}", svgp.display()))?;
    eprintln!("wrote {} and {}", csvp.display(), svgp.display());
    Ok(())
}
