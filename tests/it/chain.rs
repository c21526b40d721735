//! The measurement chain (issue 22, parts 1-3), through the door: fresh seeded drops of the
//! reference rig over a reduced map's range, seen through a chain model written here apart
//! from the library's filter code (the sensor and every analog filter integrated as
//! continuous-time second- and first-order systems by RK4 at 400 kHz, then sampled by the DAQ
//! at its rate by linear interpolation), with noise, a force offset, a gain slip and a
//! converter's codes. The library builds a map for each chain's dynamics (`map build
//! --chain`: its own bilinear-transform filters) and identifies with the chain declared.

use impactometer::identify::chain::{Chain, ChannelChain, Daq};
use impactometer::identify::TraceInput;
use impactometer::maps::{self, MapFile, Range, SimulationSpec};
use impactometer::rig::{velocity_from_drop_height, Rig};
use impactometer::service::{IdentifyOptions, IdentifyOutcome, Limits, Service};
use impactometer::signal::lti::{FilterKind, LowPass, Resonance};
use impactometer::simulate::{self, Recording, StopRule, ValveSpec};
use impactometer::solver::Tolerances;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};

/// The chain model's own rate (Hz).
pub(crate) const FINE: f64 = 400_000.0;
/// The reduced map's pressure (Pa), mass (kg) and drop-height (m) ranges.
pub(crate) const PRESSURE: f64 = 150_000.0;
pub(crate) const MASS: (f64, f64) = (20.0, 40.0);
pub(crate) const DROP: (f64, f64) = (0.1, 0.3);

/// The reduced map's grid, built for `chain`'s dynamics.
pub(crate) fn spec(chain: Option<Chain>) -> SimulationSpec {
    SimulationSpec {
        pressure_nodes_pa: vec![PRESSURE],
        mass_kg: Range {
            min: MASS.0,
            max: MASS.1,
            count: 6,
        },
        velocity_m_s: Range {
            min: velocity_from_drop_height(DROP.0),
            max: velocity_from_drop_height(DROP.1),
            count: 6,
        },
        chain: chain
            .map(|c| c.dynamics())
            .filter(|d| !d.is_ideal())
            .map(Box::new),
        ..SimulationSpec::reference(&Rig::default())
    }
}

fn build(id: &str, chain: Option<Chain>) -> MapFile {
    let t0 = std::time::Instant::now();
    let m = maps::build_from_simulation(
        id,
        "reduced map of the chain tests",
        &Rig::default(),
        &Default::default(),
        &spec(chain),
        || {},
    )
    .unwrap();
    eprintln!("map {id}: built in {:.1} s", t0.elapsed().as_secs_f64());
    m
}

/// One continuous-time link: y'' + c1 w y' + w^2 y = w^2 u (second order) or y' = w (u - y)
/// (first order, `c1` = None), integrated by RK4 on the fine grid with the input linearly
/// interpolated at the half steps, started at rest at the input's first value.
pub(crate) fn link(u: &[f64], w: f64, c1: Option<f64>) -> Vec<f64> {
    let h = 1.0 / FINE;
    let mut out = Vec::with_capacity(u.len());
    let (mut y, mut v) = (u[0], 0.0);
    let f = |y: f64, v: f64, x: f64| -> (f64, f64) {
        match c1 {
            Some(c) => (v, w * w * (x - y) - c * w * v),
            None => (w * (x - y), 0.0),
        }
    };
    for i in 0..u.len() {
        out.push(y);
        let (a, b) = (u[i], *u.get(i + 1).unwrap_or(&u[i]));
        let mid = 0.5 * (a + b);
        let k1 = f(y, v, a);
        let k2 = f(y + 0.5 * h * k1.0, v + 0.5 * h * k1.1, mid);
        let k3 = f(y + 0.5 * h * k2.0, v + 0.5 * h * k2.1, mid);
        let k4 = f(y + h * k3.0, v + h * k3.1, b);
        y += h / 6.0 * (k1.0 + 2.0 * k2.0 + 2.0 * k3.0 + k4.0);
        v += h / 6.0 * (k1.1 + 2.0 * k2.1 + 2.0 * k3.1 + k4.1);
    }
    out
}

