//! The simulator: `simulate` (one impact) and `ratio-map` (Figs. 4 and 7).

use super::*;

/// Simulate one impact on the rig and print the channels and the scenario analysis.
#[derive(Args)]
pub struct SimulateArgs {
    /// What hits the absorber.
    #[command(flatten)]
    pub impact: ImpactArgs,
    /// Initial gauge pressure of the lower chamber (Pa); overrides the rig file.
    #[arg(long)]
    pub pressure_pa: Option<f64>,
    /// Rig file (JSON, partial: missing fields take the reference rig's defaults).
    #[arg(long)]
    pub rig: Option<PathBuf>,
    /// Simulated time after first contact (s).
    #[arg(long, default_value_t = 0.15)]
    pub duration_s: f64,
    /// Output sampling rate (Hz).
    #[arg(long, default_value_t = 50_000.0)]
    pub sample_rate_hz: f64,
    /// Constant valve opening in [0, 1] (default: closed).
    #[arg(long)]
    pub valve_opening: Option<f64>,
    /// Time the valve opens (s), with --valve-opening.
    #[arg(long, default_value_t = 0.0)]
    pub valve_from_s: f64,
    /// Gaussian noise on force and accelerations, as a fraction of each channel's RMS.
    #[arg(long, default_value_t = 0.0)]
    pub noise: f64,
    /// Noise seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Pre-trigger baseline before first contact (s).
    #[arg(long, default_value_t = 0.0)]
    pub pretrigger_s: f64,
    /// Output format: JSON (channels + summary) or CSV (channels).
    #[arg(long, value_enum, default_value_t = Format::Json)]
    pub format: Format,
    /// Write here instead of standard output.
    #[arg(long, short)]
    pub output: Option<PathBuf>,
    /// Also draw the contact force and piston acceleration to this SVG file.
    #[arg(long)]
    pub plot: Option<PathBuf>,
}

pub fn simulate_command(args: SimulateArgs) -> Result<(), String> {
    let SimulateArgs {
        impact,
        pressure_pa,
        rig,
        duration_s,
        sample_rate_hz,
        valve_opening,
        valve_from_s,
        noise,
        seed,
        pretrigger_s,
        format,
        output,
        plot,
    } = args;

    let mut rig = read_rig(&rig)?;
    if let Some(p) = pressure_pa {
        rig.initial_gauge_pressure_pa = p;
    }
    let scenario = Scenario {
        impact: impact.impact(),
        rig,
        duration_s,
        sample_rate_hz,
        valve: match valve_opening {
            Some(o) => ValveSpec::Constant {
                opening: o,
                from_s: valve_from_s,
            },
            None => ValveSpec::Closed,
        },
        noise: (noise > 0.0).then_some(Noise {
            force_rms_fraction: noise,
            acceleration_rms_fraction: noise,
            seed,
        }),
        pretrigger_s,
        stop: StopRule::Duration,
        tolerances: Default::default(),
    };
    let sim = simulate::simulate(&scenario).map_err(|e| e.to_string())?;
    if let Some(p) = &plot {
        let svg = impactometer::study::plot::trace_plot(
            &sim.trace,
            &format!(
                "{} kg at {:.3} m/s, {:.0} kPa",
                impact.mass_kg,
                scenario.impact.resolve().map(|x| x.1).unwrap_or(f64::NAN),
                scenario.rig.initial_gauge_pressure_pa / 1e3
            ),
        )?;
        std::fs::write(p, svg).map_err(|e| format!("{}: {e}", p.display()))?;
    }
    let text = match format {
        Format::Csv => sim.trace.to_csv(),
        Format::Json => {
            let summary = analysis::analyze_trace(&sim.trace, scenario.rig.stroke_m);
            let mut v = serde_json::to_value(&sim.trace).map_err(|e| e.to_string())?;
            v["summary"] = serde_json::to_value(&summary).map_err(|e| e.to_string())?;
            v["scenario"] = serde_json::to_value(&scenario).map_err(|e| e.to_string())?;
            v["solver"] = serde_json::to_value(sim.stats).map_err(|e| e.to_string())?;
            let mut s = serde_json::to_string(&v).map_err(|e| e.to_string())?;
            s.push('\n');
            s
        }
    };
    write_out(&output, &text)
}

/// The ratio of stage-B to stage-A peak forces over a mass x drop-height grid (Figs. 4, 7).
#[derive(Args)]
pub struct RatioMapArgs {
    /// Initial gauge pressure (Pa).
    #[arg(long, default_value_t = 20_000.0)]
    pub pressure_pa: f64,
    /// Mass range and count: MIN,MAX,N (kg).
    #[arg(long, default_value = "10,190,19", value_parser = parse_range)]
    pub mass_kg: (f64, f64, usize),
    /// Drop-height range and count: MIN,MAX,N (m).
    #[arg(long, default_value = "0.1,1.9,19", value_parser = parse_range)]
    pub drop_height_m: (f64, f64, usize),
    /// Rig file (JSON, partial).
    #[arg(long)]
    pub rig: Option<PathBuf>,
    /// Output prefix: writes PREFIX.csv and PREFIX.svg.
    #[arg(long, default_value = "ratio-map")]
    pub output: PathBuf,
}

pub fn ratio_map_command(args: RatioMapArgs) -> Result<(), String> {
    let RatioMapArgs {
        pressure_pa,
        mass_kg,
        drop_height_m,
        rig,
        output,
    } = args;

    let mut rig = read_rig(&rig)?;
    rig.initial_gauge_pressure_pa = pressure_pa;
    rig.validate().map_err(|e| format!("rig.{e}"))?;
    let grid = ratio_map::Grid::linspace(mass_kg, drop_height_m);
    let bar = indicatif::ProgressBar::new(grid.len() as u64).with_style(
        indicatif::ProgressStyle::with_template(
            "{bar:40} {pos}/{len} scenarios, {elapsed} (eta {eta})",
        )
        .map_err(|e| e.to_string())?,
    );
    let map = ratio_map::compute(&rig, &grid, || bar.inc(1)).map_err(|e| e.to_string())?;
    bar.finish();
    let csv = suffixed(&output, "csv");
    let svg = suffixed(&output, "svg");
    std::fs::write(&csv, map.to_csv()).map_err(|e| format!("{}: {e}", csv.display()))?;
    std::fs::write(&svg, map.to_svg(pressure_pa)?)
        .map_err(|e| format!("{}: {e}", svg.display()))?;
    eprintln!("wrote {} and {}", csv.display(), svg.display());
    Ok(())
}
