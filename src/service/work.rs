//! Simulations, strategies, map builds and calibrations at the door: the caps checked first,

#[allow(unused_imports)]
use super::*;

impl Service {
    /// Checks a scenario against this service's caps first (so the message quotes them), then
    /// against the library's own rules.
    pub fn check_scenario(&self, s: &Scenario) -> Result<(), InvalidField> {
        let l = &self.limits;
        if s.duration_s.is_finite() && s.duration_s > l.max_simulation_duration_s {
            return Err(InvalidField::new(
                "duration_s",
                format!(
                    "got {}, accepted: at most {} s here",
                    s.duration_s, l.max_simulation_duration_s
                ),
            ));
        }
        if let Some(n) = s.sample_count() {
            if n > l.max_simulation_samples {
                return Err(InvalidField::new(
                    "sample_rate_hz",
                    format!(
                        "(duration_s + pretrigger_s) * sample_rate_hz gives {n} samples, accepted: at most {} here",
                        l.max_simulation_samples
                    ),
                ));
            }
        }
        s.validate().map(|_| ())
    }

    /// Simulates a scenario within the caps.
    pub fn simulate(&self, s: &Scenario) -> Result<Simulation, ServiceError> {
        self.check_scenario(s)?;
        Ok(simulate::simulate(s)?)
    }

    /// The reference rig's strategy map, or what to send instead when there is none.
    fn loaded_strategy_map(&self) -> Result<Arc<StrategyMap>, InvalidField> {
        self.strategy_map().ok_or_else(|| {
            InvalidField::new(
                "simulate",
                "no strategy map of the reference rig is loaded: send simulate: true",
            )
        })
    }

    /// The impact, rig and options of a strategy request, validated.
    pub fn check_strategy(
        &self,
        req: &StrategyRequest,
    ) -> Result<(Rig, f64, f64, StrategyOptions), ServiceError> {
        let (m, v) = Impact {
            mass_kg: req.mass_kg,
            velocity_m_s: req.velocity_m_s,
            drop_height_m: req.drop_height_m,
        }
        .resolve()?;
        let mut rig = Rig::default();
        if let Some(p) = req.initial_gauge_pressure_pa {
            rig.initial_gauge_pressure_pa = p;
        }
        rig.validate()
            .map_err(|e| InvalidField::new(format!("rig.{}", e.field), e.message))?;
        if !req.simulate {
            let sm = self.loaded_strategy_map()?;
            if req.options.is_some_and(|o| o != sm.options) {
                return Err(InvalidField::new("options", "the strategy map was made with other options: send simulate: true to optimise with these").into());
            }
            return Ok((rig, m, v, sm.options));
        }
        let opts = req.options.unwrap_or_default();
        opts.validate(&rig)?;
        Ok((rig, m, v, opts))
    }

    /// A valve strategy: interpolated from the strategy map, or optimised by direct simulation
    /// with the three force histories (`simulate: true`, Fig. 17b).
    pub fn strategy(&self, req: &StrategyRequest) -> Result<StrategyResponse, ServiceError> {
        let (rig, m, v, opts) = self.check_strategy(req)?;
        if !req.simulate {
            let sm = self.loaded_strategy_map()?;
            return Ok(StrategyResponse {
                recommendation: sm.recommend(rig.initial_gauge_pressure_pa, m, v),
                histories: None,
            });
        }
        let rec = strategy::optimize(&rig, m, v, &opts)?;
        let [c, k, r] = strategy::histories(&rig, m, v, &rec, &opts)?;
        Ok(StrategyResponse {
            recommendation: rec,
            histories: Some(Histories {
                sample_rate_hz: c.sample_rate_hz,
                closed_contact_force_n: c.contact_force_n,
                constant_opening_contact_force_n: k.contact_force_n,
                real_time_contact_force_n: r.contact_force_n,
            }),
        })
    }