/// An analog Butterworth low-pass of `order` at `fc` as second-order sections with damping
/// 2 sin((2k - 1) pi / 2n) (and a first-order one for an odd order).
pub(crate) fn butterworth(u: &[f64], order: usize, fc: f64) -> Vec<f64> {
    let w = 2.0 * std::f64::consts::PI * fc;
    let mut y = u.to_vec();
    for k in 1..=order / 2 {
        let c = 2.0 * ((2 * k - 1) as f64 * std::f64::consts::PI / (2 * order) as f64).sin();
        y = link(&y, w, Some(c));
    }
    if order % 2 == 1 {
        y = link(&y, w, None);
    }
    y
}

/// What the lab's chain is (the truth, as the model here applies it).
#[derive(Clone, Copy, Default)]
struct Truth {
    /// The sensor's resonance (Hz, damping ratio).
    sensor: Option<(f64, f64)>,
    /// A front-end Butterworth (order, cutoff Hz).
    front_end: Option<(usize, f64)>,
    /// The DAQ: its rate and anti-alias Butterworth (order, cutoff Hz).
    daq_hz: f64,
    anti_alias: Option<(usize, f64)>,
    /// Gains of the force and the acceleration (reported / true).
    gains: (f64, f64),
    /// The gains' relative 1-sigma spread: a lab's true gain is known only within its
    /// tolerance, so each drop's is drawn from N(gains, spread) (none when 0).
    spread: (f64, f64),
    /// Converter bits and the force range (N).
    converter: Option<(u32, f64)>,
}

/// Drop `imp` (mass, velocity) of the reference rig at [`PRESSURE`], seen through `truth`:
/// 1-5 ms pre-trigger, 1% white noise on the force and the acceleration, a force offset.
fn drop_through(imp: (f64, f64), truth: &Truth, rng: &mut rand_pcg::Pcg64) -> TraceInput {
    let rig = Rig {
        initial_gauge_pressure_pa: PRESSURE,
        ..Rig::default()
    };
    let sim = simulate::run_with(
        &rig,
        imp,
        &ValveSpec::Closed,
        &Recording {
            duration_s: 0.05,
            sample_rate_hz: FINE,
            stop: StopRule::Duration,
        },
        &Tolerances::default(),
    )
    .unwrap();
    let pre: f64 = rng.random_range(0.001..0.005);
    let n_pre = (pre * FINE) as usize;
    let pad = |x: &[f64]| -> Vec<f64> {
        std::iter::repeat_n(0.0, n_pre)
            .chain(x.iter().copied())
            .collect()
    };
    let analog = |mut x: Vec<f64>, sensor: bool| {
        if let (true, Some((f, z))) = (sensor, truth.sensor) {
            x = link(&x, 2.0 * std::f64::consts::PI * f, Some(2.0 * z));
        }
        if let (true, Some((n, fc))) = (sensor, truth.front_end) {
            x = butterworth(&x, n, fc);
        }
        if let Some((n, fc)) = truth.anti_alias {
            x = butterworth(&x, n, fc);
        }
        x
    };
    let force = analog(pad(&sim.trace.contact_force_n), true);
    let accel = analog(pad(&sim.trace.piston_acceleration_m_s2), false);
    // The DAQ samples at its rate, from a random phase of the fine grid.
    let fs = truth.daq_hz;
    let phase: f64 = rng.random_range(0.0..1.0);
    let n = ((force.len() - 2) as f64 / FINE * fs) as usize;
    let at = |x: &[f64], i: usize| {
        let t = (i as f64 + phase) / fs * FINE;
        let j = t.floor() as usize;
        let a = t - j as f64;
        x[j] * (1.0 - a) + x[j + 1] * a
    };
    let mut f: Vec<f64> = (0..n).map(|i| at(&force, i)).collect();
    let mut a: Vec<f64> = (0..n).map(|i| at(&accel, i)).collect();
    let rms = |x: &[f64]| (x.iter().map(|v| v * v).sum::<f64>() / x.len() as f64).sqrt();
    let (rf, ra) = (rms(&f), rms(&a));
    let offset: f64 = rng.random_range(-20.0..20.0);
    for v in f.iter_mut() {
        let e: f64 = StandardNormal.sample(&mut *rng);
        *v = (*v + 0.01 * rf * e) * truth.gains.0 + offset;
    }
    for v in a.iter_mut() {
        let e: f64 = StandardNormal.sample(&mut *rng);
        *v = (*v + 0.01 * ra * e) * truth.gains.1;
    }
    if let Some((bits, range)) = truth.converter {
        let lsb = 2.0 * range / 2f64.powi(bits as i32);
        f.iter_mut()
            .for_each(|v| *v = (v.clamp(-range, range) / lsb).round() * lsb);
    }
    TraceInput {
        sample_rate_hz: fs,
        force_n: f,
        piston_acceleration_m_s2: Some(a),
        initial_gauge_pressure_pa: Some(PRESSURE),
    }
}

