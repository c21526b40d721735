//! On-line identification as the samples arrive: the incremental front end of the batch
//! identifier.
//!
//! Samples go into preallocated buffers (no allocation per sample). The causal trigger of
//! [`features::trigger_index`] is evaluated as they arrive; once the trigger has fired and
//! [`features::samples_needed`] samples are buffered, the features are complete, and
//! identifying the buffered samples gives exactly what the batch identifier gives on the whole
//! trace (the batch extractor reads no sample beyond that prefix), whatever the block size.
//!
//! After the decision the stream watches the rest of the impact (contact lost and regained, the
//! largest force) and, once the force has stayed at its baseline for 20 ms, reports the end of
//! the impact and re-arms for the next one.

use super::features::{self, FeatureConfig, TRIGGER_BASELINE};
use super::TraceInput;

/// What a pushed sample changed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Event {
    /// Nothing to report.
    None,
    /// The features are complete: identify [`StreamIdentifier::trace`] now. `sample_index` counts
    /// samples since the stream started.
    Ready {
        /// Index (since the stream started) of the sample that completed the features.
        sample_index: u64,
    },
    /// Contact was lost after the decision (force below 2% of the largest force so far; regained
    /// above 5%).
    ContactLost {
        /// Sample index.
        sample_index: u64,
    },
    /// Contact was regained.
    ContactRegained {
        /// Sample index.
        sample_index: u64,
    },
    /// The impact is over; the identifier has re-armed.
    ImpactEnded {
        /// Sample index.
        sample_index: u64,
        /// Largest force of the impact (N), offset removed.
        peak_force_n: f64,
        /// Its sample index.
        peak_index: u64,
    },
}

/// The incremental identifier's state.
pub struct StreamIdentifier {
    fs: f64,
    cfg: FeatureConfig,
    force: Vec<f64>,
    accel: Option<Vec<f64>>,
    capacity: usize,
    level: Option<f64>,
    baseline_mean: f64,
    trigger: Option<usize>,
    needed: usize,
    decided: bool,
    in_contact: bool,
    quiet: usize,
    peak: (f64, u64),
    /// Samples since the stream started.
    seen: u64,
    /// Stream index of `force[0]`.
    start: u64,
}

impl StreamIdentifier {
    /// A stream at `fs` Hz with the extractor options of the map it will be identified with;
    /// `with_accel` when a piston-acceleration channel comes along. The buffers hold
    /// `capacity_s` seconds (at least the features' needs).
    pub fn new(fs: f64, cfg: FeatureConfig, with_accel: bool, capacity_s: f64) -> StreamIdentifier {
        let need = features::samples_needed(0, fs, &cfg) + TRIGGER_BASELINE;
        let capacity = ((capacity_s * fs) as usize).max(2 * need);
        StreamIdentifier {
            fs,
            cfg,
            force: Vec::with_capacity(capacity),
            accel: with_accel.then(|| Vec::with_capacity(capacity)),
            capacity,
            level: None,
            baseline_mean: 0.0,
            trigger: None,
            needed: usize::MAX,
            decided: false,
            in_contact: true,
            quiet: 0,
            peak: (f64::NEG_INFINITY, 0),
            seen: 0,
            start: 0,
        }
    }

    /// Samples buffered for the current impact.
    pub fn buffered(&self) -> usize {
        self.force.len()
    }

    /// Stream index of the first buffered sample.
    pub fn buffer_start(&self) -> u64 {
        self.start
    }

    /// The buffered samples as a trace (allocates; call once per impact, on `Ready`).
    pub fn trace(&self, initial_gauge_pressure_pa: Option<f64>) -> TraceInput {
        TraceInput {
            sample_rate_hz: self.fs,
            force_n: self.force.clone(),
            piston_acceleration_m_s2: self.accel.clone(),
            initial_gauge_pressure_pa,
        }
    }

    fn rearm(&mut self) {
        self.start = self.seen;
        self.force.clear();
        if let Some(a) = self.accel.as_mut() {
            a.clear();
        }
        self.level = None;
        self.trigger = None;
        self.needed = usize::MAX;
        self.decided = false;
        self.in_contact = true;
        self.quiet = 0;
        self.peak = (f64::NEG_INFINITY, 0);
    }

    /// Pushes one sample (force, and acceleration when the stream has that channel).
    pub fn push(&mut self, force: f64, accel: f64) -> Event {
        let index = self.seen;
        self.seen += 1;
        if self.force.len() == self.capacity {
            if self.decided {
                // A never-ending impact: give up on it and start over.
                self.rearm();
            } else {
                // Idle baseline for longer than the buffer: keep its second half.
                let keep = self.capacity / 2;
                let from = self.force.len() - keep;
                self.force.copy_within(from.., 0);
                self.force.truncate(keep);
                if let Some(a) = self.accel.as_mut() {
                    a.copy_within(from.., 0);
                    a.truncate(keep);
                }
                self.start += from as u64;
                self.level = None;
            }
        }
        self.force.push(force);
        if let Some(a) = self.accel.as_mut() {
            a.push(accel);
        }
        let n = self.force.len();
        if self.trigger.is_none() {
            if self.level.is_none() && n >= TRIGGER_BASELINE {
                // Same rule as features::trigger_index, learnt once from the first samples.
                let head = &self.force[..TRIGGER_BASELINE];
                let mean = head.iter().sum::<f64>() / TRIGGER_BASELINE as f64;
                let var = head.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>()
                    / (TRIGGER_BASELINE - 1) as f64;
                self.baseline_mean = mean;
                self.level = Some(mean + 10.0 * var.sqrt() + 1e-9 * (1.0 + mean.abs()));
                // Samples already past the baseline may trigger at once.
                if let Some(i) = features::trigger_index(&self.force) {
                    self.trigger = Some(i);
                    self.needed = features::samples_needed(i, self.fs, &self.cfg);
                }
            } else if let Some(level) = self.level {
                if force > level {
                    self.trigger = Some(n - 1);
                    self.needed = features::samples_needed(n - 1, self.fs, &self.cfg);
                }
            }
        }
        if !self.decided {
            if n >= self.needed {
                self.decided = true;
                return Event::Ready {
                    sample_index: index,
                };
            }
            return Event::None;
        }
        // After the decision: stage events and the end of the impact.
        let f = force - self.baseline_mean;
        if f > self.peak.0 {
            self.peak = (f, index);
        }
        // Hysteresis, so that sensor noise around zero force is not a train of contacts: lost
        // below 2% of the largest force, regained above 5%.
        let scale = self.peak.0.max(0.0);
        let contact = if self.in_contact {
            f > 0.02 * scale
        } else {
            f > 0.05 * scale
        };
        let mut event = Event::None;
        if contact != self.in_contact {
            self.in_contact = contact;
            event = if contact {
                Event::ContactRegained {
                    sample_index: index,
                }
            } else {
                Event::ContactLost {
                    sample_index: index,
                }
            };
        }
        self.quiet = if contact { 0 } else { self.quiet + 1 };
        if self.quiet as f64 >= 0.02 * self.fs {
            let (peak_force_n, peak_index) = self.peak;
            self.rearm();
            return Event::ImpactEnded {
                sample_index: index,
                peak_force_n,
                peak_index,
            };
        }
        event
    }
}
