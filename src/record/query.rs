//! A query of the record: filters read from parameters (the same for HTTP and the CLI), the
//! page and its keyset cursor.

#[allow(unused_imports)]
use super::*;

/// Which records a query asks for; every filter is optional and they combine with AND.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Query {
    /// Recorded at or after (UTC ms).
    pub from_ms: Option<i64>,
    /// Recorded before (UTC ms).
    pub to_ms: Option<i64>,
    /// Map id.
    pub map_id: Option<String>,
    /// Test id.
    pub test_id: Option<String>,
    /// Carries this label.
    pub label: Option<String>,
    /// `good`, `poor` or `mismatch`.
    pub fit_verdict: Option<String>,
    /// Door.
    pub door: Option<Door>,
    /// Mass range (kg), inclusive.
    pub mass_min_kg: Option<f64>,
    /// Upper mass (kg).
    pub mass_max_kg: Option<f64>,
    /// Velocity range (m/s), inclusive.
    pub velocity_min_m_s: Option<f64>,
    /// Upper velocity (m/s).
    pub velocity_max_m_s: Option<f64>,
    /// Peak force range (N), inclusive (records with an analysis only).
    pub peak_force_min_n: Option<f64>,
    /// Upper peak force (N).
    pub peak_force_max_n: Option<f64>,
    /// Absorbed energy range (J), inclusive (records with an analysis only).
    pub absorbed_energy_min_j: Option<f64>,
    /// Upper absorbed energy (J).
    pub absorbed_energy_max_j: Option<f64>,
    /// Older than this cursor (from the previous page's `next_cursor`).
    pub before: Option<Cursor>,
    /// Records per page.
    pub limit: usize,
}

// Query parameters (HTTP and CLI take the same) -> a query.

pub(crate) fn number(p: &HashMap<String, String>, k: &str) -> Result<Option<f64>, InvalidField> {
    match p.get(k) {
        None => Ok(None),
        Some(v) => match v.trim().parse::<f64>() {
            Ok(x) if x.is_finite() => Ok(Some(x)),
            _ => Err(InvalidField::new(
                k,
                format!("got {v:?}, accepted: a finite number"),
            )),
        },
    }
}

pub(crate) fn text(
    p: &HashMap<String, String>,
    k: &str,
    max: usize,
) -> Result<Option<String>, InvalidField> {
    match p.get(k) {
        None => Ok(None),
        Some(v)
            if !v.is_empty() && v.chars().count() <= max && !v.chars().any(char::is_control) =>
        {
            Ok(Some(v.clone()))
        }
        Some(_) => Err(InvalidField::new(
            k,
            format!("accepted: 1 to {max} printable characters"),
        )),
    }
}

pub(crate) fn time(p: &HashMap<String, String>, k: &str) -> Result<Option<i64>, InvalidField> {
    match p.get(k) {
        None => Ok(None),
        Some(v) => parse_utc(v).map(Some).ok_or_else(|| {
            InvalidField::new(
                k,
                format!("got {v:?}, accepted: an RFC 3339 time such as 2026-12-14T14:02:00Z (or +01:00), or a date such as 2026-12-14"),
            )
        }),
    }
}