/// One category's figures.
#[derive(Default)]
struct Figures {
    mass: Vec<f64>,
    velocity: Vec<f64>,
    mass_covered: usize,
    velocity_covered: usize,
    refused: usize,
    mismatch_warned: usize,
}

impl Figures {
    fn add(&mut self, imp: (f64, f64), out: &IdentifyOutcome) {
        let id = &out.identification;
        let (em, ev) = (id.mass_kg - imp.0, id.velocity_m_s - imp.1);
        self.mass.push((em / imp.0).abs());
        self.velocity.push((ev / imp.1).abs());
        self.mass_covered += usize::from(em.abs() <= 2.0 * id.uncertainty.mass_kg);
        self.velocity_covered += usize::from(ev.abs() <= 2.0 * id.uncertainty.velocity_m_s);
        self.mismatch_warned += usize::from(
            id.warnings
                .iter()
                .any(|w| w.starts_with(impactometer::service::chain::CHAIN_MISMATCH)),
        );
    }

    fn mean(v: &[f64]) -> f64 {
        v.iter().sum::<f64>() / v.len().max(1) as f64
    }

    fn coverage(&self) -> (f64, f64) {
        let n = self.mass.len().max(1) as f64;
        (
            self.mass_covered as f64 / n,
            self.velocity_covered as f64 / n,
        )
    }

    fn line(&self, what: &str) -> String {
        let (cm, cv) = self.coverage();
        format!(
            "{what}: {} answered ({} refused), mass error mean {:.2}% worst {:.2}%, velocity mean {:.3}% worst {:.3}%, 2-sigma coverage mass {:.0}% velocity {:.0}%, chain-mismatch warned {}",
            self.mass.len(),
            self.refused,
            100.0 * Figures::mean(&self.mass),
            100.0 * self.mass.iter().copied().fold(0.0, f64::max),
            100.0 * Figures::mean(&self.velocity),
            100.0 * self.velocity.iter().copied().fold(0.0, f64::max),
            100.0 * cm,
            100.0 * cv,
            self.mismatch_warned,
        )
    }
}

/// `n` drops of `seed` through `truth`, identified by `service` with `declared`.
fn category(service: &Service, truth: &Truth, declared: &Chain, seed: u64, n: usize) -> Figures {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
    let opts = IdentifyOptions {
        chain: *declared,
        ..IdentifyOptions::default()
    };
    let mut fig = Figures::default();
    let shrink = |(a, b): (f64, f64)| (a + 0.05 * (b - a), b - 0.05 * (b - a));
    let (m, d) = (shrink(MASS), shrink(DROP));
    for _ in 0..n {
        let imp = (
            rng.random_range(m.0..m.1),
            velocity_from_drop_height(rng.random_range(d.0..d.1)),
        );
        let mut drawn = *truth;
        if truth.spread != (0.0, 0.0) {
            let (e, f): (f64, f64) = (
                StandardNormal.sample(&mut rng),
                StandardNormal.sample(&mut rng),
            );
            drawn.gains = (
                truth.gains.0 * (1.0 + truth.spread.0 * e),
                truth.gains.1 * (1.0 + truth.spread.1 * f),
            );
        }
        let t = drop_through(imp, &drawn, &mut rng);
        match service.identify(&t, &opts) {
            Ok(out) => fig.add(imp, &out),
            Err(_) => fig.refused += 1,
        }
    }
    fig
}

