//! The measurement chain as a request, a map or a calibration declares it: per channel the
//! sensitivity and its tolerance, the sensor's resonance and the amplifier's front-end filter;
//! the DAQ's anti-alias filter and converter; a CFC filter applied in software; the site's
//! mains frequency. Validated with the field's JSON path.
//!
//! Two parts of it act differently:
//!
//! - the **gain** (`sensitivity`, the ratio of the reported to the true value) is exact to undo:
//!   the identification divides the channel by it ([`Chain::undo_gains`]); its tolerance
//!   enters the stated uncertainty;
//! - the **dynamics** (sensor, front end, anti-alias, software filter: [`Chain::dynamics`])
//!   shape the waveform: a map is built for them (`map build --chain`), so that the measured
//!   features and the map's are those of the same chain ([`Chain::apply_dynamics`]).

use serde::{Deserialize, Serialize};

use crate::error::InvalidField;
use crate::signal::cfc::{self, Cfc};
use crate::signal::lti::{Cascade, LowPass, Resonance};
use crate::signal::Trace;

fn one() -> f64 {
    1.0
}

fn is_one(x: &f64) -> bool {
    *x == 1.0
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

/// One channel's links: what turns the true quantity into the amplifier's output.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct ChannelChain {
    /// The ratio of the reported to the true value (default 1): the identification divides
    /// the channel by it. 0.5 to 2.
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub sensitivity: f64,
    /// The sensitivity's 1-sigma relative tolerance (default 0; 0.02 for 2%), at most 0.2:
    /// propagated into the stated uncertainty.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub sensitivity_sigma: f64,
    /// The sensor's own resonance (none: ideal).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sensor: Option<Resonance>,
    /// The amplifier's analog front-end low-pass filter (none: ideal).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub front_end: Option<LowPass>,
}

impl Default for ChannelChain {
    fn default() -> Self {
        ChannelChain {
            sensitivity: 1.0,
            sensitivity_sigma: 0.0,
            sensor: None,
            front_end: None,
        }
    }
}

impl ChannelChain {
    fn is_ideal(&self) -> bool {
        *self == ChannelChain::default()
    }

    fn validate(&self, at: &str) -> Result<(), InvalidField> {
        let s = self.sensitivity;
        if !(s.is_finite() && (0.5..=2.0).contains(&s)) {
            return Err(InvalidField::new(
                format!("{at}.sensitivity"),
                format!(
                    "got {s}, accepted: 0.5 to 2 (the ratio of the reported to the true value)"
                ),
            ));
        }
        let t = self.sensitivity_sigma;
        if !(t.is_finite() && (0.0..=0.2).contains(&t)) {
            return Err(InvalidField::new(
                format!("{at}.sensitivity_sigma"),
                format!("got {t}, accepted: 0 to 0.2 (relative, 1 sigma)"),
            ));
        }
        if let Some(r) = &self.sensor {
            r.validate(&format!("{at}.sensor"))?;
        }
        if let Some(f) = &self.front_end {
            f.validate(&format!("{at}.front_end"))?;
        }
        Ok(())
    }
}

/// The data acquisition's links: its anti-alias filter and its converter.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct Daq {
    /// The anti-alias low-pass filter before the converter (both channels; none: ideal).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub anti_alias: Option<LowPass>,
    /// The converter's resolution (bits), 8 to 32: with a range, one code is
    /// 2 range / 2^bits.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bits: Option<u32>,
    /// The force channel's full scale (N): the converter reads -range to +range.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub force_range_n: Option<f64>,
    /// The acceleration channel's full scale (m/s^2).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub acceleration_range_m_s2: Option<f64>,
}

impl Daq {
    fn validate(&self) -> Result<(), InvalidField> {
        if let Some(f) = &self.anti_alias {
            f.validate("chain.daq.anti_alias")?;
        }
        if let Some(b) = self.bits {
            if !(8..=32).contains(&b) {
                return Err(InvalidField::new(
                    "chain.daq.bits",
                    format!("got {b}, accepted: 8 to 32"),
                ));
            }
        }
        for (name, r) in [
            ("chain.daq.force_range_n", self.force_range_n),
            (
                "chain.daq.acceleration_range_m_s2",
                self.acceleration_range_m_s2,
            ),
        ] {
            if let Some(r) = r {
                if !(r.is_finite() && r > 0.0 && r <= 1e9) {
                    return Err(InvalidField::new(
                        name,
                        format!("got {r}, accepted: a full scale > 0 and at most 1e9"),
                    ));
                }
            }
        }
        Ok(())
    }
}

