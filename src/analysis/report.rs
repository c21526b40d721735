//! The printable report of one impact and the curves as CSV, as pure functions: an
//! [`ImpactAnalysis`] and the caller's slots in, a string out. The HTML is one self-contained
//! HTML5 document (inline CSS and SVG, no script, no external resource) laid out for A4 and
//! for the screen; every string from the caller or the data passes through [`escape`].

use std::fmt::Write;

use super::impact::{Basis, ImpactAnalysis, Quantity};
use super::svg::{self, escape, line_plot, Marker, Plot, Series};

/// A slot of the report: a heading and rows of (name, value) text, e.g. the identification,
/// the valve recommendation, the rig and map provenance.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Section {
    /// Heading.
    pub heading: String,
    /// (name, value) rows, shown as given (escaped).
    pub rows: Vec<(String, String)>,
    /// A paragraph under the rows, if any.
    pub note: Option<String>,
}

/// What the report shows besides the analysis.
#[derive(Debug, Clone)]
pub struct ReportInput<'a> {
    /// Title (e.g. "Impact report").
    pub title: String,
    /// The test's id in the record.
    pub test_id: String,
    /// The test's labels, (key, value).
    pub labels: Vec<(String, String)>,
    /// A line on who made the report and when (the caller's clock: the numerics have none).
    pub generated: String,
    /// The analysis.
    pub analysis: &'a ImpactAnalysis,
    /// The whole force trace (pre-trigger included, N) at the analysis's sample rate, for the
    /// trace figure; `None`: the figure shows the contact only.
    pub trace_force_n: Option<&'a [f64]>,
    /// The identification (method, mass, velocity, fit...).
    pub identification: Option<Section>,
    /// The valve recommendation.
    pub recommendation: Option<Section>,
    /// Rig, chain and map provenance.
    pub provenance: Option<Section>,
}

/// Most points of the trace figure (min-max pairs per bucket).
const TRACE_POINTS: usize = 1200;

/// `value ± sigma` with the sigma to two significant digits and the value to the same
/// decimal place; four significant digits when sigma is 0.
pub fn format_quantity(value: f64, sigma: f64, scale: f64) -> String {
    let (v, s) = (value * scale, sigma * scale);
    if !v.is_finite() {
        return "n/a".into();
    }
    if !(s.is_finite() && s > 0.0) {
        return sig(v, 4);
    }
    let decimals = (1 - s.log10().floor() as i32).clamp(0, 9) as usize;
    format!("{v:.decimals$} ± {s:.decimals$}")
}

fn sig(v: f64, digits: i32) -> String {
    if v == 0.0 {
        return "0".into();
    }
    let decimals = (digits - 1 - v.abs().log10().floor() as i32).clamp(0, 9) as usize;
    format!("{v:.decimals$}")
}

/// The report as an HTML5 document.
pub fn render_report(input: &ReportInput) -> String {
    let a = input.analysis;
    let mut h = String::with_capacity(64 * 1024);
    write_header(&mut h, input);

    write_quantities(&mut h, a);

    // The figures.
    h.push_str("<section>\n<h2>Figures</h2>\n<div class=\"figures\">\n");
    for (svg_text, caption) in figures(input) {
        let _ = writeln!(
            h,
            "<figure>{svg_text}<figcaption>{}</figcaption></figure>",
            escape(&caption)
        );
    }
    h.push_str("</div>\n</section>\n");

    for s in [
        &input.identification,
        &input.recommendation,
        &input.provenance,
    ]
    .into_iter()
    .flatten()
    {
        let _ = writeln!(
            h,
            "<section>\n<h2>{}</h2>\n<table class=\"meta\">",
            escape(&s.heading)
        );
        for (k, v) in &s.rows {
            let _ = writeln!(h, "<tr><td>{}</td><td>{}</td></tr>", escape(k), escape(v));
        }
        h.push_str("</table>\n");
        if let Some(n) = &s.note {
            let _ = writeln!(h, "<p class=\"small\">{}</p>", escape(n));
        }
        h.push_str("</section>\n");
    }
    h.push_str(
        "<section>\n<h2>Method</h2>\n<p class=\"small\">v(t) = v0 + g t − (1/m) ∫F dt, δ(t) = ∫v dt, E(t) = m (v0² − v(t)²)/2 + m g δ(t) (the drop-weight equations of ASTM D7136/D7136M and ISO 6603-2), t = 0 at first contact, down positive; cumulative trapezoidal integration. CFC filters per SAE J211-1 Appendix C / ISO 6487 Annex A (two-pole Butterworth forward and backward).</p>\n</section>\n</body>\n</html>\n",
    );
    h
}

