//! Errors of the numerical core. Each says what was wrong, with which field, and what would
//! be accepted; adapters (CLI, HTTP) turn them into their own shapes.

use thiserror::Error;

/// A request or rig field that fails validation.
#[derive(Debug, Clone, PartialEq, Error)]
#[error("{field}: {message}")]
pub struct InvalidField {
    /// JSON path of the field, e.g. `contact.stiffness_n_m`.
    pub field: String,
    /// What was wrong and what is accepted.
    pub message: String,
}

impl InvalidField {
    /// A new validation error for `field`.
    pub fn new(field: impl Into<String>, message: impl Into<String>) -> Self {
        InvalidField {
            field: field.into(),
            message: message.into(),
        }
    }
}

/// Why a simulation could not produce a trace.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum SimError {
    /// The rig or the scenario failed validation.
    #[error(transparent)]
    Invalid(#[from] InvalidField),
    /// The integrator could not continue (step size underflow, step budget exhausted).
    #[error("integration failed at t = {t_s} s: {reason}")]
    Integration {
        /// Time reached.
        t_s: f64,
        /// What stopped it.
        reason: String,
    },
    /// Whoever asked for the work no longer wants it (timeout, closed connection, shutdown).
    #[error("cancelled at t = {t_s} s: the answer is no longer wanted (time limit, closed connection or shutdown)")]
    Cancelled {
        /// Time reached.
        t_s: f64,
    },
    /// The state left the physical domain (non-positive chamber volume or pressure).
    #[error("the state left the physical domain at t = {t_s} s: {reason}")]
    Unphysical {
        /// Time reached.
        t_s: f64,
        /// Which quantity.
        reason: String,
    },
}
