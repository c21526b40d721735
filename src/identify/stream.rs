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
    /// An anytime instant ([`super::anytime::instants`]) was reached before the window
    /// completed: advance an [`super::anytime::Run`] on [`StreamIdentifier::force_buffer`].
    Estimate {
        /// Index (since the stream started) of the sample that reached it.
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
    /// Samples after which an impact that never ends is given up (2 s).
    max_impact: u64,
    level: Option<f64>,
    /// Buffer index where the trigger's baseline starts (after any padding).
    base: usize,
    /// Next buffer index the trigger has not looked at.
    scanned: usize,
    /// The baseline's value when it is exactly flat.
    flat: Option<f64>,
    /// A rise after a flat baseline, waiting to be confirmed (see `advance_trigger`).
    pending: Option<usize>,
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
    /// The anytime instants of the current impact (buffered sample counts), and the next.
    instants: Vec<usize>,
    next_instant: usize,
    /// Whose instants the stream reports ([`super::anytime::instants_of`]).
    estimator: super::anytime::Estimator,
}

impl StreamIdentifier {
    /// A stream at `fs` Hz with the extractor options of the map it will be identified with;
    /// `with_accel` when a piston-acceleration channel comes along. The buffers hold
    /// `capacity_s` seconds (at least the features' needs).
    pub fn new(fs: f64, cfg: FeatureConfig, with_accel: bool, capacity_s: f64) -> StreamIdentifier {
        let need = features::samples_needed(0, fs, &cfg) + 2 * TRIGGER_BASELINE;
        let capacity = ((capacity_s * fs) as usize).max(2 * need);
        StreamIdentifier {
            fs,
            cfg,
            force: Vec::with_capacity(capacity),
            accel: with_accel.then(|| Vec::with_capacity(capacity)),
            capacity,
            max_impact: (2.0 * fs) as u64,
            level: None,
            base: 0,
            scanned: 0,
            flat: None,
            pending: None,
            baseline_mean: 0.0,
            trigger: None,
            needed: usize::MAX,
            decided: false,
            in_contact: true,
            quiet: 0,
            peak: (f64::NEG_INFINITY, 0),
            seen: 0,
            start: 0,
            instants: Vec::new(),
            next_instant: 0,
            estimator: super::anytime::Estimator::Bins,
        }
    }

    /// The buffered force samples of the current impact (from [`Self::buffer_start`]).
    pub fn force_buffer(&self) -> &[f64] {
        &self.force
    }

    /// The buffered acceleration samples, when the stream has that channel.
    pub fn accel_buffer(&self) -> Option<&[f64]> {
        self.accel.as_deref()
    }

    /// Reports the instants of `estimator`'s estimates (the bins' by default).
    pub fn with_estimator(mut self, estimator: super::anytime::Estimator) -> StreamIdentifier {
        self.estimator = estimator;
        self
    }

    /// Ends the current impact's identification now (an anytime decision came before the
    /// window completed): the stream watches the rest of the impact, as after `Ready`.
    pub fn decide_now(&mut self) {
        self.decided = true;
        self.peak = self.buffered_peak();
    }

    /// The largest buffered force since the trigger (offset removed) and its stream index:
    /// where the watch after the decision starts from, so that an impact whose contact is
    /// over before the decision still ends (and reports its peak).
    fn buffered_peak(&self) -> (f64, u64) {
        let from = self.trigger.unwrap_or(self.force.len());
        self.force
            .iter()
            .enumerate()
            .skip(from)
            .fold((f64::NEG_INFINITY, 0), |best, (i, &v)| {
                let f = v - self.baseline_mean;
                if f > best.0 {
                    (f, self.start + i as u64)
                } else {
                    best
                }
            })
    }

    /// Samples buffered for the current impact.
    pub fn buffered(&self) -> usize {
        self.force.len()
    }

    /// Stream index of the first buffered sample.
    pub fn buffer_start(&self) -> u64 {
        self.start
    }

