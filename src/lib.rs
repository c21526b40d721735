//! # impactometer
//!
//! Tells, within the first milliseconds of an impact on an instrumented pneumatic absorber,
//! what hit it (mass and velocity), following *On-line impact load identification* (the
//! "seed" paper, equation numbers cited throughout).
//!
//! # Layout
//!
//! - [`rig`]: the rig's parameters with the reference-rig defaults, the impact, validation.
//! - [`model`]: the right-hand side of Eqs. 1-11 (contact, friction, chambers, valve) and
//!   its event functions; [`model::gas`] holds the flow laws.
//! - [`solver`]: Dormand-Prince 5(4) with dense output and event location; a fixed-step
//!   RK4 reference.
//! - [`simulate`]: scenario in, sampled [`signal::Trace`] out.
//! - [`signal`]: traces, noise, resampling, pre-trigger; [`signal::analysis`] is the stage
//!   A/B analysis of Section 4.
//! - [`identify`]: the feature extractor, the response-map (Section 6) and peak-to-peak
//!   (Section 5) methods.
//! - [`maps`]: the response-map file format, building maps from simulations or labelled
//!   traces, loading them from bytes.
//! - [`study`]: parameter sweeps such as the ratio map of Figs. 4 and 7, and their plots.
//! - `main.rs`: the CLI, a thin adapter that parses flags, opens files and prints.
//!
//! Data flows one way: rig + impact -> `simulate` -> `Trace` -> `analysis` / studies, and
//! trace -> `identify::features` -> (`response_map` with a `maps::MapFile` | `peak_to_peak`)
//! -> `identify::Identification`.
//! Nothing in the library touches files, the network or the clock.

#[cfg(feature = "server")]
pub mod api;
pub mod cancel;
pub mod error;
pub mod identify;
pub mod ingest;
pub mod maps;
pub mod model;
pub mod rig;
pub mod service;
pub mod signal;
pub mod simulate;
pub mod solver;
pub mod strategy;
pub mod study;

pub use error::{InvalidField, SimError};
pub use rig::{Impact, Rig};
pub use signal::Trace;
pub use simulate::{simulate, Scenario, Simulation, ValveSpec};
