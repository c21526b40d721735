//! The printable report of a recorded impact and its curves as CSV: the recorded trace
//! identified again with the options it was recorded with, on the map it was recorded with
//! (so its figures are the answer's), the analysis's histories included.

use crate::analysis::impact::{AnalysisOptions, ImpactAnalysis};
use crate::analysis::report::{curves_csv, format_quantity, render_report, ReportInput, Section};
use crate::record::Detail;

use super::{AnalysisChoice, IdentifyOptions, IdentifyOutcome, Service, ServiceError};

/// A recorded impact's analysis with its histories, and the identification it came from.
pub struct Analysed {
    /// The identification, recommendation and analysis.
    pub outcome: IdentifyOutcome,
    /// The analysis (with its histories).
    pub analysis: ImpactAnalysis,
    /// What the reader should know about the re-run (the map changed since, ...).
    pub notes: Vec<String>,
}

impl Service {
    /// The recorded impact `d` (with its trace) identified again as it was, with the
    /// analysis's histories: the analysis options it was recorded with (the defaults for a
    /// record made without analysis), on the map it was recorded with when it is still
    /// loaded (else the default map, with a note); the histories at every sample of the
    /// contact with `full_resolution`.
    pub fn analyse_record(
        &self,
        d: &Detail,
        full_resolution: bool,
    ) -> Result<Analysed, ServiceError> {
        let Some(trace) = &d.trace else {
            return Err(ServiceError::Conflict(format!(
                "impact {} was recorded without its trace ({}): it has no report",
                d.summary.id,
                d.trace_note.as_deref().unwrap_or("not stored")
            )));
        };
        let mut notes = Vec::new();
        let map = match self.map(Some(&d.summary.map_id)) {
            Ok(m) => m,
            Err(_) => {
                notes.push(format!(
                    "map '{}' it was recorded with is not loaded: identified again with the default map",
                    d.summary.map_id
                ));
                self.map(None)?
            }
        };
        if map.checksum != d.summary.map_checksum {
            notes.push(format!(
                "map '{}' has changed since the impact was recorded ({} then, {} now): the figures are today's map's",
                map.id, d.summary.map_checksum, map.checksum
            ));
        }
        let mut opts = IdentifyOptions::from_record(&d.options, Some(map.id.clone()));
        let options = opts.analysis.map(|c| c.options).unwrap_or_default();
        opts.analysis = Some(AnalysisChoice {
            options: AnalysisOptions {
                max_curve_points: AnalysisOptions::default().max_curve_points,
                full_resolution,
                ..options
            },
            curves: true,
        });
        let outcome = self.identify_on(&map, &trace.input(), &opts)?;
        let Some(analysis) = outcome.analysis.clone() else {
            return Err(ServiceError::Conflict(format!(
                "impact {} cannot be analysed: {}",
                d.summary.id,
                outcome.identification.warnings.join("; ")
            )));
        };
        Ok(Analysed {
            outcome,
            analysis,
            notes,
        })
    }

    /// The report of a recorded impact as one HTML document (print-ready; no script, no
    /// external resource). `generated` is the adapter's line on when and by what (the door
    /// has no clock).
    pub fn report_html(&self, d: &Detail, generated: String) -> Result<String, ServiceError> {
        let a = self.analyse_record(d, false)?;
        let id = &a.outcome.identification;
        let u = &id.uncertainty;
        let mut identification = Section {
            heading: "Identification".into(),
            rows: vec![
                ("Method".into(), crate::record::enum_name(&id.method)),
                ("Map".into(), id.map_id.clone()),
                (
                    "Striking mass".into(),
                    format!("{} kg", format_quantity(id.mass_kg, u.mass_kg, 1.0)),
                ),
                (
                    "Contact velocity".into(),
                    format!(
                        "{} m/s",
                        format_quantity(id.velocity_m_s, u.velocity_m_s, 1.0)
                    ),
                ),
                (
                    "Initial gauge pressure".into(),
                    format!("{:.1} kPa", id.initial_gauge_pressure_pa / 1e3),
                ),
                (
                    "Decided at".into(),
                    format!("{:.2} ms after contact", id.decision_time_s * 1e3),
                ),
                (
                    "Fit to the map's rig".into(),
                    id.fit.map_or("not assessed".into(), |f| {
                        format!(
                            "{} (reduced chi-square {:.2})",
                            crate::record::enum_name(&f.verdict),
                            f.reduced_chi_square
                        )
                    }),
                ),
            ],
            note: (!id.warnings.is_empty()).then(|| id.warnings.join(" ")),
        };
        if let Some(k) = &a.outcome.known {
            identification.rows.push((
                "With what the lab knows".into(),
                format!(
                    "{} kg, {} m/s ({})",
                    format_quantity(k.joint.mass_kg.value, k.joint.mass_kg.sigma, 1.0),
                    format_quantity(k.joint.velocity_m_s.value, k.joint.velocity_m_s.sigma, 1.0),
                    if k.consistency.agrees {
                        "the trace agrees"
                    } else {
                        "the trace does not agree"
                    }
                ),
            ));
        }
        let recommendation = a.outcome.valve_strategy.as_ref().map(|r| Section {
            heading: "Valve recommendation".into(),
            rows: vec![
                ("Strategy".into(), r.strategy.clone()),
                ("Opening".into(), format!("{:.3}", r.opening)),
            ],
            note: Some(r.note.clone()),
        });
        let s = &d.summary;
        let provenance = Section {
            heading: "Record and provenance".into(),
            rows: vec![
                ("Record".into(), s.id.to_string()),
                ("Recorded at".into(), s.recorded_at.clone()),
                (
                    "Entrance".into(),
                    format!("{} {}", s.door.as_str(), s.route),
                ),
                ("Map".into(), format!("{} ({})", s.map_id, s.map_checksum)),
                (
                    "Strategy map".into(),
                    s.strategy_map_id.clone().unwrap_or_else(|| "none".into()),
                ),
                (
                    "Samples".into(),
                    format!("{} at {} Hz", s.trace_samples, s.sample_rate_hz),
                ),
            ],
            note: (!a.notes.is_empty()).then(|| a.notes.join(" ")),
        };
        let trace = d.trace.as_ref().map(|t| t.force_n.as_slice());
        Ok(render_report(&ReportInput {
            title: "Impact report".into(),
            test_id: s
                .test_id
                .clone()
                .unwrap_or_else(|| format!("impact {}", s.id)),
            labels: s
                .labels
                .iter()
                .map(|l| match l.split_once('=') {
                    Some((k, v)) => (k.to_string(), v.to_string()),
                    None => ("label".to_string(), l.clone()),
                })
                .collect(),
            generated,
            analysis: &a.analysis,
            trace_force_n: trace,
            identification: Some(identification),
            recommendation,
            provenance: Some(provenance),
        }))
    }

    /// The analysis's histories of a recorded impact as CSV (every sample of the contact).
    pub fn report_curves_csv(&self, d: &Detail) -> Result<String, ServiceError> {
        Ok(curves_csv(&self.analyse_record(d, true)?.analysis))
    }
}
