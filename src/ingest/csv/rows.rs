//! The samples: each data row's cells as numbers, and the rate the time column (or the
//! caller, or the preamble) gives.

use std::borrow::Cow;

use crate::error::InvalidField;
use crate::identify::MAX_TRACE_SAMPLES;
use crate::ingest::channels::Metadata;

use super::cells::{bad, parse_num, printed_unit, roundest_within, split};
use super::layout::{Col, Columns, Layout};

/// The columns' values as read (in the file's units), with each time stamp's printed
/// precision (one unit of its last decimal).
#[derive(Default)]
pub(super) struct Rows {
    pub force: Vec<f64>,
    pub accel: Vec<f64>,
    pub time: Vec<f64>,
    pub time_units: Vec<f64>,
    /// The line number of each row.
    pub line: Vec<usize>,
}

/// Reads every data row: as many cells as the header, each used cell a finite number.
pub(super) fn read_rows(layout: &Layout, cols: &Columns) -> Result<Rows, InvalidField> {
    let mut rows = Rows::default();
    let mut cells: Vec<Cow<str>> = Vec::new();
    let width = layout.width;
    for (n, l) in layout.data_rows() {
        split(layout.delim, n, l, &mut cells)?;
        if cells.len() != width {
            let against = if layout.header.is_some() {
                "header"
            } else {
                "first row"
            };
            return Err(bad(
                format!("row {n}"),
                format!("{} columns, the {against} has {width}", cells.len()),
            ));
        }
        if rows.force.len() == MAX_TRACE_SAMPLES {
            return Err(bad("body", format!("more than {MAX_TRACE_SAMPLES} rows")));
        }
        let num = |c: &Col| cell_value(&cells[c.index], layout.comma, n, c);
        rows.force.push(num(&cols.force)?);
        if let Some(c) = &cols.accel {
            rows.accel.push(num(c)?);
        }
        if let Some(c) = &cols.time {
            rows.time.push(num(c)?);
            rows.time_units
                .push(printed_unit(&cells[c.index], layout.comma));
        }
        rows.line.push(n);
    }
    Ok(rows)
}

/// One cell as a finite number, or an error naming its row and column.
fn cell_value(cell: &str, comma: bool, n: usize, c: &Col) -> Result<f64, InvalidField> {
    let field = || format!("row {n}, column {}", c.label);
    let v = parse_num(cell, comma).ok_or_else(|| {
        bad(
            field(),
            format!(
                "{:?} is not a number",
                cell.chars().take(40).collect::<String>()
            ),
        )
    })?;
    if v.is_finite() {
        Ok(v)
    } else {
        Err(bad(field(), "not a finite number"))
    }
}

/// The sampling rate: from the time column (checked against the stated one), else the one
/// the caller or the preamble states (which must agree).
pub(super) fn sample_rate(
    given: Option<f64>,
    md: &Metadata,
    time: Option<&Col>,
    rows: &Rows,
) -> Result<f64, InvalidField> {
    let stated = match (given, md.stated_sample_rate_hz) {
        (Some(g), Some(p)) if (g / p - 1.0).abs() > 1e-6 => {
            return Err(bad(
                "sample_rate_hz",
                format!("{g} Hz disagrees with the file's preamble ({p} Hz)"),
            ))
        }
        (g, p) => g.or(p),
    };
    let Some(c) = time else {
        return stated.ok_or_else(|| {
            bad(
                "sample_rate_hz",
                "the CSV has no time column (Time (s), time_s, ...) and states no rate: give sample_rate_hz",
            )
        });
    };
    let (r, dr) = rate_of_stamps(c, rows)?;
    match stated {
        Some(g) if (g - r).abs() > dr + 1e-6 * r => Err(bad(
            "sample_rate_hz",
            format!("{g} Hz disagrees with the time column ({r} Hz)"),
        )),
        Some(g) => Ok(g),
        None => Ok(r),
    }
}

/// The rate the time stamps give and its uncertainty (Hz), after checking that they are
/// evenly spaced within their printed precision (see the module docs).
fn rate_of_stamps(c: &Col, rows: &Rows) -> Result<(f64, f64), InvalidField> {
    let (t, units) = (&rows.time, &rows.time_units);
    let field = format!("column {}", c.label);
    if t.len() < 2 {
        return Err(bad(
            field,
            "need at least two rows to know the sampling rate",
        ));
    }
    let n = t.len();
    let dt = (t[n - 1] - t[0]) / (n - 1) as f64;
    if dt.is_nan() || dt <= 0.0 {
        return Err(bad(field, "times must increase"));
    }
    let eps = f64::EPSILON * 8.0;
    // Each printed stamp stands for an interval of one unit of its last decimal.
    let dt_unc = 0.5 * (units[0] + units[n - 1]) / (n - 1) as f64
        + eps * t[0].abs().max(t[n - 1].abs()) / (n - 1) as f64;
    for k in 0..n - 1 {
        let step = t[k + 1] - t[k];
        let tol = 0.5 * (units[k] + units[k + 1]) + dt_unc + eps * t[k].abs().max(t[k + 1].abs());
        if (step - dt).abs() > tol {
            return Err(bad(
                format!("row {}, column {}", rows.line[k + 1], c.label),
                format!(
                    "samples are not evenly spaced: a step of {step:e} {u} against a mean of {dt:e} {u}, more than the stamps' printed precision allows ({tol:.1e} {u})",
                    u = c.unit
                ),
            ));
        }
    }
    let r = 1.0 / (dt * c.factor);
    let dr = r * dt_unc / dt;
    Ok((roundest_within(r, dr.max(r * 1e-12)), dr))
}