    /// Stream index of the current impact's trigger, once it has fired (until the stream
    /// re-arms).
    pub fn trigger_at(&self) -> Option<u64> {
        self.trigger.map(|t| self.start + t as u64)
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
        self.base = 0;
        self.scanned = 0;
        self.flat = None;
        self.pending = None;
        self.trigger = None;
        self.needed = usize::MAX;
        self.instants.clear();
        self.next_instant = 0;
        self.decided = false;
        self.in_contact = true;
        self.quiet = 0;
        self.peak = (f64::NEG_INFINITY, 0);
    }

    /// Runs [`features::trigger_index`]'s rule over the samples not yet looked at, step by step:
    /// learn the baseline, wait for a rise above its level, and, after an exactly flat
    /// baseline, watch the next [`TRIGGER_BASELINE`] samples for a dip below it (padding
    /// followed by noise: the baseline restarts where the padding ends).
    fn advance_trigger(&mut self) {
        let n = self.force.len();
        loop {
            let Some(level) = self.level else {
                if n < self.base + TRIGGER_BASELINE {
                    return;
                }
                let head = &self.force[self.base..self.base + TRIGGER_BASELINE];
                let (mean, level) = features::trigger_level(head);
                let c = head[0];
                self.baseline_mean = mean;
                self.level = Some(level);
                self.flat = head.iter().all(|&v| v == c).then_some(c);
                self.scanned = self.base + TRIGGER_BASELINE;
                continue;
            };
            if self.scanned >= n {
                return;
            }
            let j = self.scanned;
            let v = self.force[j];
            self.scanned += 1;
            match (self.pending, self.flat) {
                (None, _) if v > level => {
                    if self.flat.is_none() {
                        return self.fire(j);
                    }
                    self.pending = Some(j);
                }
                (Some(i), Some(c)) => {
                    if v < c {
                        self.base = features::padding_end(&self.force, self.base, c);
                        self.level = None;
                        self.pending = None;
                    } else if j >= i + TRIGGER_BASELINE {
                        return self.fire(i);
                    }
                }
                _ => {}
            }
        }
    }

    fn fire(&mut self, i: usize) {
        self.trigger = Some(i);
        self.needed = features::samples_needed(i, self.fs, &self.cfg);
        self.instants = super::anytime::instants_of(self.estimator, i, self.fs, &self.cfg);
        // The last instant is the window's end: `Ready`.
        self.instants.pop();
        self.next_instant = 0;
    }

    /// Pushes one sample (force, and acceleration when the stream has that channel).
    pub fn push(&mut self, force: f64, accel: f64) -> Event {
        let index = self.seen;
        self.seen += 1;
        if self.decided && index - self.start > self.max_impact {
            // A never-ending impact: give up on it and start over.
            self.rearm();
        }
        if !self.decided && self.force.len() == self.capacity {
            {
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
                if let Some(t) = self.trigger {
                    // Triggered but not yet decided: the kept half still holds the trigger
                    // (capacity >= 2 x what a decision needs).
                    self.trigger = Some(t.saturating_sub(from));
                    self.needed = self.needed.saturating_sub(from);
                    for n in self.instants.iter_mut() {
                        *n = n.saturating_sub(from);
                    }
                } else {
                    self.level = None;
                    self.base = 0;
                    self.scanned = 0;
                    self.flat = None;
                    self.pending = None;
                }
            }
        }
        // After the decision the samples are only watched, not kept.
        if !self.decided {
            self.force.push(force);
            if let Some(a) = self.accel.as_mut() {
                a.push(accel);
            }
        }
        let n = self.force.len();
        if self.trigger.is_none() {
            self.advance_trigger();
        }
        if !self.decided {
            if n >= self.needed {
                self.decided = true;
                self.peak = self.buffered_peak();
                return Event::Ready {
                    sample_index: index,
                };
            }
            if self.next_instant < self.instants.len() && n >= self.instants[self.next_instant] {
                // Every instant this sample reached (several when the trigger was confirmed
                // late): one event; the run catches up on all of them.
                while self.next_instant < self.instants.len()
                    && n >= self.instants[self.next_instant]
                {
                    self.next_instant += 1;
                }
                return Event::Estimate {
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
