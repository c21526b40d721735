//! The batch identification: one whole trace in, one answer out, by the response map
//! (Section 6) or peak-to-peak (Section 5).

use nalgebra::Matrix2;

use super::features::{self, FeatureSet, Features};
use super::{
    assess_fit, assumed_pressure, energy_and_uncertainty, peak_to_peak, pressure_for,
    reduced_chi_square, response_map_solution, Boundary, Fit, HasReference, Identification,
    IdentifyError, Method, Options, PressureSource, Reference, TraceInput, NO_BASELINE,
};
use super::{chain, FIT_MODEL_FLOOR};
use crate::rig::drop_height_from_velocity;

/// Identifies the impact in `input` with the reference data of `map`.
pub fn identify<M: HasReference + ?Sized>(
    input: &TraceInput,
    map: &M,
    opts: &Options,
) -> Result<Identification, IdentifyError> {
    identify_with_noise(input, map, opts, None)
}

/// [`identify`] with the noise model of a declared chain ([`chain::condition`]): the
/// response map's waveform features are then weighted by their noise covariance under that
/// model (generalised least squares, [`chain::gls`]).
pub fn identify_with_noise<M: HasReference + ?Sized>(
    input: &TraceInput,
    map: &M,
    opts: &Options,
    noise: Option<&chain::FeatureNoise>,
) -> Result<Identification, IdentifyError> {
    let mut case = Case::new(input, map.reference(), opts)?;
    case.noise = noise;
    let mut warnings = Vec::new();
    if case.pressure_source == PressureSource::MapDefault {
        warnings.push(assumed_pressure(&case.map));
    }
    let feat = case.read_features(&mut warnings)?;
    match case.method {
        Method::ResponseMap => case.by_response_map(feat, warnings),
        _ => case.by_peak_to_peak(feat, warnings),
    }
}

/// One identification's question: the trace, the map, the options, the pressure assumed and
/// the method chosen for them.
struct Case<'a> {
    input: &'a TraceInput,
    map: Reference<'a>,
    opts: &'a Options,
    /// The pressure assumed (Pa) and where it comes from.
    pressure: f64,
    pressure_source: PressureSource,
    /// Whether the map's pressure range holds it.
    in_range: bool,
    /// The method: `Auto` resolved to the response map when the map covers the pressure, else
    /// to peak-to-peak when the acceleration is present.
    method: Method,
    /// The noise model of a declared chain.
    noise: Option<&'a chain::FeatureNoise>,
}

