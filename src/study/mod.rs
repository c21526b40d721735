//! Parameter sweeps over the simulator and their figures.

pub mod decision;
pub mod decision_limit;
pub mod identification;
pub mod plot;
pub mod ratio_map;
pub mod sensitivity;
