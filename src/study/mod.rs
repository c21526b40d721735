//! Parameter sweeps over the simulator and their figures.

pub mod plot;
pub mod ratio_map;