fn butter(order: u8, cutoff_hz: f64) -> LowPass {
    LowPass {
        kind: FilterKind::Butterworth,
        order,
        cutoff_hz,
    }
}

fn front_end_chain() -> Chain {
    Chain {
        force: ChannelChain {
            front_end: Some(butter(4, 1000.0)),
            ..ChannelChain::default()
        },
        ..Chain::default()
    }
}

fn sensor_chain() -> Chain {
    Chain {
        force: ChannelChain {
            sensor: Some(Resonance {
                natural_hz: 2000.0,
                damping_ratio: 0.1,
            }),
            ..ChannelChain::default()
        },
        ..Chain::default()
    }
}

fn anti_alias_chain(order: u8, cutoff_hz: f64) -> Chain {
    Chain {
        daq: Some(Daq {
            anti_alias: Some(butter(order, cutoff_hz)),
            ..Daq::default()
        }),
        ..Chain::default()
    }
}

fn with_force(sensitivity: f64, sensitivity_sigma: f64) -> ChannelChain {
    ChannelChain {
        sensitivity,
        sensitivity_sigma,
        ..ChannelChain::default()
    }
}

/// The declared categories: (name, the truth, the chain declared).
fn categories() -> Vec<(&'static str, Truth, Chain)> {
    let base = Truth {
        daq_hz: 50_000.0,
        gains: (1.0, 1.0),
        ..Truth::default()
    };
    vec![
        (
            "4th-order 1 kHz Butterworth front end",
            Truth {
                front_end: Some((4, 1000.0)),
                ..base
            },
            front_end_chain(),
        ),
        (
            "2 kHz zeta 0.1 sensor",
            Truth {
                sensor: Some((2000.0, 0.1)),
                ..base
            },
            sensor_chain(),
        ),
        (
            "10 kHz DAQ, 4th-order 4 kHz anti-alias",
            Truth {
                daq_hz: 10_000.0,
                anti_alias: Some((4, 4000.0)),
                ..base
            },
            anti_alias_chain(4, 4000.0),
        ),
        (
            "25.6 kHz DAQ, 4th-order 10 kHz anti-alias",
            Truth {
                daq_hz: 25_600.0,
                anti_alias: Some((4, 10_000.0)),
                ..base
            },
            anti_alias_chain(4, 10_000.0),
        ),
        (
            "force sensitivity +2%, acceleration -3%",
            Truth {
                gains: (1.02, 0.97),
                spread: (0.003, 0.003),
                ..base
            },
            Chain {
                force: with_force(1.02, 0.003),
                acceleration: with_force(0.97, 0.003),
                ..Chain::default()
            },
        ),
        (
            "12-bit converter over +-5 kN",
            Truth {
                converter: Some((12, 5000.0)),
                ..base
            },
            Chain {
                daq: Some(Daq {
                    bits: Some(12),
                    force_range_n: Some(5000.0),
                    ..Daq::default()
                }),
                ..Chain::default()
            },
        ),
    ]
}

/// The loaded maps: the ideal reduced map and one per declared dynamics.
fn service() -> Service {
    let mut maps = vec![build("ideal", None)];
    for (i, (_, _, chain)) in categories().iter().enumerate() {
        if !chain.has_no_dynamics() {
            maps.push(build(&format!("chain-{i}"), Some(*chain)));
        }
    }
    Service::new(maps, None, Limits::local())
}

