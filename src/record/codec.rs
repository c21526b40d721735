//! How a record is packed: the trace (lossless, per channel f64 XOR previous, byte-transposed,
//! LZ4) and the answer as JSON.

#[allow(unused_imports)]
use super::*;

/// How a trace is packed: per channel, each f64 XOR the previous one, the eight bytes of the
/// values transposed (all first bytes, then all second bytes, ...), then LZ4 with the length
/// in front. Lossless: the identification of a stored trace is the one made then.
pub const TRACE_ENCODING: &str = "f64-xor-shuffle-lz4";

/// Packs the channels of a trace (see [`TRACE_ENCODING`]).
pub fn encode_trace(channels: &[&[f64]]) -> Vec<u8> {
    let n: usize = channels.iter().map(|c| c.len()).sum();
    let mut shuffled = vec![0u8; n * 8];
    let mut base = 0;
    for ch in channels {
        let len = ch.len();
        let mut prev = 0u64;
        for (i, x) in ch.iter().enumerate() {
            let bits = x.to_bits();
            let d = (bits ^ prev).to_le_bytes();
            prev = bits;
            for (k, b) in d.iter().enumerate() {
                shuffled[base + k * len + i] = *b;
            }
        }
        base += len * 8;
    }
    lz4_flex::compress_prepend_size(&shuffled)
}

/// Unpacks `channels` channels of `samples` samples each; `None` when the bytes are not such
/// a trace (the declared size is checked before anything is allocated).
pub fn decode_trace(bytes: &[u8], channels: usize, samples: usize) -> Option<Vec<Vec<f64>>> {
    let want = channels.checked_mul(samples)?.checked_mul(8)?;
    let declared = u32::from_le_bytes(bytes.get(..4)?.try_into().ok()?) as usize;
    if declared != want {
        return None;
    }
    let raw = lz4_flex::decompress_size_prepended(bytes).ok()?;
    if raw.len() != want {
        return None;
    }
    let mut out = Vec::with_capacity(channels);
    for c in 0..channels {
        let block = &raw[c * samples * 8..(c + 1) * samples * 8];
        let mut prev = 0u64;
        let mut ch = Vec::with_capacity(samples);
        for i in 0..samples {
            let mut d = [0u8; 8];
            for (k, b) in d.iter_mut().enumerate() {
                *b = block[k * samples + i];
            }
            let bits = u64::from_le_bytes(d) ^ prev;
            prev = bits;
            ch.push(f64::from_bits(bits));
        }
        out.push(ch);
    }
    Some(out)
}

/// Packs a record into a row (what the writer does off the hot path).
pub fn pack(rec: &NewRecord, settings: &Settings) -> Row {
    let id = &rec.identification;
    let t = &rec.trace;
    let mut channels: Vec<&[f64]> = vec![&t.force_n];
    if let Some(a) = &t.piston_acceleration_m_s2 {
        channels.push(a);
    }
    let packed = encode_trace(&channels);
    let cap = settings.trace_cap();
    let (trace, trace_note) = if packed.len() > cap {
        (
            None,
            Some(format!(
                "the packed trace is {} bytes, over the record's cap of {cap} bytes per record{}",
                packed.len(),
                if cap < settings.max_trace_bytes {
                    " (a fiftieth of its byte budget)"
                } else {
                    ""
                }
            )),
        )
    } else {
        (Some(packed), None)
    };
    let finite = |x: f64| x.is_finite().then_some(x);
    let summary = Summary {
        id: 0,
        recorded_at: format_utc_ms(rec.recorded_at_ms),
        door: rec.source.door,
        route: rec.source.route.clone(),
        test_id: rec.source.tags.test_id.clone(),
        labels: rec.source.tags.labels.clone(),
        map_id: rec.map_id.clone(),
        map_checksum: rec.map_checksum.clone(),
        strategy_map_id: rec.strategy_map.as_ref().map(|s| s.0.clone()),
        strategy_map_checksum: rec.strategy_map.as_ref().map(|s| s.1.clone()),
        method: enum_name(&id.method),
        mass_kg: id.mass_kg,
        velocity_m_s: id.velocity_m_s,
        mass_sigma_kg: finite(id.uncertainty.mass_kg),
        velocity_sigma_m_s: finite(id.uncertainty.velocity_m_s),
        fit_verdict: id.fit.map(|f| enum_name(&f.verdict)),
        reduced_chi_square: id.fit.and_then(|f| finite(f.reduced_chi_square)),
        decision_time_s: id.decision_time_s,
        decision_rule: id
            .decision
            .as_ref()
            .map(|d| enum_name(&d.rule))
            .unwrap_or_else(|| "window".into()),
        strategy: rec.valve_strategy.as_ref().map(|r| r.strategy.clone()),
        warnings: id.warnings.len() as i64,
        compute_time_us: rec.compute_time_us,
        sample_rate_hz: t.sample_rate_hz,
        trace_samples: t.force_n.len() as i64,
        trace_stored: trace.is_some(),
        peak_force_n: rec
            .analysis
            .as_ref()
            .and_then(|a| finite(a.peak_force_n.value)),
        absorbed_energy_j: rec
            .analysis
            .as_ref()
            .and_then(|a| finite(a.absorbed_energy_j.value)),
    };
    Row {
        summary,
        recorded_at_ms: rec.recorded_at_ms,
        request_id: rec.source.request_id.clone(),
        client: rec.source.client.clone(),
        stream_sample_index: rec.source.stream_sample_index.map(|i| i as i64),
        options: rec.options.to_string(),
        result: rec.answer().to_string(),
        initial_gauge_pressure_pa: t.initial_gauge_pressure_pa,
        trace_channels: channels.len() as i64,
        trace,
        trace_note,
    }
}

/// The answer as `/v1/identify` sends it (without the compute time): the identification's
/// fields and `valve_strategy`.
pub fn answer_json(id: &Identification, rec: Option<&Recommendation>) -> serde_json::Value {
    let mut v = serde_json::to_value(id).unwrap_or_else(|_| serde_json::json!({}));
    if let Some(o) = v.as_object_mut() {
        o.insert(
            "valve_strategy".into(),
            serde_json::to_value(rec).unwrap_or(serde_json::Value::Null),
        );
    }
    v
}

impl NewRecord {
    /// The answer as the door gave it (the identification, the recommendation, and the
    /// conditioning and analysis when there were any): the record's `result`.
    pub fn answer(&self) -> serde_json::Value {
        let mut v = answer_json(&self.identification, self.valve_strategy.as_ref());
        if let Some(o) = v.as_object_mut() {
            if let Some(k) = &self.known {
                o.insert("known".into(), serde_json::to_value(k).unwrap_or_default());
            }
            if let Some(a) = &self.analysis {
                o.insert(
                    "analysis".into(),
                    serde_json::to_value(a).unwrap_or_default(),
                );
            }
        }
        v
    }
}

pub(crate) fn enum_name<T: Serialize>(v: &T) -> String {
    serde_json::to_value(v)
        .ok()
        .and_then(|v| v.as_str().map(str::to_string))
        .unwrap_or_default()
}
