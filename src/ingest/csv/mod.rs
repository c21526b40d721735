//! CSV as DAQ software and spreadsheets export it: a preamble of comments and `key: value`
//! lines, a header naming each column with its unit, then one row per sample.
//!
//! - **Columns** are found by name *and* unit: `Time (s)`, `time [ms]`, `Force (kN)`,
//!   `force [lbf]`, `Acceleration (g)`, `accel / m/s^2`, and the project's own `time_s`,
//!   `contact_force_n` / `force_n`, `piston_acceleration_m_s2`. Values are converted to SI
//!   (factors in [`super::channels`]). A column that says what it is but not its unit is
//!   refused, never guessed. A [`ColumnMap`] (`force=2:kN,accel=3:g,time=1:ms`) names columns
//!   by 1-based number or header, and their units, when the header is unusual or absent.
//! - **Preamble**: lines before the header that start with `#`, or are `key: value` or
//!   `key<delimiter>value`; the sample rate (`Sample rate: 25.6 kHz`, `dt = ...`), the
//!   initial gauge pressure (`Initial pressure (kPa); 150`) and the test id are picked up
//!   into [`Metadata`].
//! - **Delimiter** (`,` `;` tab) and **decimal comma** are detected from the first data row,
//!   or stated in [`CsvOptions`]. Quoted cells (RFC 4180, `""` for a quote) are read as their
//!   contents; a quote left open is an error naming the row.
//! - **Time stamps** are checked against their printed precision: a stamp written with d
//!   decimals stands for any time within half a unit of its last decimal, so the step between
//!   two rows may deviate from the mean step by half a unit of each (plus float rounding).
//!   A fixed fraction of the period (the old rule, 1e-3) refuses 25.6 kHz written to 6
//!   decimals, whose steps are 39 or 40 us around 39.0625 us. The rate is the roundest number
//!   within the mean step's own uncertainty (25 600 Hz, not 25 600.12).

use std::str::FromStr;

use crate::error::InvalidField;
use crate::identify::TraceInput;

use super::channels::{si_factor, ChannelInfo, Metadata, Role};

mod cells;
mod layout;
mod preamble;
mod rows;

pub use cells::roundest_within;
use layout::{decode, Col, Layout};

/// One pound per square inch in pascals: 1 lbf / (0.0254 m)^2 (NIST SP 811, Appendix B.8).
pub const PSI_PA: f64 = 4.448_221_615_260_5 / (0.0254 * 0.0254);

/// A column named in a [`ColumnMap`]: by its 1-based number or its header.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ColumnRef {
    /// 1-based column number.
    Number(usize),
    /// Header text, compared after trimming, case-insensitively.
    Name(String),
}

/// One part of a [`ColumnMap`]: which column holds a quantity, in which unit.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ColumnSpec {
    /// The quantity.
    pub role: Role,
    /// The column.
    pub column: ColumnRef,
    /// Its unit; without it the header's unit is used.
    pub unit: Option<String>,
}

/// An explicit column mapping, parsed from `force=2:kN,accel=3:g,time=1:ms` (roles `force`,
/// `accel`/`acceleration`, `time`; columns by 1-based number or header name; units optional,
/// one of [`Role::accepted_units`]). The same string serves as the CLI's `--columns`, a query
/// parameter and a manifest field.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ColumnMap {
    /// The parts, at most one per role.
    pub specs: Vec<ColumnSpec>,
}

impl ColumnMap {
    /// The part for `role`.
    pub fn get(&self, role: Role) -> Option<&ColumnSpec> {
        self.specs.iter().find(|s| s.role == role)
    }
}

impl FromStr for ColumnMap {
    type Err = InvalidField;

    fn from_str(s: &str) -> Result<Self, InvalidField> {
        let mut specs: Vec<ColumnSpec> = Vec::new();
        for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
            let err = |m: String| InvalidField::new("columns", format!("{part:?}: {m}"));
            let (role, rest) = part
                .split_once('=')
                .ok_or_else(|| err("expected ROLE=COLUMN[:UNIT], e.g. force=2:kN".into()))?;
            let role = match role.trim().to_ascii_lowercase().as_str() {
                "force" | "f" => Role::Force,
                "accel" | "acceleration" | "a" => Role::Acceleration,
                "time" | "t" => Role::Time,
                other => {
                    return Err(err(format!(
                        "role {other:?} is not one of force, accel, time"
                    )))
                }
            };
            let (col, unit) = match rest.rsplit_once(':') {
                Some((c, u)) => (c.trim(), Some(u.trim())),
                None => (rest.trim(), None),
            };
            if col.is_empty() {
                return Err(err("no column: give its 1-based number or header".into()));
            }
            let column = match col.parse::<usize>() {
                Ok(0) => return Err(err("columns are numbered from 1".into())),
                Ok(n) => ColumnRef::Number(n),
                Err(_) => ColumnRef::Name(col.to_string()),
            };
            let unit = match unit {
                Some(u) if si_factor(role, u).is_none() => {
                    return Err(err(format!(
                        "unit {u:?} is not a {} unit: accepted {}",
                        role.name(),
                        role.accepted_units()
                    )))
                }
                Some(u) => Some(u.to_string()),
                None => None,
            };
            if specs.iter().any(|x| x.role == role) {
                return Err(err(format!("{} is mapped twice", role.name())));
            }
            specs.push(ColumnSpec { role, column, unit });
        }
        Ok(ColumnMap { specs })
    }
}

