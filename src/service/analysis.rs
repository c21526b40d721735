//! What the door adds to an identification for the drop-tower user: the identification
//! conditioned on what the lab knows (a light gate's velocity, a weighed mass: the force fitted
//! with the rig's model, the known values held or weighed) and checked against it, and the instrumented-impact analysis of the force with the best mass and
//! velocity there are.

use crate::analysis::impact::{analyse, AnalysisInput, ImpactAnalysis};
use crate::analysis::known::{condition, refine, Conditioned, Joint, Known};
use crate::error::InvalidField;
use crate::identify::{Identification, TraceInput};
use crate::rig::Rig;

use super::AnalysisChoice;

/// The identification conditioned on `known` (`None` when nothing is known); a warning on
/// the identification when the trace does not agree with the stated impact.
pub(super) fn conditioned(
    identification: &mut Identification,
    known: &Known,
    input: &TraceInput,
    (rig, chain): (&Rig, &crate::identify::chain::Chain),
) -> Result<Option<Conditioned>, InvalidField> {
    let Some(mut c) = condition(&Joint::of(identification), known)? else {
        return Ok(None);
    };
    // The trace's force fitted with the rig's model, the known quantities held or weighed:
    // what the map's features cannot weigh once one quantity is known.
    if let Err(e) = refine(&mut c, known, input, (rig, chain), identification) {
        identification.warnings.push(format!(
            "the waveform fit with the stated values could not be made ({e}): the stated values condition the map's estimate by a Gaussian update"
        ));
    }
    if !c.consistency.agrees {
        identification.warnings.push(format!(
            "the trace does not agree with the stated impact (chi-square {:.1} on {} degree(s) of freedom, above the 99% quantile): check the stated {} and the rig; the valve recommendation and the analysis use the trace's own identification",
            c.consistency.chi_square,
            c.consistency.degrees_of_freedom,
            match (known.mass_kg.is_some(), known.velocity_m_s.is_some()) {
                (true, true) => "mass and velocity",
                (true, false) => "mass",
                _ => "velocity",
            }
        ));
    }
    Ok(Some(c))
}

/// The mass and velocity to act on: the conditioned ones when the trace agrees with what
/// the lab states, else the identification's own.
pub(super) fn best_joint(identification: &Identification, known: Option<&Conditioned>) -> Joint {
    match known {
        Some(c) if c.consistency.agrees => c.joint,
        _ => Joint::of(identification),
    }
}

/// The instrumented-impact analysis of `input`'s force from first contact (the
/// identification's onset) with `joint`; a warning instead when it cannot be made.
pub(super) fn analysis(
    input: &TraceInput,
    identification: &mut Identification,
    joint: &Joint,
    choice: &AnalysisChoice,
) -> Option<ImpactAnalysis> {
    let n = input.force_n.len();
    let onset = (identification.onset_s * input.sample_rate_hz).round();
    let contact_index = if onset.is_finite() && onset > 0.0 {
        (onset as usize).min(n.saturating_sub(1))
    } else {
        0
    };
    let made = analyse(&AnalysisInput {
        force_n: &input.force_n,
        sample_rate_hz: input.sample_rate_hz,
        contact_index,
        mass_kg: joint.mass_kg,
        velocity_m_s: joint.velocity_m_s,
        mass_velocity_correlation: joint.correlation,
        options: choice.options,
        curves: choice.curves,
    });
    match made {
        Ok(a) => Some(a),
        Err(e) => {
            identification
                .warnings
                .push(format!("no impact analysis: {}: {}", e.field, e.message));
            None
        }
    }
}
