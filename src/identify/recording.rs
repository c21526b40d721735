//! A long trace holding several impacts (a day's test series, a stream saved to disk) split
//! into one window per impact, as the single-drop file of each would hold it.
//!
//! The split is the stream's ([`super::stream::StreamIdentifier`]) run over the recording, so
//! a recording identified in batch gives the answers a live stream of the same samples gives:
//! the stream's trigger finds each onset; an impact's window starts where the stream's
//! buffer started (the quiet after the previous impact, or, after a baseline longer than the
//! buffer, the buffer's kept half: a pre-trigger baseline of at least half the buffer), and
//! ends where the stream saw the impact end (the force at its baseline for 20 ms), where the
//! next impact's window starts, or at the recording's end. After an impact has ended the
//! stream re-arms for the next. Pure: samples in, windows out.

use super::features::FeatureConfig;
use super::stream::{Event, StreamIdentifier};
use super::TraceInput;

/// Most impacts one recording may hold (a day's drop-test series is a few hundred); a
/// recording with more is refused before any is identified.
pub const MAX_RECORDING_IMPACTS: usize = 1000;

/// One impact of a recording: sample indices into the recording.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ImpactWindow {
    /// First sample of the window (its pre-trigger baseline included).
    pub start: usize,
    /// One past its last sample.
    pub end: usize,
    /// The trigger's sample.
    pub trigger: usize,
    /// The sample that completed the features (a stream decides there); the recording's
    /// last sample for an impact cut short by the end of the recording.
    pub decided: usize,
}

/// Why a recording was not split.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TooManyImpacts {
    /// The most accepted.
    pub max: usize,
    /// Where the impact over the cap triggered (sample index).
    pub at: usize,
}

/// The impacts of `force` sampled at `fs` Hz, found with the extractor options `cfg` and the
/// stream's buffer of `baseline_s` seconds, in order; at most `max` of them.
pub fn split(
    force: &[f64],
    fs: f64,
    cfg: &FeatureConfig,
    baseline_s: f64,
    max: usize,
) -> Result<Vec<ImpactWindow>, TooManyImpacts> {
    let n = force.len();
    let mut ident = StreamIdentifier::new(fs, *cfg, false, baseline_s);
    let mut out: Vec<ImpactWindow> = Vec::new();
    // Whether the last window's impact is still going on (its end not seen yet).
    let mut open = false;
    for (i, &f) in force.iter().enumerate() {
        match ident.push(f, 0.0) {
            Event::Ready { .. } => {
                let start = ident.buffer_start() as usize;
                let trigger = ident.trigger_at().map_or(i, |t| t as usize);
                if open {
                    // The previous impact never ended (the stream gave up on it): it ends
                    // where this one's window starts.
                    if let Some(last) = out.last_mut() {
                        last.end = last.end.min(start.max(last.trigger + 1));
                    }
                }
                if out.len() == max {
                    return Err(TooManyImpacts { max, at: trigger });
                }
                out.push(ImpactWindow {
                    start,
                    end: n,
                    trigger,
                    decided: i,
                });
                open = true;
            }
            Event::ImpactEnded { sample_index, .. } => {
                if let Some(last) = out.last_mut().filter(|_| open) {
                    last.end = (sample_index as usize + 1).min(n);
                }
                open = false;
            }
            _ => {}
        }
    }
    // Triggered, but the recording ends before the features are complete: the impact is
    // still one, identified on what there is (as a short single-drop file is).
    if let Some(t) = ident.trigger_at().map(|t| t as usize) {
        if out.last().is_none_or(|w| w.trigger != t) {
            if out.len() == max {
                return Err(TooManyImpacts { max, at: t });
            }
            out.push(ImpactWindow {
                start: ident.buffer_start() as usize,
                end: n,
                trigger: t,
                decided: n.saturating_sub(1),
            });
        }
    }
    Ok(out)
}

impl ImpactWindow {
    /// The window's samples of `recording` as a trace of their own.
    pub fn cut(&self, recording: &TraceInput) -> TraceInput {
        let (a, b) = (self.start, self.end.min(recording.force_n.len()));
        TraceInput {
            sample_rate_hz: recording.sample_rate_hz,
            force_n: recording.force_n[a..b].to_vec(),
            piston_acceleration_m_s2: recording
                .piston_acceleration_m_s2
                .as_ref()
                .map(|x| x[a.min(x.len())..b.min(x.len())].to_vec()),
            initial_gauge_pressure_pa: recording.initial_gauge_pressure_pa,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pulse(n: usize, at: usize, len: usize, height: f64) -> Vec<f64> {
        (0..n)
            .map(|i| {
                let j = i as f64 - at as f64;
                let noise = ((i * 7919 % 101) as f64 - 50.0) * 1e-3;
                if j >= 0.0 && j < len as f64 {
                    height * (std::f64::consts::PI * j / len as f64).sin() + noise
                } else {
                    noise
                }
            })
            .collect()
    }

    fn cfg() -> FeatureConfig {
        FeatureConfig::default()
    }

    #[test]
    fn three_pulses_give_three_windows_in_order_each_holding_its_trigger() {
        let fs = 50_000.0;
        let mut f = pulse(20_000, 3_000, 1_000, 1000.0);
        for at in [9_000usize, 15_000] {
            for (i, v) in pulse(20_000, at, 1_000, 800.0).iter().enumerate() {
                if i >= at {
                    f[i] = *v;
                }
            }
        }
        let w = split(&f, fs, &cfg(), 0.1, 10).unwrap();
        assert_eq!(w.len(), 3, "{w:?}");
        for (k, at) in [3_000usize, 9_000, 15_000].iter().enumerate() {
            assert!(
                w[k].start < w[k].trigger && w[k].trigger < w[k].end,
                "{w:?}"
            );
            assert!(w[k].trigger.abs_diff(*at) < 20, "{k}: {w:?}");
            if k > 0 {
                assert!(w[k - 1].end <= w[k].start, "{w:?}");
            }
        }
        // The cap is stated and kept.
        assert_eq!(
            split(&f, fs, &cfg(), 0.1, 2),
            Err(TooManyImpacts {
                max: 2,
                at: w[2].trigger
            })
        );
        // No impact: no window.
        assert!(split(&pulse(20_000, 30_000, 1, 0.0), fs, &cfg(), 0.1, 10)
            .unwrap()
            .is_empty());
    }
}