impl<'a> Case<'a> {
    /// Validates the trace and chooses the method; an error when `Auto` has none.
    fn new(
        input: &'a TraceInput,
        map: Reference<'a>,
        opts: &'a Options,
    ) -> Result<Case<'a>, IdentifyError> {
        input.validate()?;
        let (pressure, pressure_source, in_range) =
            pressure_for(input.initial_gauge_pressure_pa, &map);
        let rm = map.map;
        let method = match opts.method {
            Method::Auto if in_range => Method::ResponseMap,
            Method::Auto if input.piston_acceleration_m_s2.is_some() => Method::PeakToPeak,
            Method::Auto => {
                return Err(IdentifyError::NotApplicable(format!(
                    "initial_gauge_pressure_pa {pressure} is outside map '{}' ({} to {} Pa) and no piston_acceleration_m_s2 was sent for the peak-to-peak method",
                    map.id,
                    rm.pressure.min(),
                    rm.pressure.max()
                )))
            }
            m => m,
        };
        Ok(Case {
            input,
            map,
            opts,
            pressure,
            pressure_source,
            in_range,
            method,
            noise: None,
        })
    }

    /// The floor of the trigger's noise: a declared chain's, measured on the baseline read
    /// before contact (a filtered trace's slow wander is not the impact); 0 without one.
    fn trigger_floor(&self) -> f64 {
        self.noise.map_or(0.0, |n| n.trigger_floor)
    }

    /// The features the method reads (peak-to-peak and the `peaks` set with the second-peak
    /// window), warning of a missing baseline and of a second impact in the trace.
    fn read_features(&self, warnings: &mut Vec<String>) -> Result<Features, IdentifyError> {
        let (input, cfg) = (self.input, self.map.features);
        let fs = input.sample_rate_hz;
        let floor = self.trigger_floor();
        let force = &input.force_n;
        let mut feat = match self.method {
            Method::PeakToPeak => {
                features::extract_floored(force, fs, &peak_to_peak::extraction_config(cfg), floor)?
            }
            _ => features::extract_floored(force, fs, cfg, floor)?,
        };
        if self.method != Method::PeakToPeak && self.opts.feature_set == FeatureSet::Peaks {
            features::extend_second_peak_floored(force, fs, cfg, floor, &mut feat);
        }
        if feat.baseline_samples == 0 {
            warnings.push(NO_BASELINE.into());
        }
        let read = features::samples_read(force, fs, &features::second_peak_config(cfg), floor);
        if let Some(t) = features::second_impact_s(&input.force_n, fs, &feat, read) {
            warnings.push(format!(
                "a second impact starts {:.1} ms into the trace: the first one (onset {:.1} ms) is identified; send each impact on its own for both",
                t * 1e3,
                feat.onset_s * 1e3
            ));
        }
        Ok(feat)
    }

    /// Section 6: the response map's least-squares solution (Eq. 21) on the chosen feature
    /// set, its covariance, the fit and the map's boundary.
    fn by_response_map(
        &self,
        feat: Features,
        mut warnings: Vec<String>,
    ) -> Result<Identification, IdentifyError> {
        let (map, opts, pressure) = (&self.map, self.opts, self.pressure);
        let (rm, cfg) = (map.map, map.features);
        if !self.in_range {
            return Err(IdentifyError::NotApplicable(format!(
                "initial_gauge_pressure_pa {pressure} is outside map '{}' ({} to {} Pa)",
                map.id,
                rm.pressure.min(),
                rm.pressure.max()
            )));
        }
        let idx = opts.feature_set.indices(cfg);
        let measured: Vec<f64> = idx.iter().map(|&k| feat.values[k]).collect();
        if let Some(j) = measured.iter().position(|v| !v.is_finite()) {
            return Err(IdentifyError::NotApplicable(format!(
                "feature {} not found in the trace (for example no second peak); try feature_set waveform",
                cfg.names()[idx[j]]
            )));
        }
        let factor = map.uncertainty.map(|c| c.set_scale(opts.feature_set));
        let (mut sol, mut y, mut cov) = response_map_solution(
            rm,
            pressure,
            &idx,
            &measured,
            &feat,
            opts.feature_set.common_scale(),
            factor,
        )?;
        let whitened = self.whitened(
            &feat,
            &idx,
            &measured,
            (sol.mass_kg, sol.velocity_m_s),
            factor,
        );
        if let Some(w) = &whitened {
            (sol.mass_kg, sol.velocity_m_s, cov) = (w.mass_kg, w.velocity_m_s, w.covariance);
            y.clone_from(&w.features);
            let t =
                super::response_map::Target::new(&idx, &measured, opts.feature_set.common_scale());
            sol.residual = y
                .iter()
                .zip(&measured)
                .zip(&t.scale)
                .map(|((a, b), s)| ((b - a) / s).powi(2))
                .sum();
        }
        let y = &y;
        let (energy, unc) = energy_and_uncertainty(sol.mass_kg, sol.velocity_m_s, &cov);
        let rchi2 = if let Some(w) = &whitened {
            Some(w.reduced_chi_square)
        } else if opts.feature_set == FeatureSet::Waveform {
            Some(reduced_chi_square(&idx, &measured, y, &feat))
        } else {
            assess_fit(rm, cfg, pressure, &feat)
        };
        let fit = rchi2.map(Fit::of);
        let boundary = Boundary::on_map(rm, sol.mass_kg, sol.velocity_m_s, &mut warnings);
        let complete = feat
            .complete_s(opts.feature_set)
            .unwrap_or(feat.window_end_s);
        Ok(Identification {
            method: self.method,
            map_id: map.id.to_string(),
            mass_kg: sol.mass_kg,
            velocity_m_s: sol.velocity_m_s,
            drop_height_m: drop_height_from_velocity(sol.velocity_m_s),
            energy_j: energy,
            uncertainty: unc,
            residual: sol.residual,
            boundary,
            decision_time_s: complete - feat.onset_s,
            onset_s: feat.onset_s,
            initial_gauge_pressure_pa: pressure,
            pressure_source: self.pressure_source,
            feature_set: Some(opts.feature_set),
            features: feat,
            fit,
            warnings,
            decision: None,
            chain: None,
            budget: None,
        })
    }

    /// The generalised least-squares answer under the declared chain's noise model (the
    /// waveform features only), from the ordinary solve's point.
    fn whitened(
        &self,
        feat: &Features,
        idx: &[usize],
        measured: &[f64],
        start: (f64, f64),
        factor: Option<super::SigmaScale>,
    ) -> Option<chain::Gls> {
        let noise = self.noise?;
        if self.opts.feature_set != FeatureSet::Waveform {
            return None;
        }
        let (cfg, fs) = (self.map.features, self.input.sample_rate_hz);
        let blocks: Vec<(i64, i64)> = noise.blocks.iter().map(|b| b.0).collect();
        let z: Vec<f64> = noise.blocks.iter().map(|b| b.1 - feat.offset_n).collect();
        let c = chain::feature_covariance(feat, idx, cfg, fs, noise, &blocks)?;
        chain::gls(
            &chain::GlsInput {
                map: self.map.map,
                pressure: self.pressure,
                idx,
                measured,
                extra: &z,
                covariance: &c,
            },
            start,
            factor,
            FIT_MODEL_FLOOR,
        )
    }

    /// Section 5: the peak-to-peak answer (Eqs. 14-17), its uncertainty from the map's
    /// calibration, and the fit judged on the map's own features.
    fn by_peak_to_peak(
        &self,
        feat: Features,
        mut warnings: Vec<String>,
    ) -> Result<Identification, IdentifyError> {
        let (map, input, pressure) = (&self.map, self.input, self.pressure);
        let (rm, cfg, fs) = (map.map, map.features, input.sample_rate_hz);
        let accel = input.piston_acceleration_m_s2.as_deref().ok_or_else(|| {
            IdentifyError::NotApplicable(
                "the peak-to-peak method needs piston_acceleration_m_s2".into(),
            )
        })?;
        if map.peak_to_peak.impacts == 0 {
            warnings.push(format!(
                "map '{}' has no peak-to-peak calibration (it failed when the map was built: no labelled impact with a second contact phase): the elastic shifts of Eq. 17 (zero) are assumed",
                map.id
            ));
        }
        let r = peak_to_peak::identify_with(&input.force_n, accel, fs, &feat, map.peak_to_peak)?;
        let cov = peak_to_peak_covariance(map, &feat, r.mass_kg, r.velocity_m_s);
        let (energy, unc) = energy_and_uncertainty(r.mass_kg, r.velocity_m_s, &cov);
        let boundary = Boundary {
            mass_low: r.mass_kg < rm.mass.min(),
            mass_high: r.mass_kg > rm.mass.max(),
            velocity_low: r.velocity_m_s < rm.velocity.min(),
            velocity_high: r.velocity_m_s > rm.velocity.max(),
        };
        // The fit is judged on the map's own features (the peak-to-peak extraction reads a
        // longer window).
        let fit = if self.in_range {
            features::extract_floored(&input.force_n, fs, cfg, self.trigger_floor())
                .ok()
                .and_then(|f| assess_fit(rm, cfg, pressure, &f))
                .map(Fit::of)
        } else {
            None
        };
        let complete = r.t11_s
            + (feat.second_peak_confirmed_s.unwrap_or(r.t11_s)
                - feat.second_peak_s.unwrap_or(r.t11_s))
            .max(0.0);
        Ok(Identification {
            method: self.method,
            map_id: map.id.to_string(),
            mass_kg: r.mass_kg,
            velocity_m_s: r.velocity_m_s,
            drop_height_m: drop_height_from_velocity(r.velocity_m_s),
            energy_j: energy,
            uncertainty: unc,
            residual: 0.0,
            boundary,
            decision_time_s: complete - feat.onset_s,
            onset_s: feat.onset_s,
            initial_gauge_pressure_pa: pressure,
            pressure_source: self.pressure_source,
            feature_set: None,
            features: feat,
            fit,
            warnings,
            decision: None,
            chain: None,
            budget: None,
        })
    }
}

