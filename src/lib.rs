//! # impactometer
//!
//! Tells, within the first milliseconds of an impact on an instrumented pneumatic absorber,
//! what hit it (mass and velocity), following *On-line impact load identification* (the
//! "seed" paper, equation numbers cited throughout).
//!
//! # Layout
//!
//! The numerics (pure: no files, no network, no clock):
//!
//! - [`rig`]: the rig's parameters with the reference-rig defaults (`docs/rig.md`), the
//!   impact, validation.
//! - [`model`]: the right-hand side of Eqs. 1-11 (contact, friction, chambers, valve) and
//!   its event functions; [`model::gas`] holds the flow laws.
//! - [`solver`]: Dormand-Prince 5(4) with dense output and event location; a fixed-step
//!   RK4 reference. It stops when the current [`cancel`] scope is cancelled.
//! - [`simulate`]: scenario in, sampled [`signal::Trace`] out.
//! - [`signal`]: traces, noise, resampling, pre-trigger; [`signal::analysis`] is the stage
//!   A/B analysis of Section 4.
//! - [`identify`]: the feature extractor, the response-map (Section 6) and peak-to-peak
//!   (Section 5) methods, the anytime decision ([`identify::anytime`]: an estimate per
//!   completed bin and a stopping rule), the incremental stream identifier; it reads a map
//!   through [`identify::Reference`] and does not depend on [`maps`].
//! - [`maps`]: the response-map file format, building maps from simulations or labelled
//!   traces, loading them from bytes.
//! - [`strategy`]: the valve strategies of Section 7 and the strategy map.
//! - [`ingest`]: trace formats from lab software (CSV, UFF 58/58b) and the stream's sample
//!   blocks, read from bytes.
//! - [`study`]: parameter sweeps (Figs. 4, 7, 12-16) and their plots.
//! - [`validation`]: held-out simulated impacts recorded as a DAQ would (studies, tests, the
//!   uncertainty calibration of a map build).
//! - [`calibrate`]: model updating: the rig parameters that reproduce labelled drops
//!   (Levenberg-Marquardt over simulations), with uncertainties and a verdict per parameter.
//! - [`cancel`]: cooperative cancellation of long work.
//! - [`store`]: atomic file writes, for the adapters (the numerics never touch files).
//!
//! The door and the entrances:
//!
//! - [`service`]: the library's one door. It holds the loaded maps, the strategy map and the
//!   limits, and offers identify (with the valve recommendation, one policy), simulate,
//!   strategy and map builds. Every entrance calls it, so every entrance gives the same answer.
//! - `api` (cargo feature `server`, on by default): the HTTP and WebSocket service, a thin
//!   adapter over [`service`] (axum, tokio); it is the only module that touches the network.
//! - `src/cli/` (the binary): the command line, a thin adapter that parses flags, opens files,
//!   calls [`service`] or the numerics and prints.
//!
//! Data flows one way: rig + impact -> `simulate` -> `Trace` -> `analysis` / studies, and
//! bytes -> `ingest` -> `TraceInput` -> `identify::features` -> (`response_map` |
//! `peak_to_peak`) -> `identify::Identification` -> [`service`] (+ the strategy map's
//! recommendation) -> the entrance that asked. Labelled drops -> [`calibrate`] (simulations
//! against the measured traces) -> a fitted rig -> `maps` and the strategy map of that rig.

pub mod analysis;
#[cfg(feature = "server")]
pub mod api;
pub mod calibrate;
pub mod cancel;
pub mod error;
pub mod identify;
pub mod ingest;
pub mod maps;
pub mod model;
pub mod priority;
pub mod record;
pub mod rig;
pub mod service;
pub mod signal;
pub mod simulate;
pub mod solver;
pub mod store;
pub mod strategy;
pub mod study;
pub mod validation;

pub use error::{InvalidField, SimError};
pub use rig::{Impact, Rig};
pub use signal::Trace;
pub use simulate::{simulate, Scenario, Simulation, ValveSpec};