/// The measurement chain a request declares (default: the ideal chain, today's
/// identification). See the module docs.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct Chain {
    /// The site's mains frequency (Hz): 50 or 60. Hum at it and its harmonics is estimated
    /// from the pre-trigger baseline and removed, and the baseline's noise spectrum weights
    /// the fit.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mains_hz: Option<f64>,
    /// The force channel's links.
    #[serde(default, skip_serializing_if = "ChannelChain::is_ideal")]
    pub force: ChannelChain,
    /// The piston acceleration channel's links.
    #[serde(default, skip_serializing_if = "ChannelChain::is_ideal")]
    pub acceleration: ChannelChain,
    /// The data acquisition's anti-alias filter and converter.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub daq: Option<Daq>,
    /// A CFC filter of SAE J211-1 / ISO 6487 applied in software after acquisition
    /// (phaseless), to the trace and the map's templates alike.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub software_filter: Option<Cfc>,
}

/// The channels a chain acts on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Channel {
    /// The contact force.
    Force,
    /// The piston acceleration.
    Acceleration,
}

impl Chain {
    /// Validates the declaration; names the field.
    pub fn validate(&self) -> Result<(), InvalidField> {
        if let Some(f) = self.mains_hz {
            if f != 50.0 && f != 60.0 {
                return Err(InvalidField::new(
                    "chain.mains_hz",
                    format!("got {f}, accepted: 50 or 60 (Hz)"),
                ));
            }
        }
        self.force.validate("chain.force")?;
        self.acceleration.validate("chain.acceleration")?;
        if let Some(d) = &self.daq {
            d.validate()?;
        }
        Ok(())
    }

    /// True when nothing is declared (the ideal chain: today's identification).
    pub fn is_ideal(&self) -> bool {
        *self == Chain::default()
    }

    /// The part of the chain that shapes the waveform (sensor, front end, anti-alias, software
    /// filter): what a map is built for. Gains, tolerances, the converter and the mains are
    /// dropped.
    pub fn dynamics(&self) -> Chain {
        let dyn_of = |c: &ChannelChain| ChannelChain {
            sensor: c.sensor,
            front_end: c.front_end,
            ..ChannelChain::default()
        };
        Chain {
            mains_hz: None,
            force: dyn_of(&self.force),
            acceleration: dyn_of(&self.acceleration),
            daq: self.daq.and_then(|d| d.anti_alias).map(|a| Daq {
                anti_alias: Some(a),
                ..Daq::default()
            }),
            software_filter: self.software_filter,
        }
    }

    /// True when the chain has no dynamics (its waveform is the ideal chain's).
    pub fn has_no_dynamics(&self) -> bool {
        self.dynamics().is_ideal()
    }

    /// The analog links of `channel` (sensor, front end, anti-alias, in that order) as one
    /// digital cascade at `fs` (Hz).
    pub fn analog(&self, channel: Channel, fs: f64) -> Result<Cascade, InvalidField> {
        let (c, at) = match channel {
            Channel::Force => (&self.force, "chain.force"),
            Channel::Acceleration => (&self.acceleration, "chain.acceleration"),
        };
        let mut out = Cascade::default();
        if let Some(r) = &c.sensor {
            out = out.then(r.design(fs, &format!("{at}.sensor"))?);
        }
        if let Some(f) = &c.front_end {
            out = out.then(f.design(fs, &format!("{at}.front_end"))?);
        }
        if let Some(a) = self.daq.and_then(|d| d.anti_alias) {
            out = out.then(a.design(fs, "chain.daq.anti_alias")?);
        }
        Ok(out)
    }

