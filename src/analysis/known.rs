//! What the lab knows: a light gate's contact velocity, a weighed mass, or both, combined with
//! the map-based identification's joint estimate.
//!
//! # The method
//!
//! Gaussian conditioning (a linear-Gaussian measurement update) on the identification's
//! joint estimate of (m, v0): mean mu and covariance S from its 1-sigma values and their
//! correlation. A known quantity z = H (m, v0) + e, e ~ N(0, R) (R from the lab's own
//! sigma; 0 for an exact value), updates them as
//!
//! ```text
//! y = z - H mu,   C = H S H^T + R,   K = S H^T C^-1
//! mu' = mu + K y,  S' = (I - K H) S
//! ```
//!
//! so a known velocity moves the mass by rho sigma_m / sigma_v x (v_known - v_hat) and shrinks
//! its sigma to sigma_m sqrt(1 - rho^2) (for an exact velocity). The gain is as large as the
//! identification's mass-velocity correlation: with |rho| small the known velocity tells
//! little about the mass. The innovation's chi-square y^T C^-1 y (1 or 2 degrees of freedom)
//! checks the stated impact against the trace: above the 99% quantile (6.63 for one known
//! quantity, 9.21 for two) the trace does not agree with what the lab says.
//!
//! Not done here: a 1-D re-fit on the response map with the known quantity held fixed (the
//! identification does not expose its objective for that yet), which would also use what the
//! linearisation misses.

use nalgebra::{Matrix2, Vector2};
use serde::{Deserialize, Serialize};

use super::impact::Estimate;
use crate::error::InvalidField;
use crate::identify::waveform_fit::{self, FitStart, Stated, WaveformFit};
use crate::identify::{Identification, TraceInput};
use crate::rig::Rig;

/// The identification's joint estimate of mass and velocity.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Joint {
    /// M1 (kg) and its 1-sigma.
    pub mass_kg: Estimate,
    /// V0 (m/s) and its 1-sigma.
    pub velocity_m_s: Estimate,
    /// Correlation of the two errors, in [-1, 1].
    pub correlation: f64,
}

impl Joint {
    /// The joint estimate an identification states.
    pub fn of(id: &Identification) -> Joint {
        Joint {
            mass_kg: Estimate {
                value: id.mass_kg,
                sigma: id.uncertainty.mass_kg,
            },
            velocity_m_s: Estimate {
                value: id.velocity_m_s,
                sigma: id.uncertainty.velocity_m_s,
            },
            correlation: id.uncertainty.mass_velocity_correlation,
        }
    }

    fn cov(&self) -> Matrix2<f64> {
        let (sm, sv) = (self.mass_kg.sigma, self.velocity_m_s.sigma);
        let c = self.correlation * sm * sv;
        Matrix2::new(sm * sm, c, c, sv * sv)
    }
}

/// What the lab states, each with its own 1-sigma (0: exact).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct Known {
    /// The mass, weighed (kg).
    pub mass_kg: Option<Estimate>,
    /// The contact velocity, from a light gate (m/s).
    pub velocity_m_s: Option<Estimate>,
}

/// Does the trace agree with what the lab states?
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Consistency {
    /// Innovation chi-square y^T C^-1 y.
    pub chi_square: f64,
    /// Its degrees of freedom (the number of known quantities).
    pub degrees_of_freedom: usize,
    /// chi_square below the 99% quantile.
    pub agrees: bool,
}

/// The identification conditioned on what is known.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Conditioned {
    /// The updated joint estimate.
    pub joint: Joint,
    /// The identification's own, for comparison.
    pub prior: Joint,
    /// The check of the stated values against the trace.
    pub consistency: Consistency,
    /// How `joint` was made: the force fitted sample by sample with the rig's model, the
    /// known quantities held or weighed (`identify::waveform_fit`); absent when that fit
    /// could not be made, `joint` then being the Gaussian update of `prior`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub waveform_fit: Option<WaveformFit>,
}

/// 99% quantiles of chi-square with 1 and 2 degrees of freedom.
const CHI2_99: [f64; 2] = [6.634_896_601_021_214, 9.210_340_371_976_184];

