//! A CSV line's cells and numbers: RFC 4180 quotes, decimal commas, printed precision, and a
//! header cell's name and unit.

use std::borrow::Cow;

use crate::error::InvalidField;
use crate::ingest::channels::unit_from_suffix;

pub(super) fn bad(field: impl Into<String>, msg: impl Into<String>) -> InvalidField {
    InvalidField::new(field, msg)
}

/// Splits a line into cells, RFC 4180 quotes included; `Err` when a quote is left open.
pub(super) fn split_cells<'a>(
    line: &'a str,
    delim: char,
    out: &mut Vec<Cow<'a, str>>,
) -> Result<(), ()> {
    out.clear();
    let mut rest = line;
    loop {
        let t = rest.trim_start_matches([' ', '\t'].as_slice());
        let t = if delim == '\t' {
            rest.trim_start_matches(' ')
        } else {
            t
        };
        if let Some(q) = t.strip_prefix('"') {
            // A quoted cell: up to the closing quote, "" standing for one quote.
            let mut cell = String::new();
            let mut chars = q.char_indices();
            let end;
            loop {
                match chars.next() {
                    None => return Err(()),
                    Some((i, '"')) => {
                        if q[i + 1..].starts_with('"') {
                            cell.push('"');
                            chars.next();
                        } else {
                            end = i + 1;
                            break;
                        }
                    }
                    Some((_, c)) => cell.push(c),
                }
            }
            out.push(Cow::Owned(cell));
            let after = &q[end..];
            match after.find(delim) {
                Some(k) if after[..k].trim().is_empty() => rest = &after[k + delim.len_utf8()..],
                None if after.trim().is_empty() => return Ok(()),
                _ => return Err(()),
            }
        } else {
            match rest.find(delim) {
                Some(k) => {
                    out.push(Cow::Borrowed(rest[..k].trim()));
                    rest = &rest[k + delim.len_utf8()..];
                }
                None => {
                    out.push(Cow::Borrowed(rest.trim()));
                    return Ok(());
                }
            }
        }
    }
}

/// A number as printed, with a decimal comma when `comma`.
pub(super) fn parse_num(cell: &str, comma: bool) -> Option<f64> {
    let c = cell.trim();
    if c.is_empty() {
        return None;
    }
    // Rust's parser takes "inf" and "NaN"; a DAQ cell that says so is refused as not finite
    // later, but it is a number-shaped cell for finding the data rows.
    if comma && c.contains(',') {
        if c.contains('.') {
            return None;
        }
        c.replace(',', ".").parse().ok()
    } else {
        c.parse().ok()
    }
}

/// One unit of the last printed decimal of a number cell (`0.000039` -> 1e-6,
/// `3.90625E-05` -> 1e-10, `12` -> 1).
pub(super) fn printed_unit(cell: &str, comma: bool) -> f64 {
    let c = cell.trim().trim_start_matches(['+', '-']);
    let (mant, exp) = match c.find(['e', 'E']) {
        Some(k) => (&c[..k], c[k + 1..].parse::<i32>().unwrap_or(0)),
        None => (c, 0),
    };
    let sep = if comma { ',' } else { '.' };
    let decimals = mant.split_once(sep).map(|(_, d)| d.len()).unwrap_or(0) as i32;
    10f64.powi(exp.saturating_sub(decimals).clamp(-300, 300))
}

/// The roundest value within `r ± dr`: the first of r rounded to 1, 2, ... significant digits
/// that lies within the interval (DAQ rates are round numbers).
pub fn roundest_within(r: f64, dr: f64) -> f64 {
    for digits in 1..=15 {
        let c: f64 = format!("{:.*e}", digits - 1, r).parse().unwrap_or(r);
        if (c - r).abs() <= dr {
            return c;
        }
    }
    r
}

/// A header cell split into its name and unit: `Force (kN)`, `force [lbf]`, `Force / kN`,
/// `force_kn`, `Force`.
pub(super) fn name_and_unit(cell: &str) -> (String, Option<String>) {
    let c = cell.trim();
    for (open, close) in [('(', ')'), ('[', ']'), ('{', '}')] {
        if let (Some(a), true) = (c.rfind(open), c.ends_with(close)) {
            let name = c[..a].trim();
            let unit = c[a + 1..c.len() - 1].trim();
            if !name.is_empty() {
                return (name.to_string(), Some(unit.to_string()));
            }
        }
    }
    if let Some((name, unit)) = c.split_once(" / ") {
        return (name.trim().to_string(), Some(unit.trim().to_string()));
    }
    if let Some((name, unit)) = c.split_once(" in ") {
        return (name.trim().to_string(), Some(unit.trim().to_string()));
    }
    (c.to_string(), unit_from_suffix(c).map(str::to_string))
}

pub(super) fn normal_key(k: &str) -> String {
    k.chars()
        .filter(|c| c.is_alphanumeric())
        .flat_map(char::to_lowercase)
        .collect()
}

/// [`split_cells`] with the error naming the row.
pub(super) fn split<'a>(
    delim: char,
    n: usize,
    l: &'a str,
    out: &mut Vec<Cow<'a, str>>,
) -> Result<(), InvalidField> {
    split_cells(l, delim, out).map_err(|_| {
        bad(
            format!("row {n}"),
            "unterminated quote: a cell opens '\"' and the line ends before it closes",
        )
    })
}
