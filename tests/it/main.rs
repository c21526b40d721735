//! The integration tests, as one binary (one module per area): one link of the crate instead
//! of one per file. `cargo test --test it AREA` runs one area, e.g. `cargo test --test it doors`.

mod common;

mod accuracy;
#[cfg(feature = "server")]
mod analysis_door;
mod anytime;
#[cfg(feature = "server")]
mod api;
#[cfg(feature = "server")]
mod asyncapi;
#[cfg(feature = "server")]
mod budgets;
mod calibrate_cli;
mod calibration;
mod calibration_api;
mod chain;
mod chain_calibration;
mod cli;
mod clipping;
mod coverage;
#[cfg(feature = "server")]
mod deploy;
#[cfg(feature = "server")]
mod doors;
mod edges;
mod fit_guard;
#[cfg(feature = "server")]
mod hostile;
mod hum;
mod identification;
#[cfg(feature = "server")]
mod inbox;
mod ingest;
#[cfg(feature = "server")]
mod maps_dir;
#[cfg(feature = "server")]
mod mqtt;
mod parsers_props;
mod physics;
#[cfg(feature = "server")]
mod record;
#[cfg(feature = "server")]
mod record_crash;
#[cfg(feature = "server")]
mod recording;
mod shards;
mod strategy;
mod stream;
mod uncertainty_budget;
mod units;
#[cfg(feature = "server")]
mod valve;