fn check(field: &str, e: &Estimate) -> Result<(), InvalidField> {
    if !(e.value.is_finite() && e.value > 0.0) {
        return Err(InvalidField::new(
            format!("{field}.value"),
            format!("got {}, accepted: a finite number > 0", e.value),
        ));
    }
    if !(e.sigma.is_finite() && e.sigma >= 0.0) {
        return Err(InvalidField::new(
            format!("{field}.sigma"),
            format!("got {}, accepted: a finite number >= 0", e.sigma),
        ));
    }
    Ok(())
}

/// Conditions `prior` on `known` (see the module docs). `None` when nothing is known.
pub fn condition(prior: &Joint, known: &Known) -> Result<Option<Conditioned>, InvalidField> {
    if let Some(m) = &known.mass_kg {
        check("known.mass_kg", m)?;
    }
    if let Some(v) = &known.velocity_m_s {
        check("known.velocity_m_s", v)?;
    }
    let s = prior.cov();
    let mu = Vector2::new(prior.mass_kg.value, prior.velocity_m_s.value);
    let (post_mu, post_s, chi2, dof) = match (known.mass_kg, known.velocity_m_s) {
        (None, None) => return Ok(None),
        (Some(k), None) | (None, Some(k)) => {
            // One scalar observation of component j.
            let j = usize::from(known.mass_kg.is_none());
            let c = s[(j, j)] + k.sigma * k.sigma;
            if c <= 0.0 {
                return Err(InvalidField::new(
                    "known",
                    "the identification states no uncertainty and the known value none either: nothing to weigh",
                ));
            }
            let y = k.value - mu[j];
            let gain = Vector2::new(s[(0, j)], s[(1, j)]) / c;
            let mu2 = mu + gain * y;
            let row = Vector2::new(s[(j, 0)], s[(j, 1)]);
            let s2 = s - gain * row.transpose();
            (mu2, s2, y * y / c, 1)
        }
        (Some(km), Some(kv)) => {
            let z = Vector2::new(km.value, kv.value);
            let r = Matrix2::new(km.sigma * km.sigma, 0.0, 0.0, kv.sigma * kv.sigma);
            let c = s + r;
            let Some(ci) = c.try_inverse() else {
                return Err(InvalidField::new(
                    "known",
                    "the identification's covariance and the known values' sigmas leave nothing to weigh (singular)",
                ));
            };
            let y = z - mu;
            let k = s * ci;
            let chi2 = (y.transpose() * ci * y)[(0, 0)];
            (mu + k * y, s - k * s, chi2, 2)
        }
    };
    let sm = post_s[(0, 0)].max(0.0).sqrt();
    let sv = post_s[(1, 1)].max(0.0).sqrt();
    let corr = if sm > 0.0 && sv > 0.0 {
        (post_s[(0, 1)] / (sm * sv)).clamp(-1.0, 1.0)
    } else {
        0.0
    };
    Ok(Some(Conditioned {
        joint: Joint {
            mass_kg: Estimate {
                value: post_mu[0],
                sigma: sm,
            },
            velocity_m_s: Estimate {
                value: post_mu[1],
                sigma: sv,
            },
            correlation: corr,
        },
        prior: *prior,
        consistency: Consistency {
            chi_square: chi2,
            degrees_of_freedom: dof,
            agrees: chi2 <= CHI2_99[dof - 1],
        },
        waveform_fit: None,
    }))
}

