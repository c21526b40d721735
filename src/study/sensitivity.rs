//! The seed's sensitivity studies (Figs. 12-16) on our simulator: identification error
//! against noise, sampling rate, map density, the integration window t_end, and the impact
//! parameters. Each study returns a [`Table`] (CSV + SVG via [`Table::to_csv`] and
//! [`Table::to_svg`]) and the full error distributions.
//!
//! Timing (the map-density study's time per identification) needs a clock, which this pure
//! library does not read: the caller passes one.

use serde::Serialize;

use super::identification::{evaluate, random_impacts, stats, Impact, Measurement, Outcome, Stats};
use super::plot::{line_plot, Series};
use crate::identify::features::{self, FeatureConfig, FeatureSet};
use crate::identify::response_map::{DenseGrid, Target};
use crate::identify::{Method, Options};
use crate::maps::{self, MapFile, Range, SimulationSpec};
use crate::rig::velocity_from_drop_height;

/// A study's result: x values and one or more y columns.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Table {
    /// File stem, e.g. `noise`.
    pub name: String,
    /// Plot title.
    pub title: String,
    /// x axis label (and CSV column).
    pub x_label: String,
    /// y axis label.
    pub y_label: String,
    /// Column names.
    pub columns: Vec<String>,
    /// Rows: x, then one value per column.
    pub rows: Vec<(f64, Vec<f64>)>,
    /// Full distributions, one line per (column, x).
    pub distributions: Vec<String>,
}

impl Table {
    /// CSV with a header.
    pub fn to_csv(&self) -> String {
        let quote = |c: &str| format!("\"{}\"", c.replace('"', "'"));
        let header: Vec<String> = self.columns.iter().map(|c| quote(c)).collect();
        let mut s = format!("{},{}\n", quote(&self.x_label), header.join(","));
        for (x, ys) in &self.rows {
            let vals: Vec<String> = ys.iter().map(|v| format!("{v}")).collect();
            s.push_str(&format!("{x},{}\n", vals.join(",")));
        }
        s
    }

    /// Line plot of every column against x.
    pub fn to_svg(&self) -> Result<String, String> {
        let series: Vec<Series> = self
            .columns
            .iter()
            .enumerate()
            .map(|(j, c)| Series {
                name: c.clone(),
                points: self
                    .rows
                    .iter()
                    .filter(|r| r.1[j].is_finite())
                    .map(|r| (r.0, r.1[j]))
                    .collect(),
            })
            .collect();
        line_plot(&self.title, &self.x_label, &self.y_label, &series)
    }
}

fn describe(label: &str, x: f64, s: &Stats) -> String {
    format!(
        "{label} @ {x}: mean {:.4} median {:.4} p95 {:.4} worst {:.4} failures {}",
        s.mean, s.median, s.p95, s.worst, s.failures
    )
}

/// The paper's 125 cases of Section 5.3: mass 10-50 kg, velocity 1-3 m/s, 20-400 kPa (here
/// drawn at random, seeded, inside the reference map).
pub fn paper_impacts(n: usize, seed: u64) -> Vec<Impact> {
    let (h_lo, h_hi) = (1.0f64.powi(2) / (2.0 * 9.81), 3.0f64.powi(2) / (2.0 * 9.81));
    random_impacts(
        n,
        seed,
        (10.0, 50.0),
        (h_lo.max(0.051), h_hi.min(0.499)),
        (20_000.0, 400_000.0),
    )
}

fn mass_errors(out: &[Outcome]) -> Stats {
    stats(out.iter().map(|o| o.mass_error))
}

/// Fig. 13: mean mass error against noise on the force, the acceleration, and both.
pub fn noise(map: &MapFile, impacts: &[Impact], levels: &[f64]) -> Table {
    let mut rows = Vec::new();
    let mut dist = Vec::new();
    let cases: [(&str, bool, bool); 3] = [
        ("force", true, false),
        ("acceleration", false, true),
        ("both", true, true),
    ];
    let methods = [
        ("response map", Method::ResponseMap),
        ("peak-to-peak", Method::PeakToPeak),
    ];
    let mut columns = Vec::new();
    for (mn, _) in methods {
        for (cn, _, _) in cases {
            columns.push(format!("{mn}, noise on {cn}"));
        }
    }
    for &level in levels {
        let mut ys = Vec::new();
        for (mn, method) in methods {
            for (cn, f, a) in cases {
                let meas = Measurement {
                    force_noise: if f { level } else { 0.0 },
                    acceleration_noise: if a { level } else { 0.0 },
                    ..Measurement::default()
                };
                let out = evaluate(
                    map,
                    impacts,
                    &meas,
                    &Options {
                        method,
                        ..Options::default()
                    },
                );
                let s = mass_errors(&out);
                dist.push(describe(&format!("{mn}, noise on {cn}"), level, &s));
                ys.push(s.mean);
            }
        }
        rows.push((level * 100.0, ys));
    }
    Table {
        name: "noise".into(),
        title: "Mean mass error vs. noise (Fig. 13)".into(),
        x_label: "noise RMS (% of channel RMS)".into(),
        y_label: "mean relative mass error".into(),
        columns,
        rows,
        distributions: dist,
    }
}

