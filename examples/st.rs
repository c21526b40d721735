use impactometer::rig::Rig;
use impactometer::strategy::{optimize, StrategyOptions};
fn main() {
    let rig = Rig::default();
    for (m, v, p) in [
        (30.0, 2.0, 100000.0),
        (50.0, 3.0, 20000.0),
        (10.0, 1.0, 400000.0),
        (55.0, 3.1, 100000.0),
    ] {
        let mut r = rig;
        r.initial_gauge_pressure_pa = p;
        let t0 = std::time::Instant::now();
        let rec = optimize(&r, m, v, &StrategyOptions::default()).unwrap();
        println!("{m} {v} {p}: {:?} {:.2} sp {:?} | closed {:.0} N stroke {:.3} | const {:.0} ({:.2}) stroke {:.3} | rt {:.0} ({:.2}) stroke {:.3} | {} | {:?}", rec.strategy, rec.best_constant_opening, rec.best_set_point_pa.map(|x| x.round()), rec.closed.peak_force_n, rec.closed.stroke_used_m, rec.constant_opening.peak_force_n, rec.constant_opening.reduction, rec.constant_opening.stroke_used_m, rec.real_time.peak_force_n, rec.real_time.reduction, rec.real_time.stroke_used_m, rec.note, t0.elapsed());
    }
}