/// Refines a conditioned estimate by the waveform fit (`identify::waveform_fit`) of the
/// trace `input` with the model of `rig` (charged to the identification's pressure): the joint
/// becomes the fit's. Nothing changes when both quantities are known exactly (nothing left to
/// fit). The error says why the fit could not be made; `c` is then left as it is.
pub fn refine(
    c: &mut Conditioned,
    known: &Known,
    input: &TraceInput,
    (rig, chain): (&Rig, &crate::identify::chain::Chain),
    id: &Identification,
) -> Result<(), String> {
    let stated = |e: Option<Estimate>| {
        e.map(|e| Stated {
            value: e.value,
            sigma: e.sigma,
        })
    };
    let (km, kv) = (stated(known.mass_kg), stated(known.velocity_m_s));
    if km.is_some_and(|k| k.sigma == 0.0) && kv.is_some_and(|k| k.sigma == 0.0) {
        return Ok(());
    }
    let mut rig = *rig;
    rig.initial_gauge_pressure_pa = id.initial_gauge_pressure_pa;
    let start = FitStart {
        mass_kg: c.joint.mass_kg.value,
        velocity_m_s: c.joint.velocity_m_s.value,
        onset_s: id.onset_s,
        offset_n: id.features.offset_n,
        noise_rms_n: id.features.noise_rms_n,
        known_mass: km,
        known_velocity: kv,
        chain: chain.dynamics(),
    };
    let f = waveform_fit::fit(input, &rig, &start)?;
    c.joint = Joint {
        mass_kg: Estimate {
            value: f.mass_kg,
            sigma: f.mass_sigma_kg,
        },
        velocity_m_s: Estimate {
            value: f.velocity_m_s,
            sigma: f.velocity_sigma_m_s,
        },
        correlation: f.correlation,
    };
    c.waveform_fit = Some(f);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::identify::{identify, Options};
    use crate::maps::MapFile;
    use crate::rig::Rig;
    use crate::validation::{default_impacts, measure, Measurement};
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};

    const fn est(value: f64, sigma: f64) -> Estimate {
        Estimate { value, sigma }
    }

    #[test]
    fn an_exact_velocity_moves_the_mass_along_the_correlation() {
        let prior = Joint {
            mass_kg: est(30.0, 2.0),
            velocity_m_s: est(2.0, 0.1),
            correlation: -0.8,
        };
        let c = condition(
            &prior,
            &Known {
                velocity_m_s: Some(est(2.1, 0.0)),
                ..Known::default()
            },
        )
        .expect("valid")
        .expect("something known");
        // m' = m + rho sm / sv (v - v_hat) = 30 - 0.8 * 20 * 0.1 = 28.4; sm' = 2 sqrt(1 - 0.64).
        assert!((c.joint.mass_kg.value - 28.4).abs() < 1e-12);
        assert!((c.joint.mass_kg.sigma - 1.2).abs() < 1e-12);
        assert!((c.joint.velocity_m_s.value - 2.1).abs() < 1e-12);
        assert!(c.joint.velocity_m_s.sigma < 1e-9);
        assert!((c.consistency.chi_square - 1.0).abs() < 1e-12);
        assert!(c.consistency.agrees);
        // Both known exactly: the answer is what is known; far off: the check says so.
        let both = condition(
            &prior,
            &Known {
                mass_kg: Some(est(45.0, 0.1)),
                velocity_m_s: Some(est(2.0, 0.01)),
            },
        )
        .expect("valid")
        .expect("something known");
        // The information form, computed independently: (S^-1 + R^-1)^-1 (S^-1 mu + R^-1 z).
        let si = prior.cov().try_inverse().expect("invertible");
        let ri = Matrix2::new(1.0 / 0.01, 0.0, 0.0, 1.0 / 1e-4);
        let post = (si + ri).try_inverse().expect("invertible");
        let mu = post * (si * Vector2::new(30.0, 2.0) + ri * Vector2::new(45.0, 2.0));
        assert!(
            (both.joint.mass_kg.value - mu[0]).abs() < 1e-9,
            "{:?} vs {mu}",
            both.joint
        );
        assert!((both.joint.velocity_m_s.value - mu[1]).abs() < 1e-12);
        assert!((both.joint.mass_kg.sigma - post[(0, 0)].sqrt()).abs() < 1e-9);
        assert!(!both.consistency.agrees, "{:?}", both.consistency);
        assert!(condition(&prior, &Known::default())
            .expect("valid")
            .is_none());
        let bad = Known {
            mass_kg: Some(est(-3.0, 0.1)),
            ..Known::default()
        };
        assert_eq!(
            condition(&prior, &bad).unwrap_err().field,
            "known.mass_kg.value"
        );
    }

    /// The figures of a light gate's velocity (1-sigma `gate` relative) on `n` held-out
    /// impacts over the default map's range at 1% noise (impacts of `seed`), identified with
    /// the committed reference map: mean relative mass error of the identification, of the
    /// Gaussian update and of the waveform fit, the 2-sigma coverage of the three, and the
    /// share of impacts whose true velocity agrees with the trace, and the fit's simulations.
    fn light_gate_figures(n: usize, seed: u64, gate: f64) -> [f64; 8] {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/maps/reference.json");
        let bytes = std::fs::read(path).expect("the committed reference map");
        let map = MapFile::from_bytes(&bytes, "reference.json").expect("map");
        let rig = Rig::default();
        let meas = Measurement {
            seed,
            ..Measurement::default()
        };
        let mut rng = rand_pcg::Pcg64::seed_from_u64(seed ^ 24);
        let mut sums = [0.0; 8];
        let mut count = 0usize;
        for (k, imp) in default_impacts(n, seed).iter().enumerate() {
            let input = measure(&rig, imp, &meas, k).expect("simulation");
            let Ok(id) = identify(&input, &map, &Options::default()) else {
                continue;
            };
            let prior = Joint::of(&id);
            let sigma_gate = gate * imp.velocity_m_s;
            let z: f64 = StandardNormal.sample(&mut rng);
            let known = Known {
                velocity_m_s: Some(est(imp.velocity_m_s + sigma_gate * z, sigma_gate)),
                ..Known::default()
            };
            let mut c = condition(&prior, &known).expect("valid").expect("known");
            let gauss = c.joint;
            refine(&mut c, &known, &input, (&map.rig, &Default::default()), &id)
                .expect("the waveform fit");
            for (j, e) in [prior, gauss, c.joint].iter().enumerate() {
                let err = (e.mass_kg.value - imp.mass_kg).abs();
                sums[j] += err / imp.mass_kg;
                sums[3 + j] += f64::from(u8::from(err <= 2.0 * e.mass_kg.sigma));
            }
            sums[6] += f64::from(u8::from(c.consistency.agrees));
            sums[7] += c.waveform_fit.map_or(0.0, |f| f.simulations as f64);
            count += 1;
        }
        assert!(count * 10 >= n * 9, "only {count} of {n} identified");
        sums.map(|s| s / count as f64)
    }

    /// A light gate (0.3% sigma, and exact) on held-out impacts at 1% noise, three seeds (the
    /// first is the one the method was developed on, the others fresh): the waveform fit's
    /// mass error mean is at least 2x below the identification's; its 2-sigma coverage is
    /// 90-98% over all of them (the issue's target) and at least 85% for each seed (60
    /// impacts: one binomial sigma is 3 points); the true velocity agrees with the trace. The
    /// Gaussian update's figures are printed beside (about 1.05x: the map's features weigh
    /// the mass little once v is known).
    #[test]
    fn known_velocity_conditions_the_mass_on_held_out_impacts() {
        let mut covered = (0.0, 0);
        for (seed, gate) in [
            (20_261_217, 0.003),
            (4_712_026, 0.003),
            (4_712_026, 0.0),
            (88_172_635, 0.003),
        ] {
            let f = light_gate_figures(60, seed, gate);
            println!(
                "light gate {:.1}% on held-out impacts (seed {seed}): mass error mean {:.2}% (identification) -> {:.2}% (Gaussian update, x{:.2}) -> {:.2}% (waveform fit, x{:.2}); 2-sigma coverage {:.0}% / {:.0}% / {:.0}%; agrees {:.0}%; {:.0} simulations a fit",
                100.0 * gate,
                100.0 * f[0],
                100.0 * f[1],
                f[0] / f[1],
                100.0 * f[2],
                f[0] / f[2],
                100.0 * f[3],
                100.0 * f[4],
                100.0 * f[5],
                100.0 * f[6],
                f[7]
            );
            assert!(
                f[0] >= 2.0 * f[2],
                "seed {seed}: mass error {} vs {}",
                f[2],
                f[0]
            );
            assert!(
                (0.85..=0.99).contains(&f[5]),
                "seed {seed}: coverage {}",
                f[5]
            );
            covered = (covered.0 + f[5], covered.1 + 1);
            assert!(
                f[6] >= 0.9,
                "seed {seed}: the true velocity disagrees with the trace"
            );
        }
        let pooled = covered.0 / f64::from(covered.1);
        println!(
            "pooled 2-sigma coverage of the waveform fit: {:.1}%",
            100.0 * pooled
        );
        assert!((0.90..=0.98).contains(&pooled), "pooled coverage {pooled}");
    }
}
