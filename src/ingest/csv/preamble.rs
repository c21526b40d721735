//! The preamble's `key: value` lines: test id, sample rate or interval, initial pressure.

use crate::ingest::channels::{si_factor, Metadata, Role};

use super::cells::{name_and_unit, normal_key, parse_num};
use super::PSI_PA;

/// A value with an optional unit after it (`25.6 kHz`, `150kPa`, `1,5 bar`).
fn value_and_unit(v: &str, comma: bool) -> Option<(f64, String)> {
    let v = v.trim();
    let k = v
        .find(|c: char| !(c.is_ascii_digit() || matches!(c, '.' | ',' | '-' | '+' | 'e' | 'E')))
        .unwrap_or(v.len());
    // An exponent letter at the end of the number would swallow a unit's first letter only
    // for units starting with e/E, of which there are none here.
    let (num, unit) = v.split_at(k);
    let x = parse_num(num, comma || (num.contains(',') && !num.contains('.')))?;
    x.is_finite().then(|| (x, unit.trim().to_string()))
}

/// A rate from a value and its unit (Hz, kHz, MHz, S/s, kS/s), or from an interval (s, ms, us).
fn rate_from(x: f64, unit: &str) -> Option<f64> {
    let u = unit.trim();
    let r = match u {
        "" | "Hz" | "hz" | "S/s" | "1/s" | "Sa/s" => x,
        "kHz" | "khz" | "KHz" | "kS/s" => x * 1e3,
        "MHz" | "MS/s" => x * 1e6,
        _ => return None,
    };
    (r.is_finite() && r > 0.0).then_some(r)
}

fn pressure_from(x: f64, unit: &str) -> Option<f64> {
    let f = match unit.trim() {
        "Pa" | "pa" => 1.0,
        "hPa" | "mbar" => 100.0,
        "kPa" | "kpa" => 1e3,
        "MPa" => 1e6,
        "bar" => 1e5,
        "psi" | "psig" => PSI_PA,
        _ => return None,
    };
    Some(x * f)
}

/// Reads one preamble line's `key`/`value` into the metadata.
pub(super) fn preamble(key: &str, value: &str, comma: bool, md: &mut Metadata) {
    let (name, key_unit) = name_and_unit(key);
    let k = normal_key(&name);
    let value = value.trim().trim_matches('"').trim();
    if value.is_empty() {
        return;
    }
    let with_unit = |u: String| -> String {
        if u.is_empty() {
            key_unit.clone().unwrap_or_default()
        } else {
            u
        }
    };
    if matches!(
        k.as_str(),
        "testid" | "test" | "testnumber" | "testno" | "testname" | "id" | "runid" | "run"
    ) {
        md.test_id = Some(value.to_string());
    } else if k.starts_with("samplerate")
        || k.starts_with("samplingrate")
        || k.starts_with("samplingfrequency")
        || k.starts_with("samplefrequency")
        || k == "fs"
        || k == "rate"
        || k == "scanrate"
    {
        match value_and_unit(value, comma).and_then(|(x, u)| rate_from(x, &with_unit(u))) {
            Some(r) => md.stated_sample_rate_hz = Some(r),
            None => md.warnings.push(format!(
                "preamble {key:?}: {value:?} is not a rate (a number in Hz, kHz, S/s): ignored"
            )),
        }
    } else if k.starts_with("samplinginterval") || k == "dt" || k.starts_with("sampleinterval") {
        let r = value_and_unit(value, comma).and_then(|(x, u)| {
            let u = with_unit(u);
            let f = si_factor(Role::Time, if u.is_empty() { "s" } else { &u })?;
            let dt = x * f;
            (dt > 0.0).then(|| super::super::rate_from_increment(dt))
        });
        match r {
            Some(r) => md.stated_sample_rate_hz = Some(r),
            None => md.warnings.push(format!(
                "preamble {key:?}: {value:?} is not an interval (a number in s, ms, us): ignored"
            )),
        }
    } else if k.contains("pressure") {
        if k.contains("abs") {
            md.warnings.push(format!(
                "preamble {key:?}: an absolute pressure is not the initial gauge pressure: ignored"
            ));
            return;
        }
        let p = value_and_unit(value, comma).and_then(|(x, u)| {
            let u = with_unit(u);
            let u = if u.is_empty() {
                unit_suffix_pa(&name).unwrap_or("")
            } else {
                &u
            };
            pressure_from(x, u)
        });
        match p {
            Some(p) => md.initial_gauge_pressure_pa = Some(p),
            None => md.warnings.push(format!(
                "preamble {key:?}: {value:?} is not a pressure with a unit (Pa, kPa, bar, psi): ignored"
            )),
        }
    }
}

fn unit_suffix_pa(name: &str) -> Option<&'static str> {
    let n = name.to_ascii_lowercase();
    if n.ends_with("_kpa") {
        Some("kPa")
    } else if n.ends_with("_pa") {
        Some("Pa")
    } else if n.ends_with("_bar") {
        Some("bar")
    } else {
        None
    }
}
