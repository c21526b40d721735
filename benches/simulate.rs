//! Criterion bench of one 150 ms scenario on the reference rig, all channels at 50 kHz, at the
//! default tolerances (issue target: <= 0.5 ms median). A baseline in the same run (the same
//! scenario's right-hand side evaluated once per output sample) puts the figure in
//! machine-independent terms.

use criterion::{criterion_group, criterion_main, Criterion};
use impactometer::model::{ClosedValve, Model};
use impactometer::rig::{Impact, Rig};
use impactometer::simulate::{self, Scenario};
use std::hint::black_box;

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("simulate");
    for (name, mass, h) in [
        ("30kg_0.2m", 30.0, 0.2),
        ("55kg_0.5m", 55.0, 0.5),
        ("10kg_0.05m", 10.0, 0.05),
    ] {
        let s = Scenario::new(Impact::with_drop_height(mass, h));
        g.bench_function(format!("150ms_50kHz_{name}"), |b| {
            b.iter(|| simulate::simulate(black_box(&s)).expect("simulates"))
        });
    }
    // Baseline: 7501 evaluations of the model, the cost of merely computing the channels.
    let rig = Rig::default();
    let model = Model::new(&rig, 30.0, 2.0, &ClosedValve);
    let y0 = model.initial_state().expect("initial state");
    let act = model.initial_active(&y0);
    g.bench_function("baseline_7501_model_evaluations", |b| {
        b.iter(|| {
            let mut acc = 0.0;
            for k in 0..7501 {
                let mut y = y0;
                y[0] = 1e-6 * k as f64;
                acc += model.evaluate(0.0, black_box(&y), &act).contact_force_n;
            }
            acc
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