/// Fig. 14: mean mass error against the sampling rate (noise-free and 1% noise).
pub fn sampling_rate(map: &MapFile, impacts: &[Impact], rates_hz: &[f64]) -> Table {
    let mut rows = Vec::new();
    let mut dist = Vec::new();
    let combos = [
        ("peak-to-peak, no noise", Method::PeakToPeak, 0.0),
        ("response map, no noise", Method::ResponseMap, 0.0),
        ("response map, 1% noise", Method::ResponseMap, 0.01),
    ];
    for &fs in rates_hz {
        let mut ys = Vec::new();
        for (name, method, noise) in combos {
            let meas = Measurement {
                sample_rate_hz: fs,
                force_noise: noise,
                acceleration_noise: noise,
                ..Measurement::default()
            };
            let s = mass_errors(&evaluate(
                map,
                impacts,
                &meas,
                &Options {
                    method,
                    ..Options::default()
                },
            ));
            dist.push(describe(name, fs, &s));
            ys.push(s.mean);
        }
        rows.push((fs / 1000.0, ys));
    }
    Table {
        name: "sampling-rate".into(),
        title: "Mean mass error vs. sampling rate (Fig. 14)".into(),
        x_label: "sampling rate (kHz)".into(),
        y_label: "mean relative mass error".into(),
        columns: combos.iter().map(|c| c.0.to_string()).collect(),
        rows,
        distributions: dist,
    }
}

/// The paper's map of Section 6.3: 10 masses 10-50 kg x 10 drop heights 0.05-0.5 m at one
/// pressure, with the given extractor options.
pub fn paper_map(
    map: &MapFile,
    pressure_pa: f64,
    cfg: &FeatureConfig,
    n: usize,
) -> Result<MapFile, maps::BuildError> {
    let spec = SimulationSpec {
        pressure_nodes_pa: vec![pressure_pa],
        mass_kg: Range {
            min: 10.0,
            max: 50.0,
            count: n,
        },
        velocity_m_s: Range {
            min: velocity_from_drop_height(0.05),
            max: velocity_from_drop_height(0.5),
            count: n,
        },
        duration_s: (cfg.window_s + 0.04).max(0.06),
        ..SimulationSpec::reference(&map.rig)
    };
    maps::build_from_simulation(
        "paper",
        "the paper's 10 x 10 map",
        &map.rig,
        cfg,
        &spec,
        || {},
    )
}

