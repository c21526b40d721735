//! `study`: the sensitivity studies of the seed's Figs. 12-16.

use super::*;

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum StudyName {
    /// Fig. 13: error vs. noise on force, acceleration, both.
    Noise,
    /// Fig. 14: error vs. sampling rate.
    SamplingRate,
    /// Fig. 15: error and time vs. map density (brute force and continuous).
    MapDensity,
    /// Fig. 16: error vs. the force window t_end.
    Window,
    /// Fig. 12: error vs. mass, pressure and velocity.
    ImpactParameters,
    /// The README's accuracy table (held-out impacts, every method and feature set).
    Accuracy,
    /// Deciding early vs. deciding well: peak-force reduction against the decision instant,
    /// and what the anytime identification knows then.
    Decision,
    /// The earliest decision the samples allow (the Cramér-Rao bound) against the anytime
    /// decision, at 1% and 3% noise.
    DecisionLimit,
    /// All of the above.
    All,
}

/// Sensitivity studies of the identification (the seed's Figs. 12-16): CSV + SVG each.
#[derive(Args)]
pub struct StudyArgs {
    /// Which study.
    #[arg(value_enum, default_value_t = StudyName::All)]
    pub name: StudyName,
    /// Output folder.
    #[arg(long, default_value = "docs/figures/studies")]
    pub output_dir: PathBuf,
    /// Impacts per point (the paper used 125).
    #[arg(long, default_value_t = 125)]
    pub impacts: usize,
    /// Map file (default: maps/reference.json, or the embedded map).
    #[arg(long)]
    pub map: Option<PathBuf>,
}

pub fn run(args: StudyArgs) -> Result<(), String> {
    let StudyArgs {
        name,
        output_dir,
        impacts,
        map,
    } = args;

    use impactometer::study::sensitivity as st;
    if !(1..=5000).contains(&impacts) {
        return Err("--impacts: accepted 1 to 5000".into());
    }
    let map_path = map;
    let map = load_map(&map_path)?;
    std::fs::create_dir_all(&output_dir).map_err(|e| format!("{}: {e}", output_dir.display()))?;
    let start = std::time::Instant::now();
    let clock = move || start.elapsed().as_secs_f64();
    let paper = st::paper_impacts(impacts, 125);
    let want = |n: StudyName| name == StudyName::All || name == n;
    let mut tables = Vec::new();
    if want(StudyName::Noise) {
        tables.push(st::noise(
            &map,
            &paper,
            &[0.0, 0.005, 0.01, 0.02, 0.03, 0.05, 0.075, 0.1],
        ));
    }
    if want(StudyName::SamplingRate) {
        tables.push(st::sampling_rate(
            &map,
            &paper,
            &[10e3, 20e3, 30e3, 40e3, 50e3, 75e3, 100e3],
        ));
    }
    if want(StudyName::MapDensity) {
        let (a, b) = st::map_density(
            &map,
            &[10, 25, 50, 100, 250, 500, 1000, 2000, 3000],
            impacts.min(50),
            &clock,
        )?;
        tables.push(a);
        tables.push(b);
    }
    if want(StudyName::Window) {
        tables.push(st::window(
            &map,
            &[
                0.005, 0.0075, 0.01, 0.0125, 0.015, 0.0175, 0.0195, 0.025, 0.03, 0.04,
            ],
            impacts.min(50),
        )?);
    }
    if want(StudyName::Accuracy) {
        tables.push(st::accuracy(&map, impacts.max(200)));
    }
    if want(StudyName::Decision) {
        let times: Vec<f64> = (0..=15).map(|i| 0.005 + 0.001 * i as f64).collect();
        tables.push(impactometer::study::decision::reduction(&map, &times)?);
        tables.push(earlier_action(&map, map_path.as_deref())?);
        let fine: Vec<f64> = (0..=36).map(|i| 0.002 + 0.0005 * i as f64).collect();
        tables.push(impactometer::study::decision::knowledge(
            &map,
            &fine,
            impacts.max(200),
        ));
    }
    if want(StudyName::DecisionLimit) {
        for noise in [0.01, 0.03] {
            tables.push(impactometer::study::decision_limit::study(
                &map,
                impacts.min(200),
                noise,
                25,
            ));
        }
    }
    if want(StudyName::ImpactParameters) {
        let many = impactometer::study::identification::default_impacts(impacts * 2, 12);
        tables.extend(st::impact_parameters(&map, &many, 5));
    }
    for t in &tables {
        let (csv, svg) = (
            output_dir.join(format!("{}.csv", t.name)),
            output_dir.join(format!("{}.svg", t.name)),
        );
        std::fs::write(&csv, t.to_csv()).map_err(|e| format!("{}: {e}", csv.display()))?;
        std::fs::write(&svg, t.to_svg()?).map_err(|e| format!("{}: {e}", svg.display()))?;
        println!("== {} -> {}", t.title, svg.display());
        for line in &t.distributions {
            println!("   {line}");
        }
    }
    eprintln!("studies done in {:.1} s", clock());
    Ok(())
}

/// The decision study's earlier-action table from the strategy maps beside the map (its
/// folder's `strategies/`, default `maps/`) made for its rig with the default options but
/// for the valve's instant.
fn earlier_action(
    map: &impactometer::maps::MapFile,
    map_path: Option<&std::path::Path>,
) -> Result<impactometer::study::sensitivity::Table, String> {
    use impactometer::strategy::StrategyOptions;
    let dir = map_path
        .and_then(|p| p.parent())
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(std::path::Path::new("maps"));
    let all = load_strategy_maps(dir)?;
    let default = StrategyOptions::default();
    let timed: Vec<_> = all
        .iter()
        .filter(|m| {
            impactometer::service::same_rig_but_charge(&m.rig, &map.rig)
                && StrategyOptions {
                    decision_time_s: default.decision_time_s,
                    ..m.options
                } == default
        })
        .collect();
    impactometer::study::decision::earlier_action(&timed)
}
