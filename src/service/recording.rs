//! A recording (a long trace holding several impacts) identified impact by impact under the
//! policy of [`Service::identify`]: the split is the stream's ([`identify::recording`]), so
//! each impact gets the answer a live stream of the same samples would give it; a recording
//! holding one impact is identified whole, as a single-drop file is today.

use serde::Serialize;

use super::stream::STREAM_BASELINE_S;
use super::{IdentifyOptions, IdentifyOutcome, Service, ServiceError};
use crate::error::InvalidField;
use crate::identify::recording::{self, ImpactWindow, MAX_RECORDING_IMPACTS};
use crate::identify::{self, IdentifyError, TraceInput};
use crate::record::{Source, Tags, MAX_TEST_ID_CHARS};

/// One impact of a recording and its identification (or why it has none).
#[derive(Debug, Clone)]
pub struct RecordingImpact {
    /// Its place in the recording (0 for the first impact).
    pub index: usize,
    /// Its window and trigger, as sample indices into the recording.
    pub window: ImpactWindow,
    /// The recording's sampling rate (Hz).
    pub sample_rate_hz: f64,
    /// The identification of its window, or why it failed (the other impacts are still
    /// identified).
    pub result: Result<IdentifyOutcome, ServiceError>,
    /// Its window as a trace (what the record keeps).
    pub trace: TraceInput,
}

/// A [`RecordingImpact`] as the entrances print it (times in s from the recording's first
/// sample).
#[derive(Debug, Clone, Serialize)]
pub struct RecordingImpactView<'a, T: Serialize, E: Serialize> {
    /// Its place in the recording (0 for the first).
    pub index: usize,
    /// The impact's onset in the recording (s): the window's start plus the
    /// identification's onset; the trigger's time when it was not identified.
    pub onset_s: f64,
    /// The trigger's time (s).
    pub trigger_s: f64,
    /// The window identified, from its pre-trigger baseline (s).
    pub window_start_s: f64,
    /// ... to its end (s, exclusive).
    pub window_end_s: f64,
    /// When the features were complete, the instant a live stream decides (s).
    pub decided_s: f64,
    /// The identification, as a single identification answers.
    pub identification: Option<&'a T>,
    /// Why it was not identified.
    pub error: Option<E>,
}

impl RecordingImpact {
    /// The impact's onset in the recording (s): the window's start plus the
    /// identification's onset; the trigger's time when it was not identified.
    pub fn onset_s(&self) -> f64 {
        let fs = self.sample_rate_hz;
        match &self.result {
            Ok(out) => self.window.start as f64 / fs + out.identification.onset_s,
            Err(_) => self.window.trigger as f64 / fs,
        }
    }

    /// The impact as an entrance prints it, with `identification` (the answer, as that
    /// entrance renders it) or `error`.
    pub fn view<'a, T: Serialize, E: Serialize>(
        &self,
        identification: Option<&'a T>,
        error: Option<E>,
    ) -> RecordingImpactView<'a, T, E> {
        let fs = self.sample_rate_hz;
        RecordingImpactView {
            index: self.index,
            onset_s: self.onset_s(),
            trigger_s: self.window.trigger as f64 / fs,
            window_start_s: self.window.start as f64 / fs,
            window_end_s: self.window.end as f64 / fs,
            decided_s: self.window.decided as f64 / fs,
            identification,
            error,
        }
    }

    /// The test id the record keeps for this impact of a recording of `count` impacts: the
    /// recording's with `#N` appended (N from 1) when it holds more than one, the base
    /// shortened when both would exceed the record's 128 characters; none when the recording
    /// has none.
    pub fn test_id(&self, base: Option<&str>, count: usize) -> Option<String> {
        if count <= 1 {
            return base.map(str::to_string);
        }
        let suffix = format!("#{}", self.index + 1);
        base.map(|b| {
            let room = MAX_TEST_ID_CHARS.saturating_sub(suffix.chars().count());
            let b: String = b.chars().take(room).collect();
            format!("{b}{suffix}")
        })
    }
}

/// Why an impact was not identified, as the command line prints it.
#[derive(Debug, Clone, Serialize)]
pub struct ImpactError {
    /// What went wrong.
    pub detail: String,
    /// The field, when a field is at fault.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub field: Option<String>,
}

