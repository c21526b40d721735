//! Deciding early against deciding well: the peak-force reduction the valve strategies
//! (Section 7) achieve when the valve may act from a given decision instant, for a few typical
//! impacts, and what the anytime identification knows at that instant on held-out impacts.

use rayon::prelude::*;

use super::sensitivity::Table;
use crate::identify::anytime::{self, AnytimeOptions};
use crate::identify::HasReference;
use crate::maps::MapFile;
use crate::rig::velocity_from_drop_height;
use crate::strategy::{self, StrategyOptions};
use crate::validation::{default_impacts, measure, Measurement};

/// Typical impacts: (mass kg, drop height m, initial gauge pressure Pa).
pub const TYPICAL: [(f64, f64, f64); 4] = [
    (50.0, 0.5, 20_000.0),
    (40.0, 0.4, 50_000.0),
    (30.0, 0.3, 100_000.0),
    (15.0, 0.5, 0.0),
];

/// The best strategy's peak-force reduction (1 - peak / closed peak) for each typical impact
/// when the valve may act from each decision instant (the valve lag stays).
pub fn reduction(map: &MapFile, times_s: &[f64]) -> Result<Table, String> {
    let rows: Result<Vec<(f64, Vec<f64>)>, String> = times_s
        .par_iter()
        .map(|&t| {
            let opts = StrategyOptions {
                decision_time_s: t,
                ..StrategyOptions::default()
            };
            let ys: Result<Vec<f64>, String> = TYPICAL
                .iter()
                .map(|&(m, h, p)| {
                    let mut rig = map.rig;
                    rig.initial_gauge_pressure_pa = p;
                    let r = strategy::optimize(&rig, m, velocity_from_drop_height(h), &opts)
                        .map_err(|e| e.to_string())?;
                    Ok(r.constant_opening
                        .reduction
                        .max(r.real_time.reduction)
                        .max(0.0))
                })
                .collect();
            Ok((t * 1e3, ys?))
        })
        .collect();
    Ok(Table {
        name: "decision_reduction".into(),
        title: "Peak-force reduction of the best valve strategy vs. the decision instant".into(),
        x_label: "decision instant (ms after contact)".into(),
        y_label: "peak-force reduction (1 - peak / closed peak)".into(),
        columns: TYPICAL
            .iter()
            .map(|(m, h, p)| format!("{m} kg from {h} m at {} kPa", p / 1e3))
            .collect(),
        rows: rows?,
        distributions: Vec::new(),
    })
}

/// On `n` held-out impacts (1% noise): the mean relative error of the latest anytime estimate
/// available at each instant, and the share of impacts the default stopping rule has decided
/// by then.
pub fn knowledge(map: &MapFile, times_s: &[f64], n: usize) -> Table {
    let reference = map.reference();
    let paths: Vec<(crate::validation::Impact, Vec<anytime::Estimate>)> = default_impacts(n, 51)
        .into_par_iter()
        .enumerate()
        .filter_map(|(k, imp)| {
            let t = measure(&map.rig, &imp, &Measurement::default(), k).ok()?;
            let p = anytime::path(&t, &reference, imp.pressure_pa).ok()?;
            Some((imp, p))
        })
        .collect();
    let rule = AnytimeOptions::default();
    let rows = times_s
        .iter()
        .map(|&t| {
            let (mut em, mut ev, mut known, mut decided) = (0.0, 0.0, 0usize, 0usize);
            for (imp, path) in &paths {
                if let Some(e) = path.iter().rev().find(|e| e.time_s <= t) {
                    em += ((e.mass_kg - imp.mass_kg) / imp.mass_kg).abs();
                    ev += ((e.velocity_m_s - imp.velocity_m_s) / imp.velocity_m_s).abs();
                    known += 1;
                }
                if path.iter().any(|e| e.time_s <= t && e.within(&rule)) {
                    decided += 1;
                }
            }
            let k = known.max(1) as f64;
            (
                t * 1e3,
                vec![
                    em / k,
                    10.0 * ev / k,
                    decided as f64 / paths.len().max(1) as f64,
                ],
            )
        })
        .collect();
    Table {
        name: "decision_knowledge".into(),
        title: format!(
            "What the anytime identification knows at each instant ({} held-out impacts, 1% noise)",
            paths.len()
        ),
        x_label: "time after contact (ms)".into(),
        y_label: "mean relative error / share".into(),
        columns: vec![
            "mass error of the latest estimate".into(),
            "velocity error x 10".into(),
            "share decided by the default rule (4%, 0.5%)".into(),
        ],
        rows,
        distributions: Vec::new(),
    }
}
