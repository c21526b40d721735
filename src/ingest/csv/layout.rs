//! The file's shape: its lines, the delimiter and decimal comma, where the data starts, the
//! header, and which column holds each quantity in which unit.

use std::borrow::Cow;

use crate::error::InvalidField;
use crate::ingest::channels::{role_from_name, si_factor, Metadata, Role};

use super::cells::{bad, name_and_unit, parse_num, split};
use super::preamble::preamble;
use super::{ColumnRef, CsvOptions};

/// A line that is a comment (`# ...`) wherever it stands.
pub(super) fn is_comment(l: &str) -> bool {
    l.trim_start().starts_with('#')
}

/// The bytes as text: UTF-8 (a BOM dropped), else Latin-1 with a warning.
pub(super) fn decode<'a>(bytes: &'a [u8], md: &mut Metadata) -> Cow<'a, str> {
    match std::str::from_utf8(bytes) {
        Ok(t) => Cow::Borrowed(t.strip_prefix('\u{feff}').unwrap_or(t)),
        Err(_) => {
            // Windows exports write Latin-1 / cp1252 (`µs`, `m/s²`): read byte for char.
            md.warnings
                .push("the CSV is not UTF-8: read as Latin-1".to_string());
            Cow::Owned(bytes.iter().map(|&b| b as char).collect())
        }
    }
}

/// A column resolved for a role.
pub(super) struct Col {
    pub index: usize,
    pub label: String,
    pub unit: String,
    pub factor: f64,
}

/// The columns the trace is read from.
pub(super) struct Columns {
    pub force: Col,
    pub accel: Option<Col>,
    pub time: Option<Col>,
}

/// What the file's shape says.
pub(super) struct Layout<'a> {
    /// Non-empty lines with their 1-based numbers.
    pub lines: Vec<(usize, &'a str)>,
    pub delim: char,
    /// Numbers are written with a decimal comma.
    pub comma: bool,
    /// Index in `lines` of the first data row.
    pub first: usize,
    /// Cells per row.
    pub width: usize,
    /// The header's cells, when the file has one.
    pub header: Option<Vec<String>>,
    /// Index in `lines` where the header (or, without one, the data) starts.
    pre_end: usize,
}

impl<'a> Layout<'a> {
    /// Finds the delimiter, the first data row and the header of `text`.
    pub fn read(text: &'a str, opts: &CsvOptions) -> Result<Self, InvalidField> {
        let lines: Vec<(usize, &str)> = text
            .lines()
            .enumerate()
            .map(|(i, l)| (i + 1, l.trim_end_matches('\r')))
            .filter(|(_, l)| !l.trim().is_empty())
            .collect();
        if lines.is_empty() {
            return Err(bad("body", "empty CSV: expected a header row and samples"));
        }
        let delim = delimiter(opts, &lines)?;
        if opts.decimal_comma == Some(true) && delim == ',' {
            return Err(bad(
                "decimal_comma",
                "a decimal comma needs a delimiter other than ',' (';' or tab)",
            ));
        }
        let (first, comma, width) = first_data_row(&lines, delim, opts.decimal_comma)?;
        let mut layout = Layout {
            lines,
            delim,
            comma,
            first,
            width,
            header: None,
            pre_end: first,
        };
        layout.find_header()?;
        layout.check_unique_names()?;
        Ok(layout)
    }

    /// The header: the last non-comment line before the data with as many cells.
    fn find_header(&mut self) -> Result<(), InvalidField> {
        let mut cells: Vec<Cow<str>> = Vec::new();
        if let Some(k) = (0..self.first)
            .rev()
            .find(|&k| !is_comment(self.lines[k].1))
        {
            let (n, l) = self.lines[k];
            split(self.delim, n, l, &mut cells)?;
            if cells.len() == self.width {
                self.header = Some(cells.iter().map(|c| c.to_string()).collect());
                self.pre_end = k;
            }
        }
        Ok(())
    }

    /// Duplicate names are ambiguous whatever the map says.
    fn check_unique_names(&self) -> Result<(), InvalidField> {
        let Some(h) = &self.header else {
            return Ok(());
        };
        let same = |a: &str, b: &str| b.trim().eq_ignore_ascii_case(a.trim());
        for (i, a) in h.iter().enumerate() {
            if a.is_empty() {
                continue;
            }
            if let Some(p) = h[..i].iter().position(|b| same(a, b)) {
                return Err(bad(
                    "header",
                    format!(
                        "column name {a:?} appears twice (columns {} and {}): rename one or map the columns by number",
                        p + 1,
                        i + 1
                    ),
                ));
            }
        }
        Ok(())
    }