    /// Checks a map-build request against the caps before any work: id, rig, room for the map,
    /// scenario count, settings, and the memory the build will need.
    pub fn check_build(&self, req: &BuildMapRequest) -> Result<(), ServiceError> {
        let l = &self.limits;
        if !valid_map_id(&req.id) {
            return Err(InvalidField::new(
                "id",
                "accepted: 1 to 64 characters of a-z, 0-9, '-', '_'",
            )
            .into());
        }
        req.rig
            .validate()
            .map_err(|e| InvalidField::new(format!("rig.{}", e.field), e.message))?;
        {
            let maps = self.maps.read().unwrap_or_else(|p| p.into_inner());
            if maps.contains_key(&req.id) {
                return Err(ServiceError::Conflict(format!(
                    "a map {:?} is already loaded",
                    req.id
                )));
            }
            if maps.len() >= l.max_maps {
                return Err(ServiceError::Conflict(format!(
                    "the server holds its maximum of {} maps",
                    l.max_maps
                )));
            }
        }
        if let MapSource::Simulation { settings } = &req.source {
            let n = settings.scenarios();
            if n > l.max_map_scenarios {
                return Err(InvalidField::new(
                    "source.settings",
                    format!(
                        "{n} scenarios, accepted: at most {} here",
                        l.max_map_scenarios
                    ),
                )
                .into());
            }
            if !(settings.duration_s.is_finite()
                && settings.duration_s > 0.0
                && settings.duration_s <= l.max_simulation_duration_s)
            {
                return Err(InvalidField::new(
                    "source.settings.duration_s",
                    format!("accepted: (0, {}] s", l.max_simulation_duration_s),
                )
                .into());
            }
            let (lo, hi) = l.map_sample_rate_hz;
            if !(settings.sample_rate_hz.is_finite()
                && (lo..=hi).contains(&settings.sample_rate_hz))
            {
                return Err(InvalidField::new(
                    "source.settings.sample_rate_hz",
                    format!("accepted: [{lo}, {hi}] Hz"),
                )
                .into());
            }
            let (lo, hi) = l.map_pretrigger_s;
            if !(settings.pretrigger_s.is_finite() && (lo..=hi).contains(&settings.pretrigger_s)) {
                return Err(InvalidField::new(
                    "source.settings.pretrigger_s",
                    format!("accepted: [{lo}, {hi}] s"),
                )
                .into());
            }
            settings.tolerances.validate()?;
            let need =
                settings.memory_budget_bytes(l.build_threads, FeatureConfig::default().len());
            if need > l.max_build_memory_bytes {
                return Err(InvalidField::new(
                    "source.settings",
                    format!(
                        "the build would need about {} MiB, accepted: at most {} MiB here (fewer scenarios or a lower sample_rate_hz)",
                        need >> 20,
                        l.max_build_memory_bytes >> 20
                    ),
                )
                .into());
            }
        }
        Ok(())
    }

    /// Builds a map (checked with [`Service::check_build`]); it is not loaded: see
    /// [`Service::insert_map`].
    pub fn build_map(&self, req: BuildMapRequest) -> Result<MapFile, ServiceError> {
        self.check_build(&req)?;
        let cfg = FeatureConfig::default();
        let BuildMapRequest {
            id,
            description,
            rig,
            source,
        } = req;
        match source {
            MapSource::Simulation { settings } => {
                maps::build_from_simulation(&id, &description, &rig, &cfg, &settings, || {})
            }
            MapSource::Measurements { traces } => {
                maps::build_from_measurements(&id, &description, &rig, &cfg, &traces)
            }
        }
        .map_err(|e| ServiceError::build(e.0))
    }

    /// Checks a calibration request against the caps before any work: the drops, their
    /// compared samples, the id of the maps to build.
    pub fn check_calibration(
        &self,
        req: &CalibrationRequest,
        build_maps: Option<&str>,
    ) -> Result<(), ServiceError> {
        let l = &self.limits;
        if req.drops.len() < 2 || req.drops.len() > l.max_calibration_drops {
            return Err(InvalidField::new(
                "drops",
                format!(
                    "got {} drops, accepted: 2 to {} here",
                    req.drops.len(),
                    l.max_calibration_drops
                ),
            )
            .into());
        }
        // Each drop compares about (5 ms of baseline + window_s) of its samples.
        let samples: f64 = req
            .drops
            .iter()
            .map(|d| (req.window_s + 0.005) * d.trace.sample_rate_hz)
            .sum();
        if samples.is_finite() && samples > l.max_calibration_samples as f64 {
            return Err(InvalidField::new(
                "window_s",
                format!(
                    "(window_s + 5 ms) x sample_rate_hz over the drops gives {samples:.0} samples, accepted: at most {} here (fewer drops, a shorter window or a lower rate)",
                    l.max_calibration_samples
                ),
            )
            .into());
        }
        let need = (samples.max(0.0) as u64).saturating_mul(super::CALIBRATION_BYTES_PER_SAMPLE);
        if need > l.max_calibration_memory_bytes {
            return Err(InvalidField::new(
                "drops",
                format!(
                    "this calibration would hold about {} MiB ({samples:.0} compared samples), more than the {} MiB allowed here: fewer drops, a shorter window_s or a lower rate, or run `impactometer calibrate` on the lab's machine",
                    need >> 20,
                    l.max_calibration_memory_bytes >> 20
                ),
            )
            .into());
        }
        if let Some(id) = build_maps {
            if !valid_map_id(id) {
                return Err(InvalidField::new(
                    "build_maps",
                    "accepted: 1 to 64 characters of a-z, 0-9, '-', '_'",
                )
                .into());
            }
            let maps = self.maps.read().unwrap_or_else(|p| p.into_inner());
            if maps.contains_key(id) {
                return Err(ServiceError::Conflict(format!(
                    "a map {id:?} is already loaded: choose another build_maps id"
                )));
            }
            if maps.len() >= l.max_maps {
                return Err(ServiceError::Conflict(format!(
                    "the server holds its maximum of {} maps",
                    l.max_maps
                )));
            }
        }
        Ok(())
    }