/// What the caller states about a CSV file; `None` fields are detected or read from it.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CsvOptions {
    /// The cell delimiter (`,`, `;` or tab); detected from the first data row without it.
    pub delimiter: Option<char>,
    /// Whether numbers are written with a decimal comma (`0,5`); detected without it
    /// (possible only when the delimiter is not a comma).
    pub decimal_comma: Option<bool>,
    /// Columns by number or name, with units; the header decides the rest.
    pub columns: ColumnMap,
    /// The sampling rate (Hz): needed without a time column (or a rate in the preamble),
    /// checked against the time column when there is one.
    pub sample_rate_hz: Option<f64>,
    /// The initial gauge pressure (Pa); overrides the preamble's.
    pub initial_gauge_pressure_pa: Option<f64>,
}

/// Reads a CSV export (see the module docs) into a trace and what the file said about it.
pub fn csv_with(bytes: &[u8], opts: &CsvOptions) -> Result<(TraceInput, Metadata), InvalidField> {
    let mut md = Metadata::default();
    let text = decode(bytes, &mut md);
    let layout = Layout::read(&text, opts)?;
    layout.read_preamble(&mut md)?;
    let cols = layout.columns(opts)?;
    let mut rows = rows::read_rows(&layout, &cols)?;
    super::channels::scale(&mut rows.force, cols.force.factor);
    super::channels::scale(
        &mut rows.accel,
        cols.accel.as_ref().map_or(1.0, |c| c.factor),
    );
    let roles = [
        (Role::Force, Some(&cols.force)),
        (Role::Acceleration, cols.accel.as_ref()),
        (Role::Time, cols.time.as_ref()),
    ];
    for (role, col) in roles {
        if let Some(c) = col {
            md.channels.push(channel(role, c));
        }
    }
    let rate = rows::sample_rate(opts.sample_rate_hz, &md, cols.time.as_ref(), &rows)?;
    let pressure = initial_pressure(opts.initial_gauge_pressure_pa, &mut md);
    Ok((
        TraceInput {
            sample_rate_hz: rate,
            force_n: rows.force,
            piston_acceleration_m_s2: cols.accel.map(|_| rows.accel),
            initial_gauge_pressure_pa: pressure,
        },
        md,
    ))
}

fn channel(role: Role, c: &Col) -> ChannelInfo {
    ChannelInfo {
        role,
        name: c.label.clone(),
        unit: c.unit.clone(),
        factor: c.factor,
    }
}