    /// The preamble: comments and key/value lines before the header, into `md`.
    pub fn read_preamble(&self, md: &mut Metadata) -> Result<(), InvalidField> {
        let (delim, comma) = (self.delim, self.comma);
        let mut cells: Vec<Cow<str>> = Vec::new();
        for &(n, l) in &self.lines[..self.pre_end] {
            let body = l.trim_start().trim_start_matches('#').trim();
            if let Some((k, v)) = body.split_once(':').filter(|(k, _)| !k.contains(delim)) {
                preamble(k, v, comma, md);
            } else if let Some((k, v)) = body.split_once('=').filter(|(k, _)| !k.contains(delim)) {
                preamble(k, v, comma, md);
            } else if !is_comment(l) {
                split(delim, n, l, &mut cells)?;
                if cells.len() >= 2 {
                    let v = cells[1..]
                        .iter()
                        .filter(|c| !c.is_empty())
                        .map(|c| c.as_ref())
                        .collect::<Vec<_>>()
                        .join(" ");
                    preamble(&cells[0], &v, comma, md);
                }
            }
        }
        Ok(())
    }

    /// The data rows with their line numbers.
    pub fn data_rows(&self) -> impl Iterator<Item = (usize, &'a str)> + '_ {
        self.lines[self.first..]
            .iter()
            .copied()
            .filter(|(_, l)| !is_comment(l))
    }

    fn header_cells(&self) -> &[String] {
        self.header.as_deref().unwrap_or(&[])
    }

    /// Column `i`'s header text, or its 1-based number without one.
    pub fn label(&self, i: usize) -> String {
        self.header_cells()
            .get(i)
            .filter(|s| !s.is_empty())
            .cloned()
            .unwrap_or_else(|| format!("{}", i + 1))
    }

    /// The unit column `i`'s header states.
    fn header_unit(&self, i: usize) -> Option<String> {
        self.header_cells().get(i).and_then(|c| name_and_unit(c).1)
    }

    /// The force column (required), and the acceleration and time columns when present,
    /// each a different column.
    pub fn columns(&self, opts: &CsvOptions) -> Result<Columns, InvalidField> {
        let force = self.resolve(Role::Force, opts)?.ok_or_else(|| {
            bad(
                "header",
                format!(
                    "no force column among {:?}: name it with its unit (Force (N), force [kN], contact_force_n) or map it (force=COLUMN:UNIT)",
                    self.header_cells()
                ),
            )
        })?;
        let accel = self.resolve(Role::Acceleration, opts)?;
        let time = self.resolve(Role::Time, opts)?;
        let indices: Vec<usize> = [Some(&force), accel.as_ref(), time.as_ref()]
            .into_iter()
            .flatten()
            .map(|c| c.index)
            .collect();
        for (k, i) in indices.iter().enumerate() {
            if indices[..k].contains(i) {
                return Err(bad(
                    "columns",
                    format!("column {} is mapped to two quantities", i + 1),
                ));
            }
        }
        Ok(Columns { force, accel, time })
    }

    /// The column for `role` and its unit: from the map, else found by name in the header;
    /// `None` when neither names one.
    fn resolve(&self, role: Role, opts: &CsvOptions) -> Result<Option<Col>, InvalidField> {
        let (index, unit) = if let Some(spec) = opts.columns.get(role) {
            let index = self.mapped_index(role, &spec.column)?;
            (index, spec.unit.clone().or_else(|| self.header_unit(index)))
        } else {
            match self.found_index(role, opts)? {
                Some(i) => (i, self.header_unit(i)),
                None => return Ok(None),
            }
        };
        let (unit, factor) = self.unit_and_factor(role, index, unit)?;
        Ok(Some(Col {
            index,
            label: self.label(index),
            unit,
            factor,
        }))
    }

    /// The 0-based index of a column the map names.
    fn mapped_index(&self, role: Role, column: &ColumnRef) -> Result<usize, InvalidField> {
        let width = self.width;
        match column {
            ColumnRef::Number(n) if (1..=width).contains(n) => Ok(n - 1),
            ColumnRef::Number(n) => Err(bad(
                "columns",
                format!("{}={n}: the file has {width} columns", role.name()),
            )),
            ColumnRef::Name(name) => {
                let h = self.header_cells();
                h.iter()
                    .position(|c| {
                        c.trim().eq_ignore_ascii_case(name)
                            || name_and_unit(c).0.eq_ignore_ascii_case(name)
                    })
                    .ok_or_else(|| {
                        bad(
                            "columns",
                            format!("{}={name}: no such column among {h:?}", role.name()),
                        )
                    })
            }
        }
    }

    /// The one header column whose name says it holds `role`, among those the map leaves.
    fn found_index(&self, role: Role, opts: &CsvOptions) -> Result<Option<usize>, InvalidField> {
        let Some(h) = &self.header else {
            return Ok(None);
        };
        let taken: Vec<usize> = opts
            .columns
            .specs
            .iter()
            .filter_map(|s| match &s.column {
                ColumnRef::Number(n) => n.checked_sub(1),
                ColumnRef::Name(name) => h.iter().position(|c| c.trim().eq_ignore_ascii_case(name)),
            })
            .collect();
        let hits: Vec<usize> = (0..h.len())
            .filter(|i| !taken.contains(i))
            .filter(|&i| role_from_name(&name_and_unit(&h[i]).0) == Some(role))
            .collect();
        match hits.as_slice() {
            [] => Ok(None),
            [i] => Ok(Some(*i)),
            _ => Err(bad(
                "header",
                format!(
                    "several columns could be the {} ({:?}): map one ({}=COLUMN:UNIT)",
                    role.name(),
                    hits.iter().map(|&i| h[i].as_str()).collect::<Vec<_>>(),
                    role.name()
                ),
            )),
        }
    }

    /// The column's unit, required and one of the role's, with its factor to SI.
    fn unit_and_factor(
        &self,
        role: Role,
        index: usize,
        unit: Option<String>,
    ) -> Result<(String, f64), InvalidField> {
        let label = self.label(index);
        let unit = unit.filter(|u| !u.is_empty()).ok_or_else(|| {
            bad(
                "header",
                format!(
                    "column {} ({:?}) holds the {} but states no unit: write it in the header ({} (N), ...) or map it ({}={}:UNIT); accepted {}",
                    index + 1,
                    label,
                    role.name(),
                    name_and_unit(&label).0,
                    role.name(),
                    index + 1,
                    role.accepted_units()
                ),
            )
        })?;
        let factor = si_factor(role, &unit).ok_or_else(|| {
            bad(
                "header",
                format!(
                    "column {} ({:?}): unit {unit:?} is not a {} unit: accepted {}",
                    index + 1,
                    label,
                    role.name(),
                    role.accepted_units()
                ),
            )
        })?;
        Ok((unit, factor))
    }
}

/// The delimiter stated, or the one the last row (a data row in every export) uses.
fn delimiter(opts: &CsvOptions, lines: &[(usize, &str)]) -> Result<char, InvalidField> {
    match opts.delimiter {
        Some(d) if matches!(d, ',' | ';' | '\t' | '|') => Ok(d),
        Some(d) => Err(bad(
            "delimiter",
            format!("{d:?} is not a delimiter: accepted ',', ';', tab, '|'"),
        )),
        None => {
            let last = lines
                .iter()
                .rev()
                .map(|(_, l)| *l)
                .find(|l| !is_comment(l))
                .unwrap_or("");
            Ok(if last.contains('\t') {
                '\t'
            } else if last.contains(';') {
                ';'
            } else {
                ','
            })
        }
    }
}

/// The first data row (every non-empty cell a number): its index, whether it is written with
/// a decimal comma, and its number of cells.
fn first_data_row(
    lines: &[(usize, &str)],
    delim: char,
    decimal_comma: Option<bool>,
) -> Result<(usize, bool, usize), InvalidField> {
    let comma_possible = delim != ',';
    let mut cells: Vec<Cow<str>> = Vec::new();
    for (k, &(n, l)) in lines.iter().enumerate() {
        if is_comment(l) {
            continue;
        }
        split(delim, n, l, &mut cells)?;
        let numeric = |comma: bool| {
            cells.iter().any(|c| !c.is_empty())
                && cells
                    .iter()
                    .all(|c| c.is_empty() || parse_num(c, comma).is_some())
        };
        let comma = match decimal_comma {
            Some(c) => numeric(c).then_some(c),
            None if numeric(false) => Some(false),
            None if comma_possible && numeric(true) => Some(true),
            None => None,
        };
        if let Some(c) = comma {
            return Ok((k, c, cells.len()));
        }
    }
    Err(bad(
        "body",
        format!("no data row (a row of numbers separated by {delim:?}) found"),
    ))
}