    /// The highest frequency of the analog links (Hz), 0 without any: how fast a simulation
    /// must be sampled for the digital cascade to approximate them.
    pub fn highest_hz(&self) -> f64 {
        let d = self.dynamics();
        let mut f: f64 = 0.0;
        for c in [&d.force, &d.acceleration] {
            f = f.max(c.sensor.map_or(0.0, |r| r.natural_hz));
            f = f.max(c.front_end.map_or(0.0, |l| l.cutoff_hz));
        }
        f.max(
            d.daq
                .and_then(|d| d.anti_alias)
                .map_or(0.0, |a| a.cutoff_hz),
        )
    }

    /// How many times faster than `fs` a simulation is sampled so that the digital cascades
    /// approximate the analog links (at least 200 kHz and 20 times their highest frequency,
    /// at most 16 times `fs`); 1 without analog links.
    pub fn oversampling(&self, fs: f64) -> usize {
        let f = self.highest_hz();
        if f == 0.0 || fs.is_nan() || fs <= 0.0 {
            return 1;
        }
        ((200e3f64.max(20.0 * f) / fs).ceil() as usize).clamp(1, 16)
    }

    /// Passes the force and the piston acceleration of `trace` through the analog links at
    /// the trace's rate (the simulator's high rate: [`Chain::oversampling`]).
    pub fn apply_analog(&self, trace: &mut Trace) -> Result<(), InvalidField> {
        let fs = trace.sample_rate_hz;
        self.analog(Channel::Force, fs)?
            .apply(&mut trace.contact_force_n);
        self.analog(Channel::Acceleration, fs)?
            .apply(&mut trace.piston_acceleration_m_s2);
        Ok(())
    }

    /// Divides each channel by its declared sensitivity (exact: the gain is linear).
    pub fn undo_gains(&self, force: &mut [f64], accel: Option<&mut [f64]>) {
        if self.force.sensitivity != 1.0 {
            force.iter_mut().for_each(|v| *v /= self.force.sensitivity);
        }
        if let Some(a) = accel {
            if self.acceleration.sensitivity != 1.0 {
                a.iter_mut()
                    .for_each(|v| *v /= self.acceleration.sensitivity);
            }
        }
    }

    /// The software filter on a channel sampled at `fs` (nothing without one).
    pub fn software(&self, x: &mut Vec<f64>, fs: f64, field: &str) -> Result<(), InvalidField> {
        if let Some(c) = self.software_filter {
            *x = cfc::filter(x, fs, c).map_err(|e| InvalidField::new(field, e.message))?;
        }
        Ok(())
    }

    /// What differs between this chain's dynamics and `other`'s (a map's), in words; `None`
    /// when they are the same.
    pub fn dynamics_difference(&self, other: &Chain) -> Option<String> {
        let (a, b) = (self.dynamics(), other.dynamics());
        if a == b {
            return None;
        }
        let show = |c: &Chain| {
            if c.is_ideal() {
                "the ideal chain (no sensor resonance, filters or software filter)".to_string()
            } else {
                serde_json::to_string(c).unwrap_or_default()
            }
        };
        Some(format!("declared {}, map built for {}", show(&a), show(&b)))
    }

    /// Merges a query's chain (the mains frequency only) with a body's: the same field given
    /// twice must agree.
    pub fn merged(&self, other: &Chain) -> Result<Chain, InvalidField> {
        let mains_hz = match (self.mains_hz, other.mains_hz) {
            (Some(a), Some(b)) if a != b => {
                return Err(InvalidField::new(
                    "chain.mains_hz",
                    format!("given twice with different values ({a} and {b})"),
                ))
            }
            (a, b) => a.or(b),
        };
        let strip = |c: &Chain| Chain {
            mains_hz: None,
            ..*c
        };
        let (a, b) = (strip(self), strip(other));
        let rest = if a.is_ideal() {
            b
        } else if b.is_ideal() || a == b {
            a
        } else {
            return Err(InvalidField::new(
                "chain",
                "given twice with different values",
            ));
        };
        Ok(Chain { mains_hz, ..rest })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::signal::lti::FilterKind;

    fn full() -> Chain {
        serde_json::from_str(
            r#"{"mains_hz": 50,
                "force": {"sensitivity": 1.02, "sensitivity_sigma": 0.01,
                          "sensor": {"natural_hz": 2000, "damping_ratio": 0.1},
                          "front_end": {"kind": "butterworth", "order": 4, "cutoff_hz": 1000}},
                "acceleration": {"sensitivity": 0.97},
                "daq": {"anti_alias": {"kind": "bessel", "order": 6, "cutoff_hz": 4000},
                        "bits": 16, "force_range_n": 10000},
                "software_filter": "cfc1000"}"#,
        )
        .unwrap()
    }

