//! The samples the whitened waveform fit treats as missing in its Jacobian: those reading
//! across a jump of the model's force (see [`jumps`]), as whitened impulses.

use nalgebra::{DMatrix, DVector};

/// A whitened impulse over the fitted window: its first sample there and its values (1, then
/// the AR prediction-error filter's -a_k).
pub(super) type Impulse = (usize, Vec<f64>);

/// Where the model's force jumps: the fine samples `i` with `model[i]` exactly 0 and
/// `model[i + 1]` not. Each contact starts with a jump (the contact's damping times the
/// closing speed): at the impact, and again when the mass comes back onto the bumper after
/// the first peak. A second contact inside the window moves with the mass and velocity, so
/// their finite differences there are the jump over the difference's step: taken as
/// sensitivities, they made the velocity's information hundreds of times too large (its
/// sigma proportional to the step: 10x smaller at 1e-4, 10x larger at 1e-2) and steered the
/// steps. The samples reading across a jump (`Problem::gap`) are left out of the Jacobian
/// and the step's residual (projected off their impulses, as missing samples are in
/// generalised least squares); the cost still holds them, so the minimum still uses when the
/// second contact starts. With analog links the force is filtered and has no exact zeros
/// after contact: only the impact's own jump is found.
pub(super) fn jumps(model: &[f64]) -> impl Iterator<Item = usize> + '_ {
    model
        .windows(2)
        .enumerate()
        .filter(|(_, w)| w[0] == 0.0 && w[1] != 0.0)
        .map(|(i, _)| i)
}

/// The dot product of a gap impulse `g` (offset, values) with `x`.
pub(super) fn sdot(g: &Impulse, x: &[f64]) -> f64 {
    g.1.iter()
        .zip(&x[g.0.min(x.len())..])
        .map(|(a, b)| a * b)
        .sum()
}

/// The dot product of two gap impulses.
fn sparse_dot(a: &Impulse, b: &Impulse) -> f64 {
    let (lo, hi) = (a.0.max(b.0), (a.0 + a.1.len()).min(b.0 + b.1.len()));
    (lo..hi).map(|t| a.1[t - a.0] * b.1[t - b.0]).sum()
}

/// `x` less its least-squares projection on the gap impulses `gs`.
pub(super) fn project_out(gs: &[Impulse], x: &mut [f64]) {
    if gs.is_empty() {
        return;
    }
    let k = gs.len();
    let e = DMatrix::<f64>::from_fn(k, k, |i, j| sparse_dot(&gs[i], &gs[j]));
    let d = DVector::<f64>::from_fn(k, |i, _| sdot(&gs[i], x));
    let Some(c) = e.cholesky().map(|ch| ch.solve(&d)) else {
        return;
    };
    for (q, (off, v)) in gs.iter().enumerate() {
        for (xi, val) in x.iter_mut().skip(*off).zip(v) {
            *xi -= c[q] * val;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_jumps_are_where_an_exact_zero_gives_way_to_a_force() {
        // Before contact, the impact's jump, a smooth fall to 0 (a kink), a second contact.
        let m = [0.0, 0.0, 500.0, 400.0, 100.0, 0.0, 0.0, 150.0, 160.0];
        assert_eq!(jumps(&m).collect::<Vec<_>>(), vec![1, 6]);
        let smooth: Vec<f64> = (0..50).map(|i| (i as f64 * 0.1).sin() + 2.0).collect();
        assert_eq!(jumps(&smooth).count(), 0);
    }

    #[test]
    fn projecting_off_impulses_leaves_a_residual_orthogonal_to_them_and_the_rest_alone() {
        let a = [0.6, -0.2];
        let imp = |off: usize| -> Impulse { (off, vec![1.0, -a[0], -a[1]]) };
        let gs = vec![imp(3), imp(4)];
        let mut x: Vec<f64> = (0..12).map(|i| ((i * 7 % 5) as f64) - 1.5).collect();
        let before = x.clone();
        project_out(&gs, &mut x);
        for g in &gs {
            assert!(sdot(g, &x).abs() < 1e-12, "{x:?}");
        }
        // Only the impulses' support moves.
        for i in (0..3).chain(7..12) {
            assert_eq!(x[i], before[i]);
        }
        // Projecting again changes nothing (a projector).
        let once = x.clone();
        project_out(&gs, &mut x);
        for (p, q) in x.iter().zip(&once) {
            assert!((p - q).abs() < 1e-12);
        }
        // An impulse cut by the window's end still projects.
        let mut y = vec![1.0; 5];
        project_out(&[(4, vec![1.0])], &mut y);
        assert_eq!(y, vec![1.0, 1.0, 1.0, 1.0, 0.0]);
    }
}