    /// Fits the rig to labelled drops ([`crate::calibrate`]); with `build_maps`, then builds
    /// the fitted rig's response map (the reference map's grid, by simulation) and its
    /// strategy map (the reference strategy grid), both under that id. Neither is loaded:
    /// see [`Service::insert_map`] and [`Service::upsert_strategy_map`].
    pub fn calibrate(
        &self,
        req: &CalibrationRequest,
        build_maps: Option<&str>,
    ) -> Result<(CalibrationReport, Option<(MapFile, StrategyMap)>), ServiceError> {
        self.check_calibration(req, build_maps)?;
        let report = crate::calibrate::calibrate(req).map_err(|e| match e {
            CalibrateError::Invalid(f) => ServiceError::Invalid(f),
            CalibrateError::Simulation(s) => ServiceError::Simulation(s),
        })?;
        let Some(id) = build_maps else {
            return Ok((report, None));
        };
        let rig = report.rig;
        // The maps are built for the fitted chain's dynamics (its gains are divided out at
        // identification: a lab then declares the fitted chain).
        let dynamics = report.chain.dynamics();
        let spec = SimulationSpec {
            chain: (!dynamics.is_ideal()).then(|| Box::new(dynamics)),
            ..SimulationSpec::reference(&rig)
        };
        let need =
            spec.memory_budget_bytes(self.limits.build_threads, FeatureConfig::default().len());
        if need > self.limits.max_build_memory_bytes {
            return Err(ServiceError::Build(format!(
                "the maps of the fitted rig would need about {} MiB, more than the {} MiB allowed here: build them with `impactometer map build --rig` and `strategy-map build --rig`",
                need >> 20,
                self.limits.max_build_memory_bytes >> 20
            )));
        }
        let description = format!(
            "built by simulation of a rig calibrated on {} labelled drops (reduced chi-square {:.3})",
            report.drops.len(),
            report.reduced_chi_square
        );
        let cfg = FeatureConfig::default();
        let map = match calibration_covariance(&report) {
            Some(c) => maps::build_calibrated(id, &description, &rig, &cfg, &spec, &c, || {}),
            None => maps::build_from_simulation(id, &description, &rig, &cfg, &spec, || {}),
        }
        .map_err(|e| ServiceError::build(e.0))?;
        let sm = StrategyMap::build(
            id,
            &rig,
            &StrategyOptions::default(),
            &crate::strategy::map::StrategyGrid::reference(),
            || {},
        )
        .map_err(ServiceError::build)?;
        Ok((report, Some((map, sm))))
    }
}

/// The covariance of a calibration's fitted fields that have a 1-sigma (those the drops did
/// not depend on have none and are left out), as its map carries it; `None` without any.
pub fn calibration_covariance(
    report: &CalibrationReport,
) -> Option<crate::identify::chain::CalibrationCovariance> {
    let keep: Vec<usize> = (0..report.parameters.len())
        .filter(|&j| {
            let p = &report.parameters[j];
            p.sigma.is_some_and(|s| s.is_finite()) && p.value > 0.0
        })
        .collect();
    if keep.is_empty() {
        return None;
    }
    let parameters = keep
        .iter()
        .map(|&j| {
            let p = &report.parameters[j];
            crate::identify::chain::CalibratedField {
                path: p.path.clone(),
                value: p.value,
                sigma: p.sigma.unwrap_or(0.0),
            }
        })
        .collect();
    let correlation = keep
        .iter()
        .map(|&i| {
            keep.iter()
                .map(|&j| {
                    let c = report.correlation.get(i).and_then(|r| r.get(j)).copied();
                    c.filter(|c| c.is_finite())
                        .unwrap_or(if i == j { 1.0 } else { 0.0 })
                        .clamp(-1.0, 1.0)
                })
                .collect()
        })
        .collect();
    Some(crate::identify::chain::CalibrationCovariance {
        parameters,
        correlation,
        drops: report.drops.len(),
    })
}