/// The issue's targets; `mass_target` is 1.5%, or at a slow DAQ rate what the ideal chain
/// gets at that rate (the rate's own limit, not the chain's: at 10 kHz an ideal chain gives
/// about 1.5% on this map), with a quarter of slack.
/// `cover` holds the coverage's figures where they differ from `f`'s (a gain drawn from its
/// declared tolerance).
fn check_targets(what: &str, f: &Figures, cover: &Figures, mass_target: f64) {
    let (cm, cv) = cover.coverage();
    assert_eq!(f.refused + cover.refused, 0, "{what}");
    assert!(Figures::mean(&f.mass) <= mass_target, "{what}");
    assert!(Figures::mean(&f.velocity) <= 0.002, "{what}");
    assert!(
        (0.9..=1.0).contains(&cm) && (0.9..=1.0).contains(&cv),
        "{what}"
    );
    assert_eq!(
        f.mismatch_warned, 0,
        "{what}: the map built for the chain was not chosen"
    );
}

#[test]
fn declared_chains_meet_the_targets_on_two_seeds() {
    let t0 = std::time::Instant::now();
    let service = service();
    // Drops per category (CHAIN_DROPS for a larger set by hand).
    let n = std::env::var("CHAIN_DROPS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(20);
    // Seed 11 is the one the figures were developed on; 23 was not looked at before
    // (CHAIN_SEEDS, comma-separated, for others).
    let seeds: Vec<u64> = std::env::var("CHAIN_SEEDS")
        .ok()
        .map(|v| v.split(',').filter_map(|s| s.trim().parse().ok()).collect())
        .unwrap_or(vec![11, 23]);
    for seed in seeds {
        for (what, truth, chain) in categories() {
            // The accuracy on the gains as declared; the coverage with each drop's true gain
            // drawn from the declared tolerance (the lab's is known only within it: with the
            // exact gain the tolerance's term covers an error the set does not have).
            let exact = Truth {
                spread: (0.0, 0.0),
                ..truth
            };
            let f = category(&service, &exact, &chain, seed, n);
            let what = format!("seed {seed}, {what}, declared");
            eprintln!("{}", f.line(&what));
            let drawn = (truth.spread != exact.spread).then(|| {
                let d = category(&service, &truth, &chain, seed, n);
                eprintln!(
                    "{}",
                    d.line(&format!("{what}, true gains drawn from the tolerance"))
                );
                d
            });
            let mut target: f64 = 0.015;
            if truth.daq_hz < 20_000.0 {
                let ideal = Truth {
                    anti_alias: None,
                    ..truth
                };
                let at_rate = category(&service, &ideal, &Chain::default(), seed, n);
                eprintln!(
                    "{}",
                    at_rate.line(&format!(
                        "seed {seed}, the ideal chain at {} Hz",
                        truth.daq_hz
                    ))
                );
                target = target.max(1.25 * Figures::mean(&at_rate.mass));
            }
            check_targets(&what, &f, drawn.as_ref().unwrap_or(&f), target);
        }
    }
    eprintln!("whole test {:.1} s", t0.elapsed().as_secs_f64());
}

#[test]
fn an_undeclared_slip_within_the_declared_tolerance_is_covered() {
    let service = Service::new(vec![build("ideal", None)], None, Limits::local());
    let truth = Truth {
        daq_hz: 50_000.0,
        gains: (1.02, 1.0),
        ..Truth::default()
    };
    let declared = Chain {
        force: with_force(1.0, 0.02),
        ..Chain::default()
    };
    for seed in [11, 23] {
        let f = category(&service, &truth, &declared, seed, 20);
        eprintln!(
            "{}",
            f.line(&format!(
                "seed {seed}, undeclared +2% slip, 2% declared tolerance"
            ))
        );
        let (cm, cv) = f.coverage();
        assert!(cm >= 0.9 && cv >= 0.9, "{cm} {cv}");
        let without = category(&service, &truth, &Chain::default(), seed, 20);
        eprintln!(
            "{}",
            without.line(&format!("seed {seed}, undeclared +2% slip, no tolerance"))
        );
    }
    // The budget lists the noise and the sensitivity, and its total is the stated sigma.
    let mut rng = rand_pcg::Pcg64::seed_from_u64(5);
    let t = drop_through((30.0, 1.98), &truth, &mut rng);
    let opts = IdentifyOptions {
        chain: declared,
        ..IdentifyOptions::default()
    };
    let id = service.identify(&t, &opts).unwrap().identification;
    let b = id.budget.expect("a budget with a declared tolerance");
    let names: Vec<&str> = b.terms.iter().map(|t| t.source.as_str()).collect();
    assert_eq!(names, ["noise", "map", "force_sensitivity"]);
    let q = |f: fn(&impactometer::identify::chain::BudgetTerm) -> f64| {
        b.terms.iter().map(|t| f(t).powi(2)).sum::<f64>().sqrt()
    };
    assert!((q(|t| t.mass_kg) / b.total.mass_kg - 1.0).abs() < 1e-9);
    assert!((q(|t| t.velocity_m_s) / b.total.velocity_m_s - 1.0).abs() < 1e-9);
    assert_eq!(b.total.mass_kg, id.uncertainty.mass_kg);
    // A 2% gain moves the mass by about 2% or more: the term is not negligible.
    assert!(b.terms[2].mass_kg > 0.01 * id.mass_kg, "{b:?}");
    let plain = service
        .identify(&t, &IdentifyOptions::default())
        .unwrap()
        .identification;
    // Without a tolerance the budget splits the same stated sigma into noise and map.
    let b = plain.budget.expect("a budget");
    let names: Vec<&str> = b.terms.iter().map(|t| t.source.as_str()).collect();
    assert_eq!(names, ["noise", "map"]);
    assert_eq!(b.total.mass_kg, plain.uncertainty.mass_kg);
    let q = b
        .terms
        .iter()
        .map(|t| t.mass_kg.powi(2))
        .sum::<f64>()
        .sqrt();
    assert!((q / b.total.mass_kg - 1.0).abs() < 1e-9, "{b:?}");
}

#[test]
fn a_chain_without_its_map_is_answered_with_a_named_warning_and_an_undeclared_one_is_not() {
    let service = Service::new(vec![build("ideal", None)], None, Limits::local());
    let truth = Truth {
        daq_hz: 50_000.0,
        gains: (1.0, 1.0),
        front_end: Some((4, 1000.0)),
        ..Truth::default()
    };
    let declared = category(&service, &truth, &front_end_chain(), 3, 4);
    assert_eq!(declared.mismatch_warned, 4);
    let silent = category(&service, &truth, &Chain::default(), 3, 4);
    assert_eq!(silent.mismatch_warned, 0);
    let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
    let t = drop_through((30.0, 1.98), &truth, &mut rng);
    let opts = IdentifyOptions {
        chain: front_end_chain(),
        ..IdentifyOptions::default()
    };
    let w = service.identify(&t, &opts).unwrap().identification.warnings;
    let w = w.iter().find(|w| w.starts_with("chain-mismatch")).unwrap();
    assert!(
        w.contains("front_end") && w.contains("map build --chain"),
        "{w}"
    );
    // With the chain's map loaded it is chosen without being named, and the warning goes.
    let both = Service::new(
        vec![build("ideal", None), build("fe", Some(front_end_chain()))],
        None,
        Limits::local(),
    );
    let id = both.identify(&t, &opts).unwrap().identification;
    assert_eq!(id.map_id, "fe");
    assert!(!id.warnings.iter().any(|w| w.starts_with("chain-mismatch")));
    // An ideal request on the same service keeps the ideal map.
    let id = both
        .identify(&t, &IdentifyOptions::default())
        .unwrap()
        .identification;
    assert_eq!(id.map_id, "ideal");
}

#[test]
fn the_library_filters_match_the_continuous_time_model_here() {
    // The map's links (bilinear transform at the simulator's high rate) against the RK4
    // integration of the analog systems, on a half-sine force pulse of 8 ms.
    let n = (0.03 * FINE) as usize;
    let u: Vec<f64> = (0..n)
        .map(|i| {
            let t = i as f64 / FINE - 0.002;
            if (0.0..0.008).contains(&t) {
                (std::f64::consts::PI * t / 0.008).sin() * 1000.0
            } else {
                0.0
            }
        })
        .collect();
    let ours = butterworth(
        &link(&u, 2.0 * std::f64::consts::PI * 2000.0, Some(0.2)),
        4,
        1000.0,
    );
    let chain = Chain {
        force: ChannelChain {
            sensor: Some(Resonance {
                natural_hz: 2000.0,
                damping_ratio: 0.1,
            }),
            front_end: Some(butter(4, 1000.0)),
            ..ChannelChain::default()
        },
        ..Chain::default()
    };
    let mut lib = u.clone();
    chain
        .analog(impactometer::identify::chain::Channel::Force, FINE)
        .unwrap()
        .apply(&mut lib);
    let worst = ours
        .iter()
        .zip(&lib)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(worst < 1.0, "worst {worst} N of a 1000 N pulse");
}

#[test]
fn the_command_line_builds_a_map_for_a_chain_and_identifies_with_it() {
    let dir = std::env::temp_dir().join(format!("impactometer-chain-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let chain = dir.join("chain.json");
    std::fs::write(
        &chain,
        r#"{"force": {"sensitivity": 1.0, "front_end": {"kind": "butterworth", "order": 4, "cutoff_hz": 1000}}}"#,
    )
    .unwrap();
    let map = dir.join("fe.json");
    let bin = || std::process::Command::new(env!("CARGO_BIN_EXE_impactometer"));
    let out = bin()
        .args([
            "map",
            "build",
            "--id",
            "fe",
            "--pressure-pa",
            "140000,160000,2",
        ])
        .args([
            "--mass-kg",
            "20,40,3",
            "--drop-height-m",
            "0.1,0.3,3",
            "--chain",
        ])
        .arg(&chain)
        .arg("-o")
        .arg(&map)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let m: serde_json::Value = serde_json::from_slice(&std::fs::read(&map).unwrap()).unwrap();
    assert_eq!(
        m["generation"]["settings"]["chain"]["force"]["front_end"]["cutoff_hz"],
        1000.0
    );
    let trace = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/trace-30kg-0.2m-150kPa.json"
    );
    let warnings = |args: &[&std::ffi::OsStr]| -> Vec<String> {
        let out = bin()
            .arg("identify")
            .arg(trace)
            .args(args)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        let id = if v.get("identification").is_some() {
            &v["identification"]
        } else {
            &v
        };
        id["warnings"]
            .as_array()
            .unwrap()
            .iter()
            .map(|w| w.as_str().unwrap().to_string())
            .collect()
    };
    let mismatch = |w: &[String]| w.iter().any(|w| w.starts_with("chain-mismatch"));
    // The reference map was not built for the chain: said by name.
    assert!(mismatch(&warnings(&[
        "--chain".as_ref(),
        chain.as_os_str()
    ])));
    // The map built for it: no warning.
    assert!(!mismatch(&warnings(&[
        "--map".as_ref(),
        map.as_os_str(),
        "--chain".as_ref(),
        chain.as_os_str()
    ])));
    // A bad chain file is refused naming the field.
    std::fs::write(
        &chain,
        r#"{"force": {"front_end": {"kind": "bessel", "order": 12, "cutoff_hz": 1000}}}"#,
    )
    .unwrap();
    let out = bin()
        .arg("identify")
        .arg(trace)
        .arg("--chain")
        .arg(&chain)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("chain.force.front_end.order"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

/// The chain in the query (`?chain=` a URL-encoded JSON object): for a CSV file body, the one
/// way to declare it; the same answer as the library with that chain; merged with
/// `mains_hz` and the body's chain, a field given twice must agree; a bad chain names its
/// field.
#[cfg(feature = "server")]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_query_declares_the_chain_for_a_file_body() {
    use crate::common::{send, start};
    use impactometer::api::Config;
    use impactometer::validation::{measure, Impact, Measurement};
    let map = crate::common::reference();
    let imp = Impact {
        mass_kg: 27.0,
        velocity_m_s: velocity_from_drop_height(0.2),
        pressure_pa: 150e3,
    };
    let mut t = measure(&map.rig, &imp, &Measurement::default(), 77).unwrap();
    // A +2% force gain, declared with a 1% tolerance.
    t.force_n.iter_mut().for_each(|v| *v *= 1.02);
    let chain = Chain {
        force: with_force(1.02, 0.01),
        ..Chain::default()
    };
    let service = Service::new(vec![map.clone()], None, Limits::local());
    let lib = service
        .identify(
            &t,
            &IdentifyOptions {
                chain,
                ..IdentifyOptions::default()
            },
        )
        .unwrap()
        .identification;
    let mut csv = String::from("force_n,piston_acceleration_m_s2\n");
    for (f, a) in t
        .force_n
        .iter()
        .zip(t.piston_acceleration_m_s2.as_ref().unwrap())
    {
        csv.push_str(&format!("{f},{a}\n"));
    }
    let enc = |s: &str| {
        s.bytes()
            .map(|b| match b {
                b'a'..=b'z' | b'A'..=b'Z' | b'0'..=b'9' | b'-' | b'_' | b'.' => {
                    (b as char).to_string()
                }
                _ => format!("%{b:02X}"),
            })
            .collect::<String>()
    };
    let srv = start(Config::default()).await;
    let post = |q: String, ct: &'static str, body: Vec<u8>| {
        let addr = srv.addr;
        async move {
            send(
                addr,
                "POST",
                &format!("/v1/identify?sample_rate_hz=50000&initial_gauge_pressure_pa=150000&record=false&{q}"),
                &[("Content-Type", ct)],
                &body,
            )
            .await
        }
    };
    let json = serde_json::to_string(&chain).unwrap();
    let r = post(
        format!("chain={}", enc(&json)),
        "text/csv",
        csv.clone().into_bytes(),
    )
    .await;
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    let v = r.json();
    assert_eq!(v["mass_kg"].as_f64(), Some(lib.mass_kg), "{v}");
    assert_eq!(
        v["uncertainty"]["mass_kg"].as_f64(),
        Some(lib.uncertainty.mass_kg)
    );
    assert!(v["budget"].to_string().contains("force_sensitivity"), "{v}");
    // Undeclared, the CSV's answer is another.
    let u = post(String::new(), "text/csv", csv.clone().into_bytes())
        .await
        .json();
    assert_ne!(u["mass_kg"], v["mass_kg"]);
    // With mains_hz: merged; the same field twice disagreeing: refused naming it.
    let both = post(
        format!("mains_hz=50&chain={}", enc(r#"{"mains_hz": 60}"#)),
        "text/csv",
        csv.clone().into_bytes(),
    )
    .await;
    let p = both.problem(422, "/problems/invalid-field");
    assert_eq!(p["field"], "chain.mains_hz", "{p}");
    // A body's chain and the query's, different: refused.
    let mut body = serde_json::to_value(&t).unwrap();
    body["chain"] = serde_json::json!({"force": {"sensitivity": 1.05}});
    let r = post(
        format!("chain={}", enc(&json)),
        "application/json",
        serde_json::to_vec(&body).unwrap(),
    )
    .await;
    let p = r.problem(422, "/problems/invalid-field");
    assert!(p["field"].as_str().unwrap().starts_with("chain"), "{p}");
    // Bad chains name their field.
    for (q, field) in [
        (
            r#"{"force": {"front_end": {"kind": "butterworth", "order": 9, "cutoff_hz": 1000}}}"#,
            "chain.force.front_end.order",
        ),
        (
            r#"{"force": {"sensitivty": 1.02}}"#,
            "chain.force.sensitivty",
        ),
        ("not json", "chain"),
        (r#"{"mains_hz": 50} {}"#, "chain"),
    ] {
        let r = post(
            format!("chain={}", enc(q)),
            "text/csv",
            csv.clone().into_bytes(),
        )
        .await;
        let p = r.problem(422, "/problems/invalid-field");
        assert_eq!(p["field"], field, "{q}: {p}");
    }
    drop(srv.stop);
}
