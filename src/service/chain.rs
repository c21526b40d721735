//! What the door does with a declared measurement chain beyond the hum (`identify::chain`):
//! the map built for the chain's dynamics chosen when the request names none, the gains
//! undone and the software filter applied to the trace, and the warning of a chain that
//! differs from its map's.

use crate::error::InvalidField;
use crate::identify;
use crate::identify::chain::{Chain, Conditioned};
use crate::identify::features::FeatureConfig;
use crate::identify::TraceInput;
use crate::maps::MapFile;

/// The warning's tag: a declared chain whose dynamics differ from the map's.
pub const CHAIN_MISMATCH: &str = "chain-mismatch";

/// The warning of a declared chain whose dynamics differ from `map`'s, with the fix; `None`
/// when they agree.
pub fn mismatch(chain: &Chain, map: &MapFile) -> Option<String> {
    let d = chain.dynamics_difference(&map.chain())?;
    Some(format!(
        "{CHAIN_MISMATCH}: the trace's measurement chain is not the one map '{}' was built for ({d}): the features are compared unlike with like and the answer may be biased; build a map for it with `impactometer map build --chain CHAIN.json` (the chain's dynamics) and load it",
        map.id
    ))
}

/// `input` with the chain's gains undone and its software filter applied (`None`: nothing
/// to do, the trace is used as it is).
pub fn prepare(input: &TraceInput, chain: &Chain) -> Result<Option<TraceInput>, InvalidField> {
    let gains = chain.force.sensitivity != 1.0 || chain.acceleration.sensitivity != 1.0;
    if !gains && chain.software_filter.is_none() {
        return Ok(None);
    }
    input.validate()?;
    let mut out = input.clone();
    let fs = out.sample_rate_hz;
    chain.undo_gains(
        &mut out.force_n,
        out.piston_acceleration_m_s2.as_deref_mut(),
    );
    match (chain.software_filter, out.piston_acceleration_m_s2.as_mut()) {
        // Both channels through the filter side by side (one pass's time).
        (Some(c), Some(a)) => {
            let (f, g) = crate::signal::cfc::filter_pair(
                &out.force_n,
                a,
                fs,
                c,
                ["force_n", "piston_acceleration_m_s2"],
            )
            .map_err(|e| InvalidField::new("chain.software_filter", e.message))?;
            out.force_n = f;
            *a = g;
        }
        _ => chain.software(&mut out.force_n, fs, "chain.software_filter")?,
    }
    Ok(Some(out))
}

/// What the whitened waveform fit reads when a software filter is declared: the samples
/// before it (gains undone), the hum removed and the noise modelled on their own baseline
/// ([`identify::chain::condition`] with the filter left out), from `read_from` on (where the
/// filtered trace's identification starts, so that its times hold). The filter applied to
/// trace and model alike changes nothing the comparison needs, but its smoothed noise leaves
/// the AR model nothing to whiten above the cutoff; the samples as acquired are compared with
/// the model through the analog links. `None` without a software filter (the conditioned
/// trace is read); the error says why the unfiltered samples could not be conditioned.
pub fn unfiltered_for_waveform(
    input: &TraceInput,
    chain: &Chain,
    cfg: &FeatureConfig,
    read_from: usize,
) -> Option<Result<(TraceInput, Conditioned), String>> {
    let filter = chain.software_filter?;
    let raw = Chain {
        software_filter: None,
        ..*chain
    };
    let run = || -> Result<(TraceInput, Conditioned), String> {
        let gained = prepare(input, &raw).map_err(|e| e.to_string())?;
        let c = identify::chain::condition(gained.as_ref().unwrap_or(input), &raw, cfg)
            .map_err(|e| e.to_string())?
            .ok_or("no mains frequency is declared")?;
        if read_from >= c.whole.force_n.len() {
            return Err("the trace ends before the identification's start".into());
        }
        Ok((identify::chain::from_sample(&c.whole, read_from), c))
    };
    Some(run().map_err(|e| {
        format!(
            "the samples before the software filter (CFC {:.0}): {e}",
            filter.class_hz()
        )
    }))
}

/// The chain report's note of a waveform fit made on the samples before the software filter
/// ([`unfiltered_for_waveform`]); `None` without one.
pub fn unfiltered_note(chain: &Chain) -> Option<String> {
    let f = chain.software_filter?;
    Some(format!(
        "the waveform fit read the samples before the software filter (CFC {:.0}), with the model through the analog links alone: the filter, applied to both, would leave the noise model nothing to whiten above its cutoff; the features were read filtered",
        f.class_hz()
    ))
}
