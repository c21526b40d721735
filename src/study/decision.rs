//! Deciding early against deciding well: the peak-force reduction the valve strategies
//! (Section 7) achieve when the valve may act from a given decision instant, for a few typical
//! impacts, and what the anytime identification knows at that instant on held-out impacts.

use rayon::prelude::*;

use super::sensitivity::Table;
use crate::identify::anytime::{self, AnytimeOptions};
use crate::identify::HasReference;
use crate::maps::MapFile;
use crate::rig::velocity_from_drop_height;
use crate::strategy::map::StrategyMap;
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

/// What earlier action gains, from the strategy maps' own simulated outcomes: for each map of
/// `maps` (one rig, one grid, the valve acting from its instant t), over the grid's impacts,
/// the reduction of the whole impact's peak contact force by the recommended strategy against
/// the closed valve (mean, and the mean of the best tenth of the impacts), and the stroke the
/// recommended strategy and the closed valve use (mean, a share of the rig's stroke), and the
/// share of the impacts whose closed-valve peak comes before t (no valve from t can lower
/// it). A map
/// predicts the peak after t; before t the valve is closed, so the whole impact's peak is the
/// larger of the closed valve's peak before t (simulated here, once per impact) and the map's.
/// Rows by t.
pub fn earlier_action(maps: &[&StrategyMap]) -> Result<Table, String> {
    let mut maps: Vec<&StrategyMap> = maps.to_vec();
    maps.sort_by(|a, b| {
        a.options
            .decision_time_s
            .total_cmp(&b.options.decision_time_s)
    });
    let Some(first) = maps.first() else {
        return Err("no strategy map to compare".into());
    };
    if let Some(m) = maps.iter().find(|m| {
        m.grid != first.grid
            || m.options.valve_lag_s != first.options.valve_lag_s
            || m.rig != first.rig
    }) {
        return Err(format!(
            "strategy map '{}' has another rig, grid or valve lag than '{}': the instants are compared on one",
            m.id, first.id
        ));
    }
    let rig = first.rig;
    let nodes: Vec<[f64; 3]> = first.nodes().collect();
    // The closed valve's force history of each impact: its running maximum is the peak before t.
    let closed: Vec<crate::Trace> = nodes
        .par_iter()
        .map(|&[p, m, v]| {
            let mut r = rig;
            r.initial_gauge_pressure_pa = p;
            strategy::closed_history(&r, m, v).map_err(|e| e.to_string())
        })
        .collect::<Result<_, _>>()?;
    let stroke = rig.stroke_m;
    let mut rows = Vec::with_capacity(maps.len());
    let mut lines = Vec::with_capacity(maps.len());
    for sm in &maps {
        let t = sm.options.decision_time_s;
        let (mut red, mut used, mut used_closed, mut early) = (Vec::new(), 0.0, 0.0, 0usize);
        for (&[p, m, v], c) in nodes.iter().zip(&closed) {
            let r = sm.recommend(p, m, v);
            let chosen = match r.strategy.as_str() {
                "real_time" => &r.real_time,
                "constant_opening" => &r.constant_opening,
                _ => &r.closed,
            };
            let k = c.time_s.partition_point(|&x| x < t);
            let before = c.contact_force_n[..k].iter().copied().fold(0.0, f64::max);
            let whole_closed = c.contact_force_n.iter().copied().fold(0.0, f64::max);
            let whole = before.max(chosen.peak_force_n);
            if before >= whole_closed {
                early += 1;
            }
            red.push((1.0 - whole / whole_closed).max(0.0));
            used += chosen.stroke_used_m / stroke;
            used_closed += r.closed.stroke_used_m / stroke;
        }
        let n = red.len().max(1) as f64;
        let mean = red.iter().sum::<f64>() / n;
        red.sort_by(|a, b| b.total_cmp(a));
        let tenth = (red.len() / 10).max(1);
        let best = red.iter().take(tenth).sum::<f64>() / tenth as f64;
        let t_ms = t * 1e3;
        lines.push(format!(
            "valve from {t_ms:.1} ms ({}): whole-impact peak force {:.1}% lower than closed on average, {:.1}% over the best tenth; stroke used {:.0}% (closed {:.0}%); the closed valve's peak before {t_ms:.1} ms in {:.0}% of {} impacts",
            sm.id,
            100.0 * mean,
            100.0 * best,
            100.0 * used / n,
            100.0 * used_closed / n,
            100.0 * early as f64 / n,
            red.len()
        ));
        rows.push((
            t_ms,
            vec![mean, best, used / n, used_closed / n, early as f64 / n],
        ));
    }
    Ok(Table {
        name: "decision_earlier_action".into(),
        title: format!(
            "What earlier action gains: the strategy maps' outcomes over their {} impacts (valve lag {:.0} ms)",
            nodes.len(),
            first.options.valve_lag_s * 1e3
        ),
        x_label: "the valve acts from (ms after contact)".into(),
        y_label: "share".into(),
        columns: vec![
            "peak-force reduction (whole impact), mean".into(),
            "peak-force reduction, best tenth of the impacts".into(),
            "stroke used (of the rig's), recommended strategy".into(),
            "stroke used, closed valve".into(),
            "share of the impacts whose closed-valve peak comes before then".into(),
        ],
        rows,
        distributions: lines,
    })
}
