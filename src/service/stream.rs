//! A live stream's identification at the door: samples in, messages out, decided under the
//! same policy as [`Service::identify`] (the same warnings, the same "map X fits" hint, the
//! same valve recommendation and record). The WebSocket (and any other live entrance) only
//! moves frames: it opens a [`StreamSession`] with [`Service::open_stream`], pushes the
//! decoded samples and sends what comes out, running each [`PendingDecision`] where its
//! identification work is allowed to run.

use std::sync::Arc;

use serde::{Deserialize, Serialize};

use super::{
    DefaultDecide, IdentifyOptions, IdentifyOutcome, IdentifyParams, Service, ServiceError,
};
use crate::error::InvalidField;
use crate::identify::anytime::{self, AnytimeOptions, Decide, Estimate, Run};
use crate::identify::features::FeatureSet;
use crate::identify::stream::{Event, StreamIdentifier};
use crate::identify::{self, HasReference, Identification, Method, TraceInput};
use crate::maps::MapFile;
use crate::record::{Door, Source, Tags};
use crate::strategy::Recommendation;

use super::valve::{valve_command, ValveCommand};

/// Idle baseline the stream buffer keeps before a trigger (s).
pub const STREAM_BASELINE_S: f64 = 0.1;

/// The first message of a stream.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct StreamStart {
    /// Sampling rate (Hz).
    pub sample_rate_hz: f64,
    /// `["force_n"]` or `["force_n", "piston_acceleration_m_s2"]` (`contact_force_n` is
    /// accepted for `force_n`).
    pub channels: Vec<String>,
    /// Initial gauge pressure (Pa).
    #[serde(default)]
    pub initial_gauge_pressure_pa: Option<f64>,
    /// Map id.
    #[serde(default)]
    pub map_id: Option<String>,
    /// Method.
    #[serde(default)]
    pub method: Option<Method>,
    /// Feature set.
    #[serde(default)]
    pub feature_set: Option<FeatureSet>,
    /// `anytime` (default with the response map's waveform features): `estimate` messages as
    /// the bins complete and the decision the moment the stopping rule holds; `window`: one
    /// decision when the feature window is complete.
    #[serde(default)]
    pub decide: Option<Decide>,
    /// Anytime: decide once the mass's 2-sigma relative uncertainty is at most this (0.04).
    #[serde(default)]
    pub mass_tolerance: Option<f64>,
    /// Anytime: ... and the velocity's at most this (0.005).
    #[serde(default)]
    pub velocity_tolerance: Option<f64>,
    /// Anytime: decide at the first estimate at or after this time after contact (s).
    #[serde(default)]
    pub deadline_s: Option<f64>,
    /// Anytime: what makes the estimates, `bins` (the default) or `waveform`.
    #[serde(default)]
    pub estimator: Option<crate::identify::anytime::Estimator>,
    /// The lab's test id, kept with every impact of this stream in the impact record.
    #[serde(default)]
    pub test_id: Option<String>,
    /// Names the stream in its valve commands' ids (at most 128 characters; default: the
    /// entrance's own, the request id of the WebSocket, the topic's stream id over MQTT).
    #[serde(default)]
    pub stream_id: Option<String>,
    /// Labels kept with every impact of this stream.
    #[serde(default)]
    pub labels: Option<Vec<String>>,
    /// The instrumented-impact analysis of the samples up to the decision (default false: the stream decides before the contact ends).
    #[serde(default)]
    pub analysis: Option<bool>,
    /// CFC filter (SAE J211-1 / ISO 6487) applied to the force before the analysis: `cfc60`, `cfc180`, `cfc600`, `cfc1000` (default none).
    #[serde(default)]
    pub analysis_cfc: Option<crate::analysis::cfc::Cfc>,
    /// The analysis's histories (time, force, velocity, deflection, energy) in the answer (default false).
    #[serde(default)]
    pub analysis_curves: Option<bool>,
    /// The striking mass as the lab knows it (kg, weighed): the answer conditions on it and checks the trace against it.
    #[serde(default)]
    pub known_mass_kg: Option<f64>,
    /// Its one-sigma uncertainty (kg; default 0: exact).
    #[serde(default)]
    pub known_mass_sigma_kg: Option<f64>,
    /// The contact velocity as the lab knows it (m/s, down positive; a light gate).
    #[serde(default)]
    pub known_velocity_m_s: Option<f64>,
    /// Its one-sigma uncertainty (m/s; default 0: exact).
    #[serde(default)]
    pub known_velocity_sigma_m_s: Option<f64>,
    /// The measurement chain (the identification body's `chain`: sensitivities, sensor,
    /// filters, converter, software filter, mains frequency).
    #[serde(default)]
    pub chain: Option<crate::identify::chain::Chain>,
}