/// The document's head, style and the header table (test, labels, filter, sampling).
fn write_header(h: &mut String, input: &ReportInput) {
    let a = input.analysis;
    let title = escape(&input.title);
    let _ = write!(
        h,
        r#"<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<link rel="icon" href="data:,">
<title>{title} – {id}</title>
<style>
@page {{ size: A4; margin: 12mm; }}
body {{ font-family: sans-serif; font-size: 10.5pt; color: #111; max-width: 190mm; margin: 8mm auto; }}
h1 {{ font-size: 16pt; margin: 0 0 2mm 0; }}
h2 {{ font-size: 12pt; margin: 5mm 0 2mm 0; border-bottom: 1px solid #999; }}
table {{ border-collapse: collapse; width: 100%; }}
th, td {{ text-align: left; padding: 1.2mm 2mm; border-bottom: 1px solid #ddd; vertical-align: top; }}
td.num {{ text-align: right; font-variant-numeric: tabular-nums; white-space: nowrap; }}
.meta td:first-child {{ width: 35%; color: #444; }}
.figures {{ display: grid; grid-template-columns: 1fr 1fr; gap: 3mm; }}
figure {{ margin: 0; break-inside: avoid; }}
figure svg {{ width: 100%; height: auto; }}
figcaption {{ font-size: 9pt; color: #444; }}
.basis-measured {{ color: #1a5e1a; }}
.basis-identification {{ color: #7a4b00; }}
.warn {{ color: #8a1c1c; }}
.small {{ font-size: 9pt; color: #444; }}
section {{ break-inside: avoid; }}
@media print {{
  body {{ margin: 0; max-width: none; font-size: 9.5pt; }}
  .figures {{ gap: 2mm; }}
  h2 {{ break-after: avoid; }}
  .page-break {{ break-before: page; }}
}}
</style>
</head>
<body>
<header>
<h1>{title}</h1>
<table class="meta">
<tr><td>Test</td><td>{id}</td></tr>
"#,
        id = escape(&input.test_id)
    );
    for (k, v) in &input.labels {
        let _ = writeln!(h, "<tr><td>{}</td><td>{}</td></tr>", escape(k), escape(v));
    }
    let filter = match a.filter {
        Some(c) => format!(
            "CFC {} ({} constant)",
            c.class_hz(),
            match a.convention {
                crate::analysis::cfc::Convention::SaeJ211 => "SAE J211-1",
                crate::analysis::cfc::Convention::Iso6487 => "ISO 6487",
            }
        ),
        None => "none (raw samples)".into(),
    };
    let _ = write!(
        h,
        "<tr><td>Force filter</td><td>{}</td></tr>\n<tr><td>Sampling</td><td>{} Hz; contact at {} ms from the first sample; baseline {} samples, offset {} N, noise {} N RMS</td></tr>\n<tr><td>Report</td><td>{}</td></tr>\n</table>\n</header>\n",
        escape(&filter),
        escape(&if a.sample_rate_hz.fract() == 0.0 {
            format!("{:.0}", a.sample_rate_hz)
        } else {
            sig(a.sample_rate_hz, 6)
        }),
        escape(&sig(a.contact_s * 1e3, 5)),
        a.baseline_samples,
        escape(&sig(a.offset_n, 4)),
        escape(&sig(a.noise_rms_n, 3)),
        escape(&input.generated)
    );
}

/// The quantities' table with their basis, the note on the bases and the end of contact,
/// and the warnings.
fn write_quantities(h: &mut String, a: &ImpactAnalysis) {
    // The quantities.
    h.push_str("<section>\n<h2>Quantities</h2>\n<table>\n<tr><th>Quantity</th><th class=\"num\">Value ± 1σ</th><th>Unit</th><th>Basis</th></tr>\n");
    let rows: [(&str, &Quantity, f64, &str); 12] = [
        ("Peak force", &a.peak_force_n, 1.0, "N"),
        ("Time of peak force", &a.time_of_peak_s, 1e3, "ms"),
        ("Impulse", &a.impulse_n_s, 1.0, "N s"),
        ("Contact duration", &a.contact_duration_s, 1e3, "ms"),
        ("Impact energy M1 V0²/2", &a.impact_energy_j, 1.0, "J"),
        (
            "Deflection at peak force",
            &a.deflection_at_peak_m,
            1e3,
            "mm",
        ),
        ("Energy at peak force", &a.energy_at_peak_j, 1.0, "J"),
        ("Maximum deflection", &a.max_deflection_m, 1e3, "mm"),
        (
            "Absorbed energy (end of contact)",
            &a.absorbed_energy_j,
            1.0,
            "J",
        ),
        ("Rebound velocity (up)", &a.rebound_velocity_m_s, 1.0, "m/s"),
        (
            "Coefficient of restitution",
            &a.coefficient_of_restitution,
            1.0,
            "–",
        ),
        ("Striking mass M1 used", &mass_quantity(a), 1.0, "kg"),
    ];
    for (name, q, scale, unit) in rows {
        let (class, basis) = match q.basis {
            Basis::Measured => ("basis-measured", "measured"),
            Basis::Identification => ("basis-identification", "from the identification"),
        };
        let _ = writeln!(
            h,
            "<tr><td>{}</td><td class=\"num\">{}</td><td>{}</td><td class=\"{class}\">{basis}</td></tr>",
            escape(name),
            escape(&format_quantity(q.value, q.sigma, scale)),
            escape(unit)
        );
    }
    let _ = writeln!(
        h,
        "<tr><td>Contact velocity V0 used</td><td class=\"num\">{}</td><td>m/s</td><td class=\"basis-identification\">from the identification</td></tr>",
        escape(&format_quantity(a.velocity_m_s.value, a.velocity_m_s.sigma, 1.0))
    );
    h.push_str("</table>\n");
    let _ = writeln!(
        h,
        "<p class=\"small\">Measured: from the force alone. From the identification: needs the striking mass and contact velocity (uncertainty from their 1σ and correlation {}, linearised, and from the force noise). The contact ends where the force, averaged over 0.2 ms, falls below {} N (1% of the peak or 5σ of the averaged noise) with the mass moving up{}.</p>",
        escape(&sig(a.mass_velocity_correlation, 2)),
        escape(&sig(a.contact_end_threshold_n, 3)),
        if a.contact_ended {
            ""
        } else {
            "; <span class=\"warn\">it did not end within the trace</span>"
        }
    );
    for w in &a.warnings {
        let _ = writeln!(h, "<p class=\"warn\">{}</p>", escape(w));
    }
    h.push_str("</section>\n");
}

fn mass_quantity(a: &ImpactAnalysis) -> Quantity {
    Quantity {
        value: a.mass_kg.value,
        sigma: a.mass_kg.sigma,
        sigma_noise: 0.0,
        basis: Basis::Identification,
    }
}

/// Min-max decimation of a trace to at most `TRACE_POINTS` points: (time from contact in ms,
/// force).
fn trace_points(force: &[f64], fs: f64, contact_s: f64) -> (Vec<f64>, Vec<f64>) {
    let n = force.len();
    let buckets = (TRACE_POINTS / 2).max(1);
    let per = n.div_ceil(buckets).max(1);
    let mut t = Vec::with_capacity(2 * buckets + 2);
    let mut f = Vec::with_capacity(2 * buckets + 2);
    let ms = |i: usize| (i as f64 / fs - contact_s) * 1e3;
    for start in (0..n).step_by(per) {
        let end = (start + per).min(n);
        let (mut lo, mut hi) = (start, start);
        for i in start..end {
            if force[i] < force[lo] {
                lo = i;
            }
            if force[i] > force[hi] {
                hi = i;
            }
        }
        for i in if lo <= hi { [lo, hi] } else { [hi, lo] } {
            if t.last() != Some(&ms(i)) {
                t.push(ms(i));
                f.push(force[i]);
            }
        }
    }
    (t, f)
}

fn figures(input: &ReportInput) -> Vec<(String, String)> {
    let a = input.analysis;
    let c = &a.curves;
    let t_ms: Vec<f64> = c.time_s.iter().map(|t| t * 1e3).collect();
    let d_mm: Vec<f64> = c.deflection_m.iter().map(|d| d * 1e3).collect();
    let (w, ht) = (460.0, 300.0);
    let peak = Marker {
        x: a.time_of_peak_s.value * 1e3,
        y: a.peak_force_n.value,
        label: format!("peak {} N", sig(a.peak_force_n.value, 4)),
    };
    let (tt, tf) = match input.trace_force_n {
        Some(f) if !f.is_empty() => {
            let (t, mut y) = trace_points(f, a.sample_rate_hz, a.contact_s);
            // The figure shows the force the analysis used: offset-corrected.
            for v in y.iter_mut() {
                *v -= a.offset_n;
            }
            (t, y)
        }
        _ => (t_ms.clone(), c.force_n.clone()),
    };
    let onset_force = c.force_n.first().copied().unwrap_or(0.0);
    let end_ms = a.contact_duration_s.value * 1e3;
    let end_force = c.force_n.last().copied().unwrap_or(0.0);
    let trace = line_plot(&Plot {
        title: "Contact force",
        x_label: "time from first contact (ms)",
        y_label: "force (N)",
        series: vec![Series {
            label: "",
            x: &tt,
            y: &tf,
            color: svg::BLUE,
        }],
        markers: vec![
            Marker {
                x: 0.0,
                y: onset_force,
                label: "onset".into(),
            },
            peak.clone(),
            Marker {
                x: end_ms,
                y: end_force,
                label: "end of contact".into(),
            },
        ],
        width: w,
        height: ht,
    });
    let peak_defl = Marker {
        x: a.deflection_at_peak_m.value * 1e3,
        y: a.peak_force_n.value,
        label: peak.label.clone(),
    };
    let fd = line_plot(&Plot {
        title: "Force-deflection",
        x_label: "deflection (mm)",
        y_label: "force (N)",
        series: vec![Series {
            label: "",
            x: &d_mm,
            y: &c.force_n,
            color: svg::RED,
        }],
        markers: vec![peak_defl],
        width: w,
        height: ht,
    });
    let vel = line_plot(&Plot {
        title: "Velocity of the striking mass",
        x_label: "time from first contact (ms)",
        y_label: "velocity, down positive (m/s)",
        series: vec![Series {
            label: "",
            x: &t_ms,
            y: &c.velocity_m_s,
            color: svg::GREEN,
        }],
        markers: vec![],
        width: w,
        height: ht,
    });
    let en = line_plot(&Plot {
        title: "Absorbed energy",
        x_label: "time from first contact (ms)",
        y_label: "energy (J)",
        series: vec![Series {
            label: "",
            x: &t_ms,
            y: &c.energy_j,
            color: svg::BLUE,
        }],
        markers: vec![Marker {
            x: end_ms,
            y: a.absorbed_energy_j.value,
            label: format!("absorbed {} J", sig(a.absorbed_energy_j.value, 4)),
        }],
        width: w,
        height: ht,
    });
    vec![
        (
            trace,
            "The force trace with the onset (t = 0), the peak and the end of contact.".into(),
        ),
        (
            fd,
            "Force against the mass's deflection from first contact.".into(),
        ),
        (
            vel,
            "v(t) = v0 + g t − (1/m) ∫F dt; negative: rebound.".into(),
        ),
        (en, "E(t) = m (v0² − v(t)²)/2 + m g δ(t).".into()),
    ]
}

/// The curves of the analysis as CSV (SI, the JSON names as the header), one row a point.
pub fn curves_csv(a: &ImpactAnalysis) -> String {
    let c = &a.curves;
    let mut s = String::with_capacity(c.time_s.len() * 100 + 64);
    s.push_str("time_s,force_n,velocity_m_s,deflection_m,energy_j\n");
    for i in 0..c.time_s.len() {
        let _ = writeln!(
            s,
            "{},{},{},{},{}",
            c.time_s[i], c.force_n[i], c.velocity_m_s[i], c.deflection_m[i], c.energy_j[i]
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::analysis::impact::{analyse, AnalysisInput, AnalysisOptions, Estimate};
    use crate::rig::Impact;
    use crate::signal::Noise;
    use crate::simulate::{simulate, Scenario};

    fn sample() -> (Vec<f64>, ImpactAnalysis) {
        let mut sc = Scenario::new(Impact::with_drop_height(30.0, 0.3));
        sc.duration_s = 0.3;
        sc.pretrigger_s = 0.01;
        sc.noise = Some(Noise {
            force_rms_fraction: 0.01,
            acceleration_rms_fraction: 0.0,
            seed: 3,
        });
        let tr = simulate(&sc).expect("simulation").trace;
        let a = analyse(&AnalysisInput {
            force_n: &tr.contact_force_n,
            sample_rate_hz: tr.sample_rate_hz,
            contact_index: tr.contact_index(),
            mass_kg: Estimate {
                value: 30.0,
                sigma: 0.6,
            },
            velocity_m_s: Estimate {
                value: (2.0 * 9.81 * 0.3f64).sqrt(),
                sigma: 0.02,
            },
            mass_velocity_correlation: -0.3,
            options: AnalysisOptions {
                filter: Some(crate::analysis::cfc::Cfc::Cfc1000),
                ..AnalysisOptions::default()
            },
            curves: true,
        })
        .expect("analysis");
        (tr.contact_force_n, a)
    }

    fn report(force: &[f64], a: &ImpactAnalysis, label: &str) -> String {
        render_report(&ReportInput {
            title: "Impact report".into(),
            test_id: "imp-0042".into(),
            labels: vec![
                ("operator".into(), label.into()),
                ("specimen".into(), "bumper B".into()),
            ],
            generated: "impactometer 0.1.0, 2026-12-17 11:30 UTC".into(),
            analysis: a,
            trace_force_n: Some(force),
            identification: Some(Section {
                heading: "Identification".into(),
                rows: vec![
                    ("Method".into(), "response map".into()),
                    ("Mass".into(), "30.0 ± 0.6 kg".into()),
                ],
                note: Some("fit good".into()),
            }),
            recommendation: Some(Section {
                heading: "Valve recommendation".into(),
                rows: vec![("Opening".into(), "0.35 from 4 ms".into())],
                note: None,
            }),
            provenance: Some(Section {
                heading: "Rig and map".into(),
                rows: vec![("Map".into(), "reference-100kPa <v1>".into())],
                note: None,
            }),
        })
    }

    #[test]
    fn report_holds_the_figures_the_quantities_and_escapes_every_label() {
        let (force, a) = sample();
        let html = report(&force, &a, "<script>alert('x')</script>");
        assert!(html.starts_with("<!DOCTYPE html>"));
        assert!(!html.contains("<script"), "an unescaped script tag");
        assert!(html.contains("&lt;script&gt;alert(&#39;x&#39;)&lt;/script&gt;"));
        assert!(html.contains("reference-100kPa &lt;v1&gt;"));
        assert_eq!(html.matches("<svg").count(), 4);
        assert!(html.contains("@media print"));
        assert!(html.contains("size: A4"));
        // No external resource: the only URLs are the SVG namespace names.
        assert_eq!(
            html.matches("http").count(),
            html.matches("xmlns=\"http://www.w3.org/2000/svg\"").count()
        );
        // The figures of the table are the analysis's own.
        let peak = format_quantity(a.peak_force_n.value, a.peak_force_n.sigma, 1.0);
        let absorbed = format_quantity(a.absorbed_energy_j.value, a.absorbed_energy_j.sigma, 1.0);
        assert!(html.contains(&peak), "{peak}");
        assert!(html.contains(&absorbed), "{absorbed}");
        assert!(html.contains("Valve recommendation"));
        assert!(html.contains("CFC 1000 (SAE J211-1 constant)"));
        assert!(!html.contains("NaN") && !html.contains(">inf"));
    }

    #[test]
    fn quantities_print_with_their_uncertainty_digits() {
        assert_eq!(format_quantity(1234.567, 12.3, 1.0), "1235 ± 12");
        assert_eq!(format_quantity(0.0123456, 0.00021, 1e3), "12.35 ± 0.21");
        assert_eq!(format_quantity(5.0, 0.0, 1.0), "5.000");
        assert_eq!(format_quantity(f64::NAN, 1.0, 1.0), "n/a");
    }

    #[test]
    fn csv_has_one_row_per_curve_point_and_parses_back() {
        let (_, a) = sample();
        let csv = curves_csv(&a);
        let mut lines = csv.lines();
        assert_eq!(
            lines.next(),
            Some("time_s,force_n,velocity_m_s,deflection_m,energy_j")
        );
        let rows: Vec<Vec<f64>> = lines
            .map(|l| l.split(',').map(|v| v.parse().expect("number")).collect())
            .collect();
        assert_eq!(rows.len(), a.curves.time_s.len());
        let last = &rows[rows.len() - 1];
        assert_eq!(last[4], a.absorbed_energy_j.value);
        assert_eq!(last[0], a.contact_duration_s.value);
    }

    /// Writes the sample report for a look in a browser: `REPORT_OUT=/tmp/r.html cargo test
    /// --lib write_sample_report -- --ignored` (a tool, not a check).
    #[test]
    #[ignore = "writes the sample report to REPORT_OUT for a look in a browser"]
    fn write_sample_report() {
        if let Ok(p) = std::env::var("REPORT_OUT") {
            let (force, a) = sample();
            std::fs::write(p, report(&force, &a, "<script>alert('x')</script>")).expect("write");
        }
    }
}