impl From<&ServiceError> for ImpactError {
    fn from(e: &ServiceError) -> ImpactError {
        ImpactError {
            detail: e.to_string(),
            field: match e {
                ServiceError::Invalid(f) | ServiceError::Identify(IdentifyError::Invalid(f)) => {
                    Some(f.field.clone())
                }
                _ => None,
            },
        }
    }
}

impl Service {
    /// The impacts of a recording, found as the stream finds them with the options' map and
    /// features; at most [`MAX_RECORDING_IMPACTS`]; none is an error ([`IdentifyError::NoImpact`]).
    pub fn split_recording(
        &self,
        input: &TraceInput,
        opts: &IdentifyOptions,
    ) -> Result<Vec<ImpactWindow>, ServiceError> {
        input.validate()?;
        let map = self.map_for(opts.map_id.as_deref(), &opts.chain)?;
        let cfg = identify::extraction_config(
            &map.features,
            opts.options.method,
            opts.options.feature_set,
        );
        let fs = input.sample_rate_hz;
        let windows = recording::split(
            &input.force_n,
            fs,
            &cfg,
            STREAM_BASELINE_S,
            MAX_RECORDING_IMPACTS,
        )
        .map_err(|e| {
            InvalidField::new(
                "recording",
                format!(
                    "more than {} impacts (the next triggers at {:.3} s): accepted at most {} per recording; split the file",
                    e.max,
                    e.at as f64 / fs,
                    e.max
                ),
            )
        })?;
        if windows.is_empty() {
            return Err(IdentifyError::NoImpact(format!(
                "the recording ({} samples, {:.3} s) holds no impact: the force never rises above its baseline by 10 of the baseline's standard deviations",
                input.force_n.len(),
                input.force_n.len() as f64 / fs
            ))
            .into());
        }
        Ok(windows)
    }

    /// Identifies each impact of a recording (see [`Service::split_recording`]) under the
    /// policy of [`Service::identify`], in order. One found impact: the whole recording is
    /// identified, exactly as a single identification. Stops with
    /// [`ServiceError::Cancelled`] when the caller's scope is cancelled between impacts.
    pub fn identify_recording(
        &self,
        input: &TraceInput,
        opts: &IdentifyOptions,
    ) -> Result<Vec<RecordingImpact>, ServiceError> {
        let mut windows = self.split_recording(input, opts)?;
        if let [w] = windows.as_mut_slice() {
            (w.start, w.end) = (0, input.force_n.len());
        }
        let map = self.map_for(opts.map_id.as_deref(), &opts.chain)?;
        let mut out = Vec::with_capacity(windows.len());
        for (index, window) in windows.into_iter().enumerate() {
            if crate::cancel::requested() {
                return Err(ServiceError::Cancelled(format!(
                    "the recording's identification was stopped after {index} impacts"
                )));
            }
            let trace = if out.is_empty() && window.start == 0 && window.end == input.force_n.len()
            {
                input.clone()
            } else {
                window.cut(input)
            };
            let result = self.identify_on(&map, &trace, opts);
            out.push(RecordingImpact {
                index,
                window,
                sample_rate_hz: input.sample_rate_hz,
                result,
                trace,
            });
        }
        Ok(out)
    }

    /// Hands each identified impact of a recording to the record, as [`Service::record`]
    /// does one: its window's trace, the test id with `#N` appended when there are
    /// several ([`RecordingImpact::test_id`]) and the sample at which its features were complete as
    /// the record's `stream_sample_index`. `compute_time_us` is the whole recording's, shared
    /// out evenly. Returns how many the record took.
    pub fn record_recording(
        &self,
        source: &Source,
        opts: &IdentifyOptions,
        impacts: Vec<RecordingImpact>,
        compute_time_us: f64,
    ) -> usize {
        let count = impacts.len();
        let n = count.max(1) as f64;
        let mut kept = 0;
        for imp in impacts {
            let Ok(out) = &imp.result else { continue };
            let src = Source {
                stream_sample_index: Some(imp.window.decided as u64),
                tags: Tags {
                    test_id: imp.test_id(source.tags.test_id.as_deref(), count),
                    labels: source.tags.labels.clone(),
                },
                ..source.clone()
            };
            if self.record(src, opts, imp.trace.clone(), out, compute_time_us / n) {
                kept += 1;
            }
        }
        kept
    }
}
