//! The CSV export of record summaries.

#[allow(unused_imports)]
use super::*;

/// The CSV export's header.
pub const CSV_HEADER: &str = "id,recorded_at,door,route,test_id,labels,map_id,map_checksum,strategy_map_id,method,mass_kg,velocity_m_s,mass_sigma_kg,velocity_sigma_m_s,fit_verdict,reduced_chi_square,decision_time_s,decision_rule,strategy,warnings,compute_time_us,sample_rate_hz,trace_samples,trace_stored,peak_force_n,absorbed_energy_j";

pub(crate) fn csv_field(s: &str) -> String {
    // A leading =, +, - or @ would be a formula in a spreadsheet: quote it with a '.
    let s = if s.starts_with(['=', '+', '-', '@']) && s.parse::<f64>().is_err() {
        format!("'{s}")
    } else {
        s.to_string()
    };
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s
    }
}

/// One summary as a CSV line (no newline).
pub fn csv_line(s: &Summary) -> String {
    let o = |v: &Option<String>| csv_field(v.as_deref().unwrap_or(""));
    let f = |v: Option<f64>| v.map(|x| x.to_string()).unwrap_or_default();
    [
        s.id.to_string(),
        csv_field(&s.recorded_at),
        s.door.as_str().into(),
        csv_field(&s.route),
        o(&s.test_id),
        csv_field(&s.labels.join(";")),
        csv_field(&s.map_id),
        csv_field(&s.map_checksum),
        o(&s.strategy_map_id),
        csv_field(&s.method),
        s.mass_kg.to_string(),
        s.velocity_m_s.to_string(),
        f(s.mass_sigma_kg),
        f(s.velocity_sigma_m_s),
        o(&s.fit_verdict),
        f(s.reduced_chi_square),
        s.decision_time_s.to_string(),
        csv_field(&s.decision_rule),
        o(&s.strategy),
        s.warnings.to_string(),
        s.compute_time_us.to_string(),
        s.sample_rate_hz.to_string(),
        s.trace_samples.to_string(),
        s.trace_stored.to_string(),
        f(s.peak_force_n),
        f(s.absorbed_energy_j),
    ]
    .join(",")
}

/// Summaries as a CSV document (header and one line each).
pub fn csv(rows: &[Summary]) -> String {
    let mut out = String::with_capacity(64 + rows.len() * 256);
    out.push_str(CSV_HEADER);
    out.push('\n');
    for r in rows {
        out.push_str(&csv_line(r));
        out.push('\n');
    }
    out
}