impl StreamStart {
    /// The identification options of the start message, as every entrance has them.
    pub fn params(&self) -> IdentifyParams {
        IdentifyParams {
            map_id: self.map_id.clone(),
            method: self.method,
            feature_set: self.feature_set,
            initial_gauge_pressure_pa: self.initial_gauge_pressure_pa,
            decide: self.decide,
            mass_tolerance: self.mass_tolerance,
            velocity_tolerance: self.velocity_tolerance,
            deadline_s: self.deadline_s,
            estimator: self.estimator,
            test_id: self.test_id.clone(),
            labels: self.labels.clone(),
            record: None,
            analysis: self.analysis,
            analysis_cfc: self.analysis_cfc,
            analysis_curves: self.analysis_curves,
            known_mass_kg: self.known_mass_kg,
            known_mass_sigma_kg: self.known_mass_sigma_kg,
            known_velocity_m_s: self.known_velocity_m_s,
            known_velocity_sigma_m_s: self.known_velocity_sigma_m_s,
            chain: self.chain,
        }
    }
}

/// Who opened a stream, for the impact record.
#[derive(Debug, Clone, PartialEq)]
pub struct Origin {
    /// The entrance.
    pub door: Door,
    /// `GET /v1/stream`, an MQTT topic, ...
    pub route: String,
    /// Request or stream id.
    pub request_id: Option<String>,
    /// The client (header, user agent).
    pub client: Option<String>,
}

/// A message of the stream to its client (JSON with a `type` tag).
#[derive(Debug, Clone, Serialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum StreamMessage {
    /// The stream is open.
    Ready {
        /// The map identifying.
        map_id: String,
        /// Sampling rate (Hz).
        sample_rate_hz: f64,
        /// The channels, as the start message named them.
        channels: Vec<String>,
        /// Samples after the trigger the window decision needs.
        samples_to_decide_after_trigger: usize,
        /// `anytime` or `window`.
        decide: Decide,
        /// The anytime rule's settings.
        anytime: Option<AnytimeOptions>,
    },
    /// An anytime estimate (one per completed bin until the decision).
    Estimate {
        /// The stream's sample index at which it was made.
        sample_index: u64,
        /// The estimate.
        estimate: Estimate,
    },
    /// The decision.
    Identification {
        /// The stream's sample index at the decision.
        sample_index: u64,
        /// Time from the impact's onset to the decision (s).
        time_into_impact_s: f64,
        /// The identified impact.
        identification: Box<Identification>,
        /// The recommended valve strategy.
        valve_strategy: Option<Recommendation>,
        /// The identification conditioned on what the start message stated.
        #[serde(skip_serializing_if = "Option::is_none")]
        known: Option<Box<crate::analysis::known::Conditioned>>,
        /// The analysis of the samples up to the decision, when asked for.
        #[serde(skip_serializing_if = "Option::is_none")]
        analysis: Option<Box<crate::analysis::impact::ImpactAnalysis>>,
    },
    /// The decision as the command a valve controller acts on (right after the
    /// `identification` that made it).
    ValveCommand(Box<ValveCommand>),
    /// The impact could not be identified; the entrance renders the error as a problem.
    NotIdentified {
        /// The stream's sample index.
        sample_index: u64,
        /// Why.
        #[serde(skip)]
        error: ServiceError,
    },
    /// Contact lost (a rebound).
    ContactLost {
        /// Sample index.
        sample_index: u64,
        /// Time since the stream's first sample (s).
        time_s: f64,
    },
    /// Contact made again.
    ContactRegained {
        /// Sample index.
        sample_index: u64,
        /// Time since the stream's first sample (s).
        time_s: f64,
    },
    /// The impact is over; the stream re-arms for the next.
    ImpactEnded {
        /// Sample index.
        sample_index: u64,
        /// Peak contact force (N).
        peak_force_n: f64,
        /// When it peaked, since the stream's first sample (s).
        peak_time_s: f64,
    },
}

/// What a push asks the entrance to do, in order.
#[derive(Debug)]
pub enum Step {
    /// Send this message.
    Send(StreamMessage),
    /// Run this decision (identification work: on the identification budget), then send its
    /// message.
    Decide(PendingDecision),
}

/// A decision to make: the buffered trace and everything the door needs to identify and
/// record it.
#[derive(Debug)]
pub struct PendingDecision {
    map: Arc<MapFile>,
    how: Box<IdentifyOptions>,
    trace: TraceInput,
    source: Source,
    sample_index: u64,
    onset_index: u64,
    fs: f64,
    stream_id: String,
}

impl PendingDecision {
    /// The stream's sample index at which the decision was asked for.
    pub fn sample_index(&self) -> u64 {
        self.sample_index
    }