/// Fig. 15: error and time per identification against the density of the densified map
/// (brute force, the paper's `peaks` features), with the continuous solver on the 10 x 10
/// map beside it. `clock()` returns seconds.
pub fn map_density(
    map: &MapFile,
    densities: &[usize],
    n_impacts: usize,
    clock: &dyn Fn() -> f64,
) -> Result<(Table, Table), String> {
    let p = 100_000.0;
    let base = paper_map(map, p, &map.features, 10).map_err(|e| e.to_string())?;
    let impacts: Vec<Impact> = random_impacts(n_impacts, 15, (10.5, 49.5), (0.055, 0.495), (p, p));
    let meas = Measurement::default();
    let traces: Vec<_> = impacts
        .iter()
        .enumerate()
        .filter_map(|(k, imp)| super::identification::measure(&map.rig, imp, &meas, k).ok())
        .collect();
    let mut rows_err = Vec::new();
    let mut rows_time = Vec::new();
    let mut dist = Vec::new();
    let set = FeatureSet::Peaks;
    let idx = set.indices(&base.features);
    let feats: Vec<Option<Vec<f64>>> = traces
        .iter()
        .map(|t| {
            let f = features::extract(&t.force_n, t.sample_rate_hz, &base.features).ok()?;
            let y: Vec<f64> = idx.iter().map(|&k| f.values[k]).collect();
            y.iter().all(|v| v.is_finite()).then_some(y)
        })
        .collect();
    // Continuous solver on the 10 x 10 map: one row of reference values.
    let (mut cm, mut cv, mut ct, mut cn) = (0.0, 0.0, 0.0, 0usize);
    for (imp, y) in impacts.iter().zip(&feats) {
        let Some(y) = y else { continue };
        let target = Target::new(&idx, y, set.common_scale());
        let t0 = clock();
        let sol = base.map.solve(p, &target);
        ct += clock() - t0;
        if let Some(sol) = sol {
            cm += (sol.mass_kg / imp.mass_kg - 1.0).abs();
            cv += (sol.velocity_m_s / imp.velocity_m_s - 1.0).abs();
            cn += 1;
        }
    }
    let cn_f = cn.max(1) as f64;
    for &n in densities {
        let dense = DenseGrid::new(&base.map, p, &idx, n, n);
        let (mut em, mut ev, mut tt, mut count) = (Vec::new(), Vec::new(), 0.0, 0usize);
        for (imp, y) in impacts.iter().zip(&feats) {
            let Some(y) = y else { continue };
            let target = Target::new(&idx, y, set.common_scale());
            let t0 = clock();
            let r = dense.search(&target);
            tt += clock() - t0;
            if let Some((m, v, _)) = r {
                em.push(Some((m / imp.mass_kg - 1.0).abs()));
                ev.push(Some((v / imp.velocity_m_s - 1.0).abs()));
                count += 1;
            }
        }
        let (sm, sv) = (stats(em.into_iter()), stats(ev.into_iter()));
        dist.push(describe("brute force mass", n as f64, &sm));
        dist.push(describe("brute force velocity", n as f64, &sv));
        rows_err.push((n as f64, vec![sm.mean, sv.mean, cm / cn_f, cv / cn_f]));
        rows_time.push((
            n as f64,
            vec![1e3 * tt / count.max(1) as f64, 1e3 * ct / cn_f],
        ));
    }
    Ok((
        Table {
            name: "map-density-error".into(),
            title: "Identification error vs. map density (Fig. 15), peaks features, 100 kPa".into(),
            x_label: "densified map size N (N x N)".into(),
            y_label: "mean relative error".into(),
            columns: vec![
                "brute force, mass".into(),
                "brute force, velocity".into(),
                "continuous (10 x 10), mass".into(),
                "continuous (10 x 10), velocity".into(),
            ],
            rows: rows_err,
            distributions: dist,
        },
        Table {
            name: "map-density-time".into(),
            title: "Time per identification vs. map density (Fig. 15)".into(),
            x_label: "densified map size N (N x N)".into(),
            y_label: "time per identification (ms)".into(),
            columns: vec!["brute force".into(), "continuous solver".into()],
            rows: rows_time,
            distributions: vec![],
        },
    ))
}

/// Fig. 16: error against the length t_end of the analysed force window (maps 10 x 10 at
/// 100 kPa built with each window), for the paper's max + integral features and ours.
pub fn window(map: &MapFile, windows_s: &[f64], n_impacts: usize) -> Result<Table, String> {
    let p = 100_000.0;
    let impacts: Vec<Impact> = random_impacts(n_impacts, 16, (10.5, 49.5), (0.055, 0.495), (p, p));
    let mut rows = Vec::new();
    let mut dist = Vec::new();
    for &w in windows_s {
        let cfg = FeatureConfig {
            window_s: w,
            ..map.features
        };
        let m = paper_map(map, p, &cfg, 10).map_err(|e| e.to_string())?;
        let meas = Measurement {
            duration_s: (w + 0.03).max(0.05),
            ..Measurement::default()
        };
        let mut ys = Vec::new();
        for set in [FeatureSet::MaxIntegral, FeatureSet::Waveform] {
            let out = evaluate(
                &m,
                &impacts,
                &meas,
                &Options {
                    method: Method::ResponseMap,
                    feature_set: set,
                },
            );
            let (sm, sv) = (
                mass_errors(&out),
                stats(out.iter().map(|o| o.velocity_error)),
            );
            dist.push(describe(&format!("{set:?} mass"), w, &sm));
            dist.push(describe(&format!("{set:?} velocity"), w, &sv));
            ys.push(sm.mean);
            ys.push(sv.mean);
        }
        rows.push((w * 1e3, ys));
    }
    Ok(Table {
        name: "window".into(),
        title: "Identification error vs. force window t_end (Fig. 16), 10 x 10 map, 100 kPa".into(),
        x_label: "t_end (ms)".into(),
        y_label: "mean relative error".into(),
        columns: vec![
            "max + integral, mass".into(),
            "max + integral, velocity".into(),
            "waveform, mass".into(),
            "waveform, velocity".into(),
        ],
        rows,
        distributions: dist,
    })
}