/// The covariance of a peak-to-peak answer (mass_kg, velocity_m_s): relative one-sigma from the
/// map's uncertainty calibration (a + b n, n the noise relative to the first peak), else from
/// the calibration's mean error on labelled impacts (the method's error is dominated by the
/// instants, not by white noise).
fn peak_to_peak_covariance(
    map: &Reference,
    feat: &Features,
    mass_kg: f64,
    velocity_m_s: f64,
) -> Matrix2<f64> {
    let rel = if map.peak_to_peak.mean_mass_error.is_finite() {
        map.peak_to_peak.mean_mass_error.max(0.005)
    } else {
        0.05
    };
    let (rel_m, rel_v, rho) = match map.uncertainty {
        Some(c) => {
            let n = feat.noise_rms_n / feat.values[features::F_FIRST_PEAK].abs().max(1e-9);
            let model = |[a, b]: [f64; 2]| a + b * n;
            (
                model(c.peak_to_peak[0]),
                model(c.peak_to_peak[1]),
                c.peak_to_peak_correlation,
            )
        }
        None => (rel, 0.005, 0.0),
    };
    let (sm, sv) = (rel_m * mass_kg, rel_v * velocity_m_s);
    Matrix2::new(sm * sm, rho * sm * sv, rho * sm * sv, sv * sv)
}
