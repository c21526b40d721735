//! `calibrate`: fit the rig to a lab's labelled drops, then (optionally) build its maps.

use super::*;
use impactometer::calibrate::{self, Manifest, Parameter};
use impactometer::study::plot::{line_plot, Series};

/// Fit the rig's parameters to labelled drops (model updating) and write the fitted rig.
///
/// The manifest (JSON) lists the drops: {"drops": [{"file": "drop01.csv", "mass_kg": 30,
/// "drop_height_m": 0.2 (or "velocity_m_s"), "initial_gauge_pressure_pa": 200000}, ...],
/// "rig": {...} (optional starting rig), "fit": [{"path": "contact.stiffness_n_m"}, ...]
/// (optional)}. Files (JSON, CSV, UFF 58/58b) are relative to the manifest.
#[derive(Args)]
pub struct CalibrateArgs {
    /// The manifest.
    pub manifest: PathBuf,
    /// Starting rig (JSON, partial); overrides the manifest's.
    #[arg(long)]
    pub rig: Option<PathBuf>,
    /// A parameter to fit, PATH or PATH:LOWER:UPPER; repeat for several (default: the
    /// bumper's stiffness and damping, the piston mass and the seal friction).
    #[arg(long = "fit")]
    pub fit: Vec<String>,
    /// Compared window after contact (s, default 0.04).
    #[arg(long)]
    pub window_s: Option<f64>,
    /// Starts of the optimisation (default 3).
    #[arg(long)]
    pub starts: Option<usize>,
    /// Where to write the fitted rig (JSON; the starting rig with the fitted fields replaced).
    #[arg(long, short)]
    pub output: Option<PathBuf>,
    /// Where to write the report (JSON; default: standard output).
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Folder for the overlay plots: measured, fitted and starting-rig force, one SVG per drop.
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Then build the fitted rig's response map and strategy map under this id:
    /// MAPS_DIR/ID.json and MAPS_DIR/strategies/ID.json, which `serve` and `identify` pick up.
    #[arg(long)]
    pub build_maps: Option<String>,
    /// The maps folder for --build-maps.
    #[arg(long, default_value = "maps")]
    pub maps_dir: PathBuf,
    /// With --build-maps: the earlier decision instants (ms after contact) to build the fitted
    /// rig's strategy maps for as well (ID-act-Tms.json), so an anytime decision's valve acts
    /// with the one nearest it; empty for none.
    #[arg(long, default_value = "3,5,7.5,10,15", value_parser = parse_ms_list)]
    pub act_times_ms: MsList,
    /// Units of unlabelled UFF records.
    #[command(flatten)]
    pub units: UnitArgs,
}

pub fn run(a: CalibrateArgs) -> Result<(), String> {
    let req = request(&a)?;
    if let Some(id) = &a.build_maps {
        if !impactometer::service::valid_map_id(id) {
            return Err(format!(
                "--build-maps: got '{id}', accepted: 1 to 64 characters of a-z, 0-9, '-', '_'"
            ));
        }
        eprintln!("calibrating, then building the response map and the strategy map '{id}' of the fitted rig (a minute or so on 2 cores)...");
    }
    let t0 = std::time::Instant::now();
    // Through the library's door, as POST /v1/calibrations.
    let service = impactometer::service::Service::new(
        Vec::new(),
        None,
        impactometer::service::Limits::local(),
    );
    let (rep, built) = service
        .calibrate(&req, a.build_maps.as_deref())
        .map_err(|e| e.to_string())?;
    print_report(&rep, t0);
    if let Some(o) = &a.output {
        let mut s = serde_json::to_string_pretty(&rep.rig).map_err(|e| e.to_string())?;
        s.push('\n');
        write_atomically(o, s.as_bytes())?;
        eprintln!("wrote the fitted rig to {}", o.display());
    }
    let mut s = serde_json::to_string_pretty(&rep).map_err(|e| e.to_string())?;
    s.push('\n');
    write_out(&a.report, &s)?;
    if let Some(dir) = &a.plot {
        write_overlays(dir, &req, &rep)?;
    }
    if let Some((map, sm)) = built {
        write_maps(&map, &sm, &a.maps_dir)?;
        build_act_time_maps(&map.id, &rep.rig, &a.act_times_ms.0, &a.maps_dir)?;
    }
    Ok(())
}

/// The calibration request of the manifest (its files read relative to it), with the flags'
/// overrides.
fn request(a: &CalibrateArgs) -> Result<calibrate::CalibrationRequest, String> {
    let text = std::fs::read(&a.manifest).map_err(|e| format!("{}: {e}", a.manifest.display()))?;
    let manifest =
        Manifest::from_bytes(&text).map_err(|e| format!("{}: {e}", a.manifest.display()))?;
    let base = a
        .manifest
        .parent()
        .map(|p| p.to_path_buf())
        .unwrap_or_default();
    let mut req = manifest
        .into_request(|d| {
            let path = base.join(&d.file);
            read_trace_file_with(
                &path,
                d.sample_rate_hz,
                d.initial_gauge_pressure_pa,
                &a.units,
            )
            .map(|(t, _)| t)
            .map_err(|e| impactometer::InvalidField::new("file", e))
        })
        .map_err(|e| format!("{}: {e}", a.manifest.display()))?;
    if a.rig.is_some() {
        req.rig = read_rig(&a.rig)?;
    }
    if !a.fit.is_empty() {
        req.fit = a
            .fit
            .iter()
            .map(|s| Parameter::parse(s))
            .collect::<Result<_, _>>()
            .map_err(|e| format!("--fit: {e}"))?;
    }
    if let Some(w) = a.window_s {
        req.window_s = w;
    }
    if let Some(n) = a.starts {
        req.starts = n;
    }
    Ok(req)
}