    /// The identification, under the door's policy ([`Service::identify_on`]).
    pub fn identify(&self, service: &Service) -> Result<IdentifyOutcome, ServiceError> {
        service.identify_on(&self.map, &self.trace, &self.how)
    }

    /// Records the outcome (`compute_time_us` as the entrance measured it) and makes the
    /// messages: the `identification` and its valve command (when the decision recommends a
    /// strategy), or `not_identified`.
    pub fn conclude(
        self,
        service: &Service,
        result: Result<IdentifyOutcome, ServiceError>,
        compute_time_us: f64,
    ) -> Vec<StreamMessage> {
        match result {
            Ok(out) => {
                let command = valve_command(
                    &self.stream_id,
                    self.onset_index,
                    self.sample_index,
                    self.fs,
                    &out.identification,
                    out.valve_strategy.as_ref(),
                );
                let onset = self.onset_index as f64 / self.fs + out.identification.onset_s;
                let message = StreamMessage::Identification {
                    sample_index: self.sample_index,
                    time_into_impact_s: self.sample_index as f64 / self.fs - onset,
                    identification: Box::new(out.identification.clone()),
                    valve_strategy: out.valve_strategy.clone(),
                    known: out.known.map(Box::new),
                    analysis: out.analysis.clone().map(Box::new),
                };
                service.record(self.source, &self.how, self.trace, &out, compute_time_us);
                let mut messages = vec![message];
                messages.extend(command.map(|c| StreamMessage::ValveCommand(Box::new(c))));
                messages
            }
            Err(error) => vec![StreamMessage::NotIdentified {
                sample_index: self.sample_index,
                error,
            }],
        }
    }
}

/// One open stream: the incremental identifier, the anytime run, the map and the tags.
pub struct StreamSession {
    map: Arc<MapFile>,
    how: IdentifyOptions,
    tags: Tags,
    origin: Origin,
    ident: StreamIdentifier,
    run: Option<Run>,
    /// The pressure the anytime estimates use (NaN without the anytime decision).
    pressure: f64,
    fs: f64,
    channels: usize,
    start: StreamStart,
    stream_id: String,
}

fn channel_count(names: &[String]) -> Result<usize, InvalidField> {
    let names: Vec<&str> = names
        .iter()
        .map(|s| match s.as_str() {
            "contact_force_n" => "force_n",
            s => s,
        })
        .collect();
    match names.as_slice() {
        ["force_n"] => Ok(1),
        ["force_n", "piston_acceleration_m_s2"] => Ok(2),
        _ => Err(InvalidField::new(
            "channels",
            "accepted [\"force_n\"] or [\"force_n\", \"piston_acceleration_m_s2\"] (contact_force_n for force_n)",
        )),
    }
}

/// The stream's id for its valve commands: the start message's, else the entrance's request
/// id, else the route.
fn stream_id_of(start: &StreamStart, origin: &Origin) -> Result<String, InvalidField> {
    match &start.stream_id {
        Some(id)
            if id.is_empty() || id.chars().count() > 128 || id.chars().any(char::is_control) =>
        {
            Err(InvalidField::new(
                "stream_id",
                "accepted 1 to 128 characters, no control characters",
            ))
        }
        Some(id) => Ok(id.clone()),
        None => Ok(origin
            .request_id
            .clone()
            .unwrap_or_else(|| origin.route.clone())),
    }
}

impl Service {
    /// Opens a stream: the start message validated (rate, channels, options, map) under the
    /// rules of every entrance; a live stream decides anytime by default where that applies.
    pub fn open_stream(
        &self,
        start: &StreamStart,
        origin: Origin,
    ) -> Result<StreamSession, ServiceError> {
        let (lo, _) = identify::TRACE_RATE_RANGE_HZ;
        let hi = self.limits().max_stream_sample_rate_hz;
        if !(start.sample_rate_hz.is_finite() && (lo..=hi).contains(&start.sample_rate_hz)) {
            return Err(
                InvalidField::new("sample_rate_hz", format!("accepted [{lo}, {hi}] Hz")).into(),
            );
        }
        let channels = channel_count(&start.channels)?;
        let stream_id = stream_id_of(start, &origin)?;
        let params = start.params();
        let map = self.map_for(params.map_id.as_deref(), &params.chain.unwrap_or_default())?;
        let resolved = self.resolve(&params, DefaultDecide::AnytimeWhereItApplies, Vec::new())?;
        let (how, tags) = (resolved.options, resolved.tags);
        let pressure = match &how.anytime {
            Some(_) => {
                anytime::pressure_of(start.initial_gauge_pressure_pa, &map.as_ref().reference())?.0
            }
            None => f64::NAN,
        };
        let cfg =
            identify::extraction_config(&map.features, how.options.method, how.options.feature_set);
        Ok(StreamSession {
            ident: StreamIdentifier::new(
                start.sample_rate_hz,
                cfg,
                channels == 2,
                STREAM_BASELINE_S,
            )
            .with_estimator(how.anytime.map(|a| a.estimator).unwrap_or_default()),
            run: how.anytime.map(Run::new),
            map,
            how,
            tags,
            origin,
            pressure,
            fs: start.sample_rate_hz,
            channels,
            start: start.clone(),
            stream_id,
        })
    }
}