/// Fig. 12: mean mass error in bins of mass, initial pressure and velocity, for both methods.
pub fn impact_parameters(map: &MapFile, impacts: &[Impact], bins: usize) -> Vec<Table> {
    let meas = Measurement {
        force_noise: 0.01,
        acceleration_noise: 0.01,
        ..Measurement::default()
    };
    let rm = evaluate(map, impacts, &meas, &Options::default());
    let pp = evaluate(
        map,
        impacts,
        &Measurement {
            force_noise: 0.0,
            acceleration_noise: 0.0,
            ..meas
        },
        &Options {
            method: Method::PeakToPeak,
            ..Options::default()
        },
    );
    type Axis = (&'static str, &'static str, fn(&Impact) -> f64);
    let axes: [Axis; 3] = [
        ("impact-mass", "mass (kg)", |i| i.mass_kg),
        ("impact-pressure", "initial gauge pressure (kPa)", |i| {
            i.pressure_pa / 1e3
        }),
        ("impact-velocity", "impact velocity (m/s)", |i| {
            i.velocity_m_s
        }),
    ];
    axes.iter()
        .map(|(name, label, get)| {
            let xs: Vec<f64> = impacts.iter().map(get).collect();
            let (lo, hi) = (
                xs.iter().copied().fold(f64::INFINITY, f64::min),
                xs.iter().copied().fold(f64::NEG_INFINITY, f64::max),
            );
            let width = (hi - lo) / bins as f64;
            let mut rows = Vec::new();
            let mut dist = Vec::new();
            for b in 0..bins {
                let (a, z) = (lo + b as f64 * width, lo + (b + 1) as f64 * width);
                let inside = |x: f64| x >= a && (x < z || (b + 1 == bins && x <= z));
                let pick = |out: &[Outcome]| {
                    stats(
                        out.iter()
                            .zip(&xs)
                            .filter(|(_, &x)| inside(x))
                            .map(|(o, _)| o.mass_error),
                    )
                };
                let (s1, s2) = (pick(&rm), pick(&pp));
                dist.push(describe("response map (1% noise)", 0.5 * (a + z), &s1));
                dist.push(describe("peak-to-peak (no noise)", 0.5 * (a + z), &s2));
                rows.push((0.5 * (a + z), vec![s1.mean, s2.mean]));
            }
            Table {
                name: name.to_string(),
                title: format!("Mean mass error vs. {label} (Fig. 12)"),
                x_label: label.to_string(),
                y_label: "mean relative mass error".into(),
                columns: vec![
                    "response map, 1% noise".into(),
                    "peak-to-peak, no noise".into(),
                ],
                rows,
                distributions: dist,
            }
        })
        .collect()
}

/// The accuracy table of the README: held-out impacts inside the reference map's range
/// (`default_impacts(n, 42)`), 50 kHz, 50 ms traces, for each method, feature set and noise
/// level. Rows: one per configuration; columns: mean/worst mass and velocity errors, failures.
pub fn accuracy(map: &MapFile, n: usize) -> Table {
    let impacts = super::identification::default_impacts(n, 42);
    let configs: [(&str, Method, FeatureSet, f64); 5] = [
        (
            "response map, waveform, 1% noise",
            Method::ResponseMap,
            FeatureSet::Waveform,
            0.01,
        ),
        (
            "response map, waveform, 3% noise",
            Method::ResponseMap,
            FeatureSet::Waveform,
            0.03,
        ),
        (
            "response map, max_integral, 1% noise",
            Method::ResponseMap,
            FeatureSet::MaxIntegral,
            0.01,
        ),
        (
            "response map, peaks, 1% noise",
            Method::ResponseMap,
            FeatureSet::Peaks,
            0.01,
        ),
        (
            "peak-to-peak, no noise",
            Method::PeakToPeak,
            FeatureSet::Waveform,
            0.0,
        ),
    ];
    let mut rows = Vec::new();
    let mut dist = Vec::new();
    for (k, (name, method, set, noise)) in configs.iter().enumerate() {
        let meas = Measurement {
            force_noise: *noise,
            acceleration_noise: *noise,
            ..Measurement::default()
        };
        let out = evaluate(
            map,
            &impacts,
            &meas,
            &Options {
                method: *method,
                feature_set: *set,
            },
        );
        let (m, v) = (
            mass_errors(&out),
            stats(out.iter().map(|o| o.velocity_error)),
        );
        dist.push(describe(&format!("{name}: mass"), k as f64, &m));
        dist.push(describe(&format!("{name}: velocity"), k as f64, &v));
        rows.push((
            k as f64,
            vec![m.mean, m.worst, v.mean, v.worst, m.failures as f64],
        ));
    }
    Table {
        name: "accuracy".into(),
        title: format!(
            "Identification accuracy on {n} held-out impacts (rows: {})",
            configs.iter().map(|c| c.0).collect::<Vec<_>>().join("; ")
        ),
        x_label: "configuration".into(),
        y_label: "relative error".into(),
        columns: vec![
            "mass mean".into(),
            "mass worst".into(),
            "velocity mean".into(),
            "velocity worst".into(),
            "failures".into(),
        ],
        rows,
        distributions: dist,
    }
}