/// The initial gauge pressure given, else the preamble's; a disagreement is a warning.
fn initial_pressure(given: Option<f64>, md: &mut Metadata) -> Option<f64> {
    if let (Some(g), Some(p)) = (given, md.initial_gauge_pressure_pa) {
        if (g - p).abs() > 1e-9 * g.abs().max(1.0) {
            md.warnings.push(format!(
                "initial gauge pressure: {g} Pa given, the preamble says {p} Pa: {g} Pa used"
            ));
        }
    }
    md.initial_gauge_pressure_pa = given.or(md.initial_gauge_pressure_pa);
    md.initial_gauge_pressure_pa
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fixture_trace() -> TraceInput {
        serde_json::from_slice(include_bytes!(
            "../../../tests/fixtures/trace-30kg-0.2m-150kPa.json"
        ))
        .unwrap()
    }

    #[test]
    fn lab_export_with_preamble_semicolons_and_decimal_commas_gives_the_json_trace() {
        // Written by scripts/make_lab_format_fixtures.py: time in ms, force in N,
        // acceleration in g, `#` and `key;value` preamble, `;` and decimal commas.
        let b = include_bytes!("../../../tests/fixtures/lab/trace-30kg-0.2m-150kPa-lab.csv");
        let (t, md) = csv_with(b, &CsvOptions::default()).unwrap();
        let want = fixture_trace();
        assert_eq!(t.sample_rate_hz, want.sample_rate_hz);
        assert_eq!(t.force_n, want.force_n, "force in N is read bit for bit");
        let (got, exp) = (
            t.piston_acceleration_m_s2.unwrap(),
            want.piston_acceleration_m_s2.unwrap(),
        );
        assert_eq!(got.len(), exp.len());
        for (g, e) in got.iter().zip(&exp) {
            // g -> m/s^2 with 17 significant digits printed: a few ulps.
            assert!((g - e).abs() <= 1e-13 * e.abs().max(1.0), "{g} vs {e}");
        }
        assert_eq!(md.test_id.as_deref(), Some("drop-30kg-0.2m"));
        assert_eq!(md.stated_sample_rate_hz, Some(50_000.0));
        assert_eq!(md.initial_gauge_pressure_pa, Some(150_000.0));
        assert_eq!(t.initial_gauge_pressure_pa, Some(150_000.0));
        let units: Vec<(&str, &str)> = md
            .channels
            .iter()
            .map(|c| (c.role.name(), c.unit.as_str()))
            .collect();
        assert_eq!(units, [("force", "N"), ("accel", "g"), ("time", "ms")]);
    }

    fn rows(header: &str, rate: f64, decimals: usize, n: usize, delim: &str) -> String {
        let mut s = format!("{header}\n");
        for i in 0..n {
            s.push_str(&format!(
                "{:.*}{delim}{}{delim}{}\n",
                decimals,
                i as f64 / rate,
                (i as f64 * 0.1).sin(),
                -(i as f64)
            ));
        }
        s
    }

    #[test]
    fn stamps_are_checked_against_their_printed_precision() {
        // 25.6 kHz to 6 decimals: steps of 39 or 40 us around 39.0625 us.
        let s = rows(
            "Time (s),Force (kN),Acceleration (g)",
            25_600.0,
            6,
            3000,
            ",",
        );
        let (t, _) = csv_with(s.as_bytes(), &CsvOptions::default()).unwrap();
        assert_eq!(t.sample_rate_hz, 25_600.0);
        assert_eq!(t.force_n.len(), 3000);
        assert!((t.force_n[1] - 0.1f64.sin() * 1e3).abs() < 1e-9);
        assert_eq!(t.piston_acceleration_m_s2.unwrap()[2], -2.0 * 9.80665);
        // 7 decimals, in ms, tab-separated.
        let s = rows("time [ms]\tforce [lbf]\taccel [m/s^2]", 25.6, 7, 2000, "\t");
        let (t, _) = csv_with(s.as_bytes(), &CsvOptions::default()).unwrap();
        assert_eq!(t.sample_rate_hz, 25_600.0);
        // A missing sample (a real gap) is more than the precision allows.
        let mut s = rows(
            "Time (s),Force (kN),Acceleration (g)",
            25_600.0,
            6,
            100,
            ",",
        );
        let cut = s.match_indices('\n').nth(50).unwrap().0;
        let next = s[cut + 1..].find('\n').unwrap() + cut + 1;
        s.replace_range(cut + 1..next + 1, "");
        let e = csv_with(s.as_bytes(), &CsvOptions::default()).unwrap_err();
        assert!(e.message.contains("evenly"), "{e}");
        assert_eq!(e.field, "row 52, column Time (s)");
        // 0.1 and 0.3 printed to one decimal could be 0.15 and 0.25 (a step of 0.1 each):
        // within their precision. Printed to two decimals, 0.10 and 0.30 are uneven.
        let one = b"time_s,contact_force_n\n0,1\n0.1,2\n0.3,3\n";
        assert!(csv_with(one, &CsvOptions::default()).is_ok());
        let two = b"time_s,contact_force_n\n0.00,1\n0.10,2\n0.30,3\n";
        let e = csv_with(two, &CsvOptions::default()).unwrap_err();
        assert!(e.message.contains("evenly"), "{e}");
    }

    #[test]
    fn columns_are_found_by_name_and_unit_or_by_the_map() {
        let s = "t,F,a\n0,1,2\n0.001,3,4\n";
        let e = csv_with(s.as_bytes(), &CsvOptions::default()).unwrap_err();
        assert_eq!(e.field, "header");
        let opts = CsvOptions {
            columns: "force=2:kN,accel=a:g,time=1:ms".parse().unwrap(),
            ..Default::default()
        };
        let (t, md) = csv_with(s.as_bytes(), &opts).unwrap();
        assert_eq!(t.force_n, [1000.0, 3000.0]);
        assert_eq!(
            t.piston_acceleration_m_s2.unwrap(),
            [2.0 * 9.80665, 4.0 * 9.80665]
        );
        assert_eq!(t.sample_rate_hz, 1e6);
        assert_eq!(md.channels[0].unit, "kN");
        // Without a header, by number.
        let opts = CsvOptions {
            columns: "force=2:N".parse().unwrap(),
            sample_rate_hz: Some(5e4),
            ..Default::default()
        };
        let (t, _) = csv_with(b"0,1.5\n1,2.5\n", &opts).unwrap();
        assert_eq!(t.force_n, [1.5, 2.5]);
        // A force column without a unit is refused, not guessed.
        let e = csv_with(b"Time (s),Force\n0,1\n0.1,2\n", &CsvOptions::default()).unwrap_err();
        assert!(e.message.contains("states no unit"), "{e}");
        let e = csv_with(b"time_s,Force (MN)\n0,1\n0.1,2\n", &CsvOptions::default()).unwrap_err();
        assert!(e.message.contains("\"MN\""), "{e}");
    }

    #[test]
    fn column_maps_name_the_wrong_part() {
        for (s, part) in [
            ("force=2:kN,accel", "\"accel\""),
            ("force=0", "\"force=0\""),
            ("mass=2", "\"mass=2\""),
            ("force=2:kg", "\"force=2:kg\""),
            ("force=2,force=3", "\"force=3\""),
            ("force=:N", "\"force=:N\""),
        ] {
            let e = s.parse::<ColumnMap>().unwrap_err();
            assert_eq!(e.field, "columns");
            assert!(e.message.starts_with(part), "{s}: {e}");
        }
        let m: ColumnMap = "force=Kraft:kN, time=1".parse().unwrap();
        assert_eq!(m.specs[0].column, ColumnRef::Name("Kraft".into()));
        assert_eq!(m.specs[1].unit, None);
    }

    #[test]
    fn duplicate_names_and_open_quotes_are_named() {
        let e = csv_with(
            b"time_s,force_n,force_n\n0,1,2\n0.1,2,3\n",
            &CsvOptions::default(),
        )
        .unwrap_err();
        assert!(e.message.contains("\"force_n\" appears twice"), "{e}");
        let e = csv_with(
            b"time_s,force_n\n0,1\n0.1,\"2\n0.2,3\n",
            &CsvOptions::default(),
        )
        .unwrap_err();
        assert_eq!(e.field, "row 3");
        assert!(e.message.contains("unterminated quote"), "{e}");
        // Quoted cells with an escaped quote in the header.
        let (t, _) = csv_with(
            b"\"Time (s)\",\"Force \"\"rod\"\" (N)\"\n\"0\",\"1\"\n\"0.5\",\"2\"\n",
            &CsvOptions {
                sample_rate_hz: Some(2.0),
                ..Default::default()
            },
        )
        .unwrap();
        assert_eq!(t.force_n, [1.0, 2.0]);
    }

    #[test]
    fn preamble_metadata_and_stated_choices_are_honoured() {
        let s = "Test ID: A-17\nSampling interval (us);20\nInitial pressure;1,5 bar\n\
                 Force (N);piston_acceleration_m_s2\n1,5;2\n2,5;3\n";
        let (t, md) = csv_with(s.as_bytes(), &CsvOptions::default()).unwrap();
        assert_eq!(md.test_id.as_deref(), Some("A-17"));
        assert_eq!(t.sample_rate_hz, 50_000.0);
        assert_eq!(t.initial_gauge_pressure_pa, Some(150_000.0));
        assert_eq!(t.force_n, [1.5, 2.5]);
        // A stated rate that disagrees with the preamble is refused.
        let e = csv_with(
            s.as_bytes(),
            &CsvOptions {
                sample_rate_hz: Some(25_600.0),
                ..Default::default()
            },
        )
        .unwrap_err();
        assert_eq!(e.field, "sample_rate_hz");
        // A stated delimiter that does not fit finds no data row.
        let e = csv_with(
            s.as_bytes(),
            &CsvOptions {
                delimiter: Some(','),
                ..Default::default()
            },
        );
        assert!(e.is_err());
        // The legacy wrapper still reads the project's own CSV.
        let old = super::super::csv(
            include_bytes!("../../../tests/fixtures/trace-30kg-0.2m-150kPa.csv"),
            None,
            None,
        )
        .unwrap();
        let want = fixture_trace();
        assert_eq!(old.force_n, want.force_n);
        assert_eq!(old.sample_rate_hz, 50_000.0);
    }

    #[test]
    fn every_truncation_of_the_lab_csv_is_a_trace_or_an_error() {
        let b = include_bytes!("../../../tests/fixtures/lab/trace-30kg-0.2m-150kPa-lab.csv");
        for cut in (0..b.len()).step_by(131).chain(b.len() - 300..b.len()) {
            let _ = csv_with(&b[..cut], &CsvOptions::default());
        }
    }
}