/// Prints the fit's summary, each parameter's verdict and the warnings to stderr.
fn print_report(rep: &calibrate::CalibrationReport, t0: std::time::Instant) {
    eprintln!(
        "calibrated {} parameters on {} drops in {:.1} s ({} simulations): reduced chi-square {:.3}",
        rep.parameters.len(),
        rep.drops.len(),
        t0.elapsed().as_secs_f64(),
        rep.simulations,
        rep.reduced_chi_square
    );
    for p in &rep.parameters {
        eprintln!(
            "  {:<44} {:>12.5e} -> {:>12.5e}  +- {:<10} {}",
            p.path,
            p.initial,
            p.value,
            p.sigma.map_or("n/a".into(), |s| format!("{s:.2e}")),
            match &p.reason {
                None => "determined".to_string(),
                Some(r) => format!("poorly determined: {r}"),
            }
        );
    }
    for w in &rep.warnings {
        eprintln!("warning: {w}");
    }
}

/// Writes one SVG per drop into `dir`: measured force, and simulated at the fitted and at the
/// starting rig.
fn write_overlays(
    dir: &std::path::Path,
    req: &calibrate::CalibrationRequest,
    rep: &calibrate::CalibrationReport,
) -> Result<(), String> {
    std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let fitted = calibrate::overlays(req, &rep.rig, &rep.chain).map_err(|e| e.to_string())?;
    let start = calibrate::overlays(req, &req.rig, &req.chain).ok();
    for (k, o) in fitted.iter().enumerate() {
        let pts = |y: &[f64]| -> Vec<(f64, f64)> {
            o.time_ms.iter().copied().zip(y.iter().copied()).collect()
        };
        let mut series = vec![
            Series {
                name: "measured".into(),
                points: pts(&o.measured_n),
            },
            Series {
                name: "simulated, fitted rig".into(),
                points: pts(&o.simulated_n),
            },
        ];
        if let Some(s) = start.as_ref().and_then(|v| v.get(k)) {
            series.push(Series {
                name: "simulated, starting rig".into(),
                points: pts(&s.simulated_n),
            });
        }
        let svg = line_plot(
            &format!(
                "{} (residual {:.2} x noise)",
                o.name, rep.drops[k].residual_to_noise
            ),
            "time after t_ref (ms)",
            "contact force (N)",
            &series,
        )?;
        let f = dir.join(format!("drop-{k:02}.svg"));
        std::fs::write(&f, svg).map_err(|e| format!("{}: {e}", f.display()))?;
    }
    eprintln!("wrote {} overlay plots to {}", fitted.len(), dir.display());
    Ok(())
}

/// The fitted rig's strategy maps for acting at earlier instants (what the reference rig ships
/// as maps/strategies/reference-act-*.json).
fn build_act_time_maps(
    id: &str,
    rig: &Rig,
    times_ms: &[f64],
    dir: &std::path::Path,
) -> Result<(), String> {
    use impactometer::strategy::{
        map::{StrategyGrid, StrategyMap},
        StrategyOptions,
    };
    for &t in times_ms {
        let options = StrategyOptions {
            decision_time_s: t * 1e-3,
            ..StrategyOptions::default()
        };
        options
            .validate(rig)
            .map_err(|e| format!("--act-times-ms {t}: {e}"))?;
        let sid = format!("{id}-act-{}ms", format!("{t}").replace('.', "_"));
        let t0 = std::time::Instant::now();
        let sm = StrategyMap::build(&sid, rig, &options, &StrategyGrid::reference(), || {})?;
        let out = dir.join("strategies").join(format!("{sid}.json"));
        write_atomically(&out, &sm.to_bytes().map_err(|e| e.to_string())?)?;
        eprintln!(
            "wrote {} ({}) in {:.1} s",
            out.display(),
            sm.checksum,
            t0.elapsed().as_secs_f64()
        );
    }
    Ok(())
}

/// The response map and the strategy map of the fitted rig, written into the maps folder
/// (MAPS_DIR/ID.json and MAPS_DIR/strategies/ID.json).
fn write_maps(
    map: &MapFile,
    sm: &impactometer::strategy::map::StrategyMap,
    dir: &std::path::Path,
) -> Result<(), String> {
    let sdir = dir.join("strategies");
    std::fs::create_dir_all(&sdir).map_err(|e| format!("{}: {e}", sdir.display()))?;
    let out = dir.join(format!("{}.json", map.id));
    write_atomically(&out, &map.to_bytes().map_err(|e| e.to_string())?)?;
    eprintln!("wrote {} ({})", out.display(), map.checksum);
    let out = sdir.join(format!("{}.json", sm.id));
    write_atomically(&out, &sm.to_bytes().map_err(|e| e.to_string())?)?;
    eprintln!("wrote {} ({})", out.display(), sm.checksum);
    Ok(())
}

/// A comma-separated list of instants (ms); the empty string is the empty list.
#[derive(Debug, Clone, PartialEq)]
pub struct MsList(pub Vec<f64>);

fn parse_ms_list(s: &str) -> Result<MsList, String> {
    s.split(',')
        .map(str::trim)
        .filter(|t| !t.is_empty())
        .map(|t| {
            t.parse::<f64>()
                .map_err(|e| format!("{t:?} is not a number of ms ({e})"))
        })
        .collect::<Result<Vec<f64>, String>>()
        .map(MsList)
}