    #[test]
    fn every_field_is_read_validated_and_named() {
        let c = full();
        c.validate().unwrap();
        assert_eq!(c.force.front_end.unwrap().kind, FilterKind::Butterworth);
        let back: Chain = serde_json::from_str(&serde_json::to_string(&c).unwrap()).unwrap();
        assert_eq!(back, c);
        let bad = [
            (
                r#"{"force": {"sensitivity": 0}}"#,
                "chain.force.sensitivity",
            ),
            (
                r#"{"force": {"sensitivity_sigma": -0.1}}"#,
                "chain.force.sensitivity_sigma",
            ),
            (
                r#"{"acceleration": {"sensor": {"natural_hz": 0, "damping_ratio": 0.1}}}"#,
                "chain.acceleration.sensor.natural_hz",
            ),
            (
                r#"{"force": {"front_end": {"kind": "bessel", "order": 12, "cutoff_hz": 1000}}}"#,
                "chain.force.front_end.order",
            ),
            (
                r#"{"force": {"front_end": {"kind": "bessel", "order": 2, "cutoff_hz": -5}}}"#,
                "chain.force.front_end.cutoff_hz",
            ),
            (
                r#"{"daq": {"anti_alias": {"kind": "butterworth", "order": 2, "cutoff_hz": 2e7}}}"#,
                "chain.daq.anti_alias.cutoff_hz",
            ),
            (r#"{"daq": {"bits": 4}}"#, "chain.daq.bits"),
            (
                r#"{"daq": {"force_range_n": 0}}"#,
                "chain.daq.force_range_n",
            ),
            (r#"{"mains_hz": 55}"#, "chain.mains_hz"),
        ];
        for (json, field) in bad {
            let c: Chain = serde_json::from_str(json).unwrap();
            assert_eq!(c.validate().unwrap_err().field, field, "{json}");
        }
        for json in [
            r#"{"force": {"gain": 1}}"#,
            r#"{"force": {"front_end": {"kind": "chebyshev", "order": 2, "cutoff_hz": 1}}}"#,
            r#"{"software_filter": "cfc2000"}"#,
            r#"{"daq": {"range": 1}}"#,
        ] {
            assert!(serde_json::from_str::<Chain>(json).is_err(), "{json}");
        }
    }

    #[test]
    fn the_dynamics_drop_gains_and_the_converter_and_name_their_difference() {
        let c = full();
        let d = c.dynamics();
        assert_eq!(d.force.sensitivity, 1.0);
        assert_eq!(d.mains_hz, None);
        assert_eq!(d.daq.unwrap().bits, None);
        assert!(d.force.sensor.is_some() && d.software_filter.is_some());
        assert_eq!(d.dynamics(), d);
        assert!(c.dynamics_difference(&d).is_none());
        let w = c.dynamics_difference(&Chain::default()).unwrap();
        assert!(w.contains("ideal") && w.contains("front_end"), "{w}");
        let gain_only = Chain {
            force: ChannelChain {
                sensitivity: 1.1,
                ..ChannelChain::default()
            },
            ..Chain::default()
        };
        assert!(gain_only.has_no_dynamics() && !gain_only.is_ideal());
        assert_eq!(c.highest_hz(), 4000.0);
    }

    #[test]
    fn gains_are_undone_exactly_and_the_query_merges_with_the_body() {
        let c = full();
        let mut f = vec![10.2, 20.4];
        let mut a = vec![0.97, -1.94];
        c.undo_gains(&mut f, Some(&mut a));
        assert!((f[0] - 10.0).abs() < 1e-12 && (a[1] + 2.0).abs() < 1e-12);
        let q = Chain {
            mains_hz: Some(50.0),
            ..Chain::default()
        };
        assert_eq!(q.merged(&c).unwrap(), c);
        let q60 = Chain {
            mains_hz: Some(60.0),
            ..Chain::default()
        };
        assert_eq!(q60.merged(&c).unwrap_err().field, "chain.mains_hz");
    }
}