impl StreamSession {
    /// Samples per frame element: 1 (force) or 2 (force, acceleration interleaved).
    pub fn channels(&self) -> usize {
        self.channels
    }

    /// The map identifying.
    pub fn map(&self) -> &Arc<MapFile> {
        &self.map
    }

    /// The first message to the client.
    pub fn ready(&self) -> StreamMessage {
        let cfg = identify::extraction_config(
            &self.map.features,
            self.how.options.method,
            self.how.options.feature_set,
        );
        StreamMessage::Ready {
            map_id: self.map.id.clone(),
            sample_rate_hz: self.fs,
            channels: self.start.channels.clone(),
            samples_to_decide_after_trigger: identify::features::samples_needed(0, self.fs, &cfg),
            decide: if self.how.anytime.is_some() {
                Decide::Anytime
            } else {
                Decide::Window
            },
            anytime: self.how.anytime,
        }
    }

    /// Pushes interleaved samples (f0, a0, f1, a1, ... or f0, f1, ...; a trailing partial
    /// sample is ignored) and appends what to do, in order, to `out`.
    pub fn push(&mut self, interleaved: &[f64], out: &mut Vec<Step>) {
        let ch = self.channels;
        for s in interleaved.chunks_exact(ch) {
            let event = self.ident.push(s[0], if ch == 2 { s[1] } else { 0.0 });
            if let Some(step) = self.on_event(event, out) {
                out.push(step);
            }
        }
    }

    /// The step an identifier event makes (estimates are appended to `out` as they come).
    fn on_event(&mut self, event: Event, out: &mut Vec<Step>) -> Option<Step> {
        let fs = self.fs;
        let event = match event {
            Event::Estimate { sample_index } => self.estimate(sample_index, out)?,
            e => e,
        };
        Some(match event {
            Event::None | Event::Estimate { .. } => return None,
            Event::Ready { sample_index } => Step::Decide(self.pending(sample_index)),
            Event::ContactLost { sample_index } => Step::Send(StreamMessage::ContactLost {
                sample_index,
                time_s: sample_index as f64 / fs,
            }),
            Event::ContactRegained { sample_index } => Step::Send(StreamMessage::ContactRegained {
                sample_index,
                time_s: sample_index as f64 / fs,
            }),
            Event::ImpactEnded {
                sample_index,
                peak_force_n,
                peak_index,
            } => {
                // The next impact decides afresh.
                self.run = self.how.anytime.map(Run::new);
                Step::Send(StreamMessage::ImpactEnded {
                    sample_index,
                    peak_force_n,
                    peak_time_s: peak_index as f64 / fs,
                })
            }
        })
    }

    /// The anytime run's estimates at a completed bin; the decision event when the stopping
    /// rule fires.
    fn estimate(&mut self, sample_index: u64, out: &mut Vec<Step>) -> Option<Event> {
        let run = self.run.as_mut()?;
        let reference = self.map.as_ref().reference();
        match run.advance(
            &reference,
            self.ident.force_buffer(),
            self.ident.accel_buffer(),
            self.fs,
            self.pressure,
        ) {
            Ok(new) => {
                out.extend(new.into_iter().map(|estimate| {
                    Step::Send(StreamMessage::Estimate {
                        sample_index,
                        estimate,
                    })
                }));
                run.decided()?;
                // The rule fired: decide now, as when the window completes.
                self.ident.decide_now();
                Some(Event::Ready { sample_index })
            }
            Err(e) => {
                self.ident.decide_now();
                self.run = None;
                out.push(Step::Send(StreamMessage::NotIdentified {
                    sample_index,
                    error: e.into(),
                }));
                None
            }
        }
    }

    fn pending(&self, sample_index: u64) -> PendingDecision {
        PendingDecision {
            map: self.map.clone(),
            how: Box::new(self.how.clone()),
            trace: self.ident.trace(self.start.initial_gauge_pressure_pa),
            source: Source {
                door: self.origin.door,
                route: self.origin.route.clone(),
                request_id: self.origin.request_id.clone(),
                client: self.origin.client.clone(),
                stream_sample_index: Some(sample_index),
                tags: self.tags.clone(),
            },
            sample_index,
            onset_index: self.ident.buffer_start(),
            fs: self.fs,
            stream_id: self.stream_id.clone(),
        }
    }
}