impl Query {
    /// The record query of a query string: `map_key` names the recorded-map filter (`map_id`
    /// for a listing; `recorded_map_id` for a batch re-identification, whose `map_id` is the
    /// new map).
    pub fn from_params(
        p: &HashMap<String, String>,
        map_key: &str,
        default_limit: usize,
        max_limit: usize,
    ) -> Result<Query, InvalidField> {
        let limit = match p.get("limit") {
            None => default_limit,
            Some(v) => match v.trim().parse::<usize>() {
                Ok(n) if (1..=max_limit).contains(&n) => n,
                _ => {
                    return Err(InvalidField::new(
                        "limit",
                        format!("got {v:?}, accepted: 1 to {max_limit}"),
                    ))
                }
            },
        };
        let q = Query {
            from_ms: time(p, "from")?,
            to_ms: time(p, "to")?,
            map_id: text(p, map_key, 128)?,
            test_id: text(p, "test_id", crate::record::MAX_TEST_ID_CHARS)?,
            label: match p.get("label") {
                None => None,
                Some(l) => {
                    check_label(l, "label")?;
                    Some(l.clone())
                }
            },
            fit_verdict: match p.get("fit_verdict").map(String::as_str) {
                None => None,
                Some(v @ ("good" | "poor" | "mismatch")) => Some(v.to_string()),
                Some(v) => {
                    return Err(InvalidField::new(
                        "fit_verdict",
                        format!("got {v:?}, accepted: good, poor, mismatch"),
                    ))
                }
            },
            door: match p.get("door") {
                None => None,
                Some(v) => Some(Door::parse(v).ok_or_else(|| {
                    InvalidField::new(
                        "door",
                        format!("got {v:?}, accepted: http, stream, cli, inbox"),
                    )
                })?),
            },
            mass_min_kg: number(p, "mass_min_kg")?,
            mass_max_kg: number(p, "mass_max_kg")?,
            velocity_min_m_s: number(p, "velocity_min_m_s")?,
            velocity_max_m_s: number(p, "velocity_max_m_s")?,
            peak_force_min_n: number(p, "peak_force_min_n")?,
            peak_force_max_n: number(p, "peak_force_max_n")?,
            absorbed_energy_min_j: number(p, "absorbed_energy_min_j")?,
            absorbed_energy_max_j: number(p, "absorbed_energy_max_j")?,
            before: match p.get("cursor") {
                None => None,
                Some(c) => Some(Cursor::parse(c).ok_or_else(|| {
                    InvalidField::new(
                        "cursor",
                        format!("got {c:?}, accepted: the next_cursor of the previous page"),
                    )
                })?),
            },
            limit,
        };
        for (lo, hi, name) in [
            (q.from_ms.map(|x| x as f64), q.to_ms.map(|x| x as f64), "to"),
            (q.mass_min_kg, q.mass_max_kg, "mass_max_kg"),
            (q.velocity_min_m_s, q.velocity_max_m_s, "velocity_max_m_s"),
            (q.peak_force_min_n, q.peak_force_max_n, "peak_force_max_n"),
            (
                q.absorbed_energy_min_j,
                q.absorbed_energy_max_j,
                "absorbed_energy_max_j",
            ),
        ] {
            if let (Some(a), Some(b)) = (lo, hi) {
                if b < a {
                    return Err(InvalidField::new(
                        name,
                        "accepted: at least the lower end of the range",
                    ));
                }
            }
        }
        Ok(q)
    }
}

/// A page of the record, as `GET /v1/impacts` and `impactometer impacts list` give it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[cfg_attr(feature = "openapi", schema(as = ImpactPage))]
pub struct Page {
    /// The records, newest first.
    pub impacts: Vec<Summary>,
    /// Pass as `cursor` for the next (older) page; null on the last page.
    pub next_cursor: Option<String>,
}

impl Page {
    /// The page `q` gave: a next cursor when it is full (there may be more).
    pub fn new(impacts: Vec<Summary>, q: &Query) -> Page {
        Page {
            next_cursor: q.next_cursor(&impacts),
            impacts,
        }
    }
}

impl Query {
    /// The cursor after `rows`, the answer to this query, when the page is full.
    pub fn next_cursor(&self, rows: &[Summary]) -> Option<String> {
        let last = rows.last().filter(|_| rows.len() == self.limit)?;
        Some(
            Cursor {
                recorded_at_ms: parse_utc(&last.recorded_at)?,
                id: last.id,
            }
            .text(),
        )
    }
}

/// A position in the newest-first order: the last record of a page.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Cursor {
    /// Its time (UTC ms).
    pub recorded_at_ms: i64,
    /// Its id.
    pub id: i64,
}

impl Cursor {
    /// `MS_ID`, as `next_cursor` gives it.
    pub fn parse(s: &str) -> Option<Cursor> {
        let (a, b) = s.split_once('_')?;
        Some(Cursor {
            recorded_at_ms: a.parse().ok()?,
            id: b.parse().ok()?,
        })
    }

    /// The cursor's text.
    pub fn text(&self) -> String {
        format!("{}_{}", self.recorded_at_ms, self.id)
    }
}
