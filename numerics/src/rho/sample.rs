//! The sampled side of ρ: the largest ‖J(x)‖₂ found at points of the box (a grid, or seeded
//! random points when the grid does not fit, then a pattern search from the best points). Every
//! value is ‖J‖₂ at a point of the box, so the maximum is a lower bound of ρ, up to the rounding
//! of J's evaluation and of the norm (the rigorous lower bound is made from the best point in
//! `bound`).

use super::CLOSE_RTOL;
use crate::expr::Jacobian;
use crate::rng::SplitMix64;

/// Points of the grid or of the random sample.
pub(super) const BUDGET: usize = 20_000;

/// The best point found and how.
pub(super) struct Sampled {
    /// max ‖J(x)‖₂ over the points evaluated.
    pub value: f64,
    /// Where.
    pub at: Vec<f64>,
    /// The sampling, in words.
    pub method: String,
}

/// ‖J‖₂ of the n×n row-major `j`: the square root of the largest eigenvalue of JᵀJ, found by
/// cyclic Jacobi rotations in `scratch` (n² long). Exact to round-off (relative error ~1e-15 for
/// the largest singular value), and without allocation. NaN if `j` has a non-finite entry
/// (f = x1^1000 overflows on the box).
pub(super) fn spectral_norm(j: &[f64], n: usize, scratch: &mut [f64]) -> f64 {
    if !j.iter().all(|v| v.is_finite()) {
        return f64::NAN;
    }
    let a = &mut scratch[..n * n];
    // A = JᵀJ, symmetric positive semi-definite.
    for r in 0..n {
        for c in r..n {
            let v: f64 = (0..n).map(|k| j[k * n + r] * j[k * n + c]).sum();
            a[r * n + c] = v;
            a[c * n + r] = v;
        }
    }
    for _sweep in 0..60 {
        let off: f64 = (0..n)
            .flat_map(|r| (r + 1..n).map(move |c| (r, c)))
            .map(|(r, c)| a[r * n + c] * a[r * n + c])
            .sum();
        let diag: f64 = (0..n).map(|r| a[r * n + r] * a[r * n + r]).sum();
        if off <= diag * 1e-32 || off == 0.0 {
            break;
        }
        for p in 0..n {
            for q in p + 1..n {
                let apq = a[p * n + q];
                if apq == 0.0 {
                    continue;
                }
                let tau = (a[q * n + q] - a[p * n + p]) / (2.0 * apq);
                let t = tau.signum() / (tau.abs() + (1.0 + tau * tau).sqrt());
                let t = if tau == 0.0 { 1.0 } else { t };
                let c = 1.0 / (1.0 + t * t).sqrt();
                let sn = t * c;
                // A ← RᵀAR with the rotation in the (p, q) plane.
                for k in 0..n {
                    let akp = a[k * n + p];
                    let akq = a[k * n + q];
                    a[k * n + p] = c * akp - sn * akq;
                    a[k * n + q] = sn * akp + c * akq;
                }
                for k in 0..n {
                    let apk = a[p * n + k];
                    let aqk = a[q * n + k];
                    a[p * n + k] = c * apk - sn * aqk;
                    a[q * n + k] = sn * apk + c * aqk;
                }
            }
        }
    }
    (0..n).map(|r| a[r * n + r]).fold(0.0f64, f64::max).sqrt()
}

/// ‖J v‖ after `iters` steps of the power iteration on JᵀJ from the unit vector `v` (left in
/// `v`): never above ‖J‖₂ (a Rayleigh quotient), O(n²) a step where the Jacobi rotations are
/// O(n³) a sweep. NaN for a non-finite J.
pub(super) fn power_norm(j: &[f64], n: usize, v: &mut [f64], w: &mut [f64], iters: usize) -> f64 {
    if !j.iter().all(|x| x.is_finite()) {
        return f64::NAN;
    }
    let mut sigma = 0.0;
    for _ in 0..iters.max(1) {
        // w = J v, then v = Jᵀ w / ‖Jᵀ w‖.
        for (r, wr) in w.iter_mut().enumerate().take(n) {
            *wr = (0..n).map(|c| j[r * n + c] * v[c]).sum();
        }
        sigma = w[..n].iter().map(|x| x * x).sum::<f64>().sqrt();
        for (c, vc) in v.iter_mut().enumerate().take(n) {
            *vc = (0..n).map(|r| j[r * n + c] * w[r]).sum();
        }
        let norm = v[..n].iter().map(|x| x * x).sum::<f64>().sqrt();
        if norm == 0.0 || !norm.is_finite() {
            break;
        }
        v[..n].iter_mut().for_each(|x| *x /= norm);
    }
    sigma
}

/// Sup of ‖J(x)‖₂ sampled over the box [lo, hi], stopping early once within [`CLOSE_RTOL`] of
/// the rigorous upper bound `upper`.
pub(super) fn sample(jac: &Jacobian, lo: &[f64], hi: &[f64], upper: f64) -> Sampled {
    let n = jac.dim();
    let per_axis = {
        let mut g = 3usize;
        while (g + 2).checked_pow(n as u32).is_some_and(|c| c <= BUDGET) {
            g += 2;
        }
        g
    };
    if per_axis.checked_pow(n as u32).is_some_and(|c| c <= BUDGET) {
        grid(jac, lo, hi, upper, per_axis)
    } else {
        random(jac, lo, hi, upper)
    }
}

/// Whether a sampled value is as close to the upper bound as the search tries to get.
fn closed(value: f64, upper: f64) -> bool {
    value >= upper / (1.0 + CLOSE_RTOL)
}

/// A per_axisⁿ grid, exact norms, and a pattern search from the 8 best points.
fn grid(jac: &Jacobian, lo: &[f64], hi: &[f64], upper: f64, per_axis: usize) -> Sampled {
    let n = jac.dim();
    let mut buf = vec![0.0; n * n];
    let mut scratch = vec![0.0; n * n];
    let mut norm_at = |x: &[f64]| {
        jac.eval(x, &mut buf);
        let v = spectral_norm(&buf, n, &mut scratch);
        if v.is_finite() { v } else { 0.0 }
    };
    let at = |idx: &[usize]| -> Vec<f64> {
        idx.iter()
            .enumerate()
            .map(|(d, &i)| lo[d] + (hi[d] - lo[d]) * i as f64 / (per_axis - 1) as f64)
            .collect()
    };
    let mut samples: Vec<(f64, Vec<f64>)> = Vec::new();
    let mut idx = vec![0usize; n];
    loop {
        let x = at(&idx);
        samples.push((norm_at(&x), x));
        let mut d = 0;
        while d < n {
            idx[d] += 1;
            if idx[d] < per_axis {
                break;
            }
            idx[d] = 0;
            d += 1;
        }
        if d == n {
            break;
        }
    }
    let step: Vec<f64> = (0..n)
        .map(|d| (hi[d] - lo[d]) / (per_axis.max(2) - 1) as f64)
        .collect();
    let (value, at) = pattern_search(samples, 8, lo, hi, &step, upper, usize::MAX, &mut norm_at);
    Sampled {
        value,
        at,
        method: format!("estimate: {per_axis}^{n} grid over the box, then pattern search"),
    }
}

/// Seeded random points screened with a few power-iteration steps, a pattern search with
/// warm-started power iterations, exact norm at the best point. The number of points and of
/// search steps shrinks with n² so that the work stays near that of n = 16 (a grid does not fit
/// for n ≥ 10).
fn random(jac: &Jacobian, lo: &[f64], hi: &[f64], upper: f64) -> Sampled {
    let n = jac.dim();
    let scale = (16.0 * 16.0 / (n * n) as f64).min(1.0);
    let points = ((BUDGET as f64 * scale) as usize).max(200);
    let mut rng = SplitMix64::new(0x5EED);
    let start: Vec<f64> = {
        let v: Vec<f64> = (0..n).map(|_| rng.uniform(0.5, 1.5)).collect();
        let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt();
        v.iter().map(|x| x / norm).collect()
    };
    let mut buf = vec![0.0; n * n];
    let (mut v, mut w) = (start.clone(), vec![0.0; n]);
    let mut screen = |x: &[f64], iters: usize, warm: bool| {
        jac.eval(x, &mut buf);
        if !warm {
            v.copy_from_slice(&start);
        }
        let s = power_norm(&buf, n, &mut v, &mut w, iters);
        if s.is_finite() { s } else { 0.0 }
    };
    let mut samples: Vec<(f64, Vec<f64>)> = Vec::with_capacity(points);
    for _ in 0..points {
        let x: Vec<f64> = (0..n).map(|d| rng.uniform(lo[d], hi[d])).collect();
        samples.push((screen(&x, 12, false), x));
    }
    let step: Vec<f64> = (0..n).map(|d| (hi[d] - lo[d]) / 8.0).collect();
    let evals = ((200_000.0 * scale) as usize).max(2_000);
    let (_, at) = pattern_search(samples, 4, lo, hi, &step, upper, evals, &mut |x| {
        screen(x, 6, true)
    });
    let mut scratch = vec![0.0; n * n];
    jac.eval(&at, &mut buf);
    let exact = spectral_norm(&buf, n, &mut scratch);
    Sampled {
        value: if exact.is_finite() { exact } else { 0.0 },
        at,
        method: format!("estimate: {points} seeded random points in the box, then pattern search"),
    }
}

/// Coordinate steps of ±`step` from the `starts` best samples, halved when nothing improves,
/// clamped to the box; at most `evals` evaluations of `norm_at` in all. The best value and its
/// point.
#[allow(clippy::too_many_arguments)]
fn pattern_search(
    mut samples: Vec<(f64, Vec<f64>)>,
    starts: usize,
    lo: &[f64],
    hi: &[f64],
    step0: &[f64],
    upper: f64,
    evals: usize,
    norm_at: &mut dyn FnMut(&[f64]) -> f64,
) -> (f64, Vec<f64>) {
    let n = lo.len();
    samples.sort_by(|a, b| b.0.total_cmp(&a.0));
    samples.truncate(starts);
    let (mut best, mut best_at) = samples
        .first()
        .map_or((0.0, lo.to_vec()), |s| (s.0, s.1.clone()));
    let floor: Vec<f64> = (0..n).map(|d| (hi[d] - lo[d]).max(1.0) * 1e-12).collect();
    let mut left = evals;
    for (mut value, mut x) in samples {
        let mut step = step0.to_vec();
        for _ in 0..20_000 {
            if closed(best.max(value), upper) || left < 2 * n {
                break;
            }
            let mut improved = false;
            for d in 0..n {
                for dir in [1.0, -1.0] {
                    let mut y = x.clone();
                    y[d] = (y[d] + dir * step[d]).clamp(lo[d], hi[d]);
                    let v = norm_at(&y);
                    left -= 1;
                    if v > value {
                        value = v;
                        x = y;
                        improved = true;
                    }
                }
            }
            if !improved {
                step.iter_mut().for_each(|s| *s *= 0.5);
                if step.iter().zip(&floor).all(|(s, f)| s < f) {
                    break;
                }
            }
        }
        if value > best {
            best = value;
            best_at = x;
        }
    }
    (best, best_at)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::DMatrix;

    #[test]
    fn spectral_norm_matches_an_svd() {
        let mut rng = SplitMix64::new(7);
        for n in 1..=9 {
            for trial in 0..50 {
                let mut j: Vec<f64> = (0..n * n).map(|_| rng.uniform(-3.0, 3.0)).collect();
                if trial == 0 {
                    // Rank one and a zero matrix: degenerate spectra.
                    let u: Vec<f64> = (0..n).map(|_| rng.uniform(-1.0, 1.0)).collect();
                    j = (0..n * n).map(|k| u[k / n] * u[k % n]).collect();
                } else if trial == 1 {
                    j.fill(0.0);
                }
                let want = DMatrix::from_row_slice(n, n, &j)
                    .svd(false, false)
                    .singular_values
                    .max();
                let mut scratch = vec![0.0; n * n];
                let got = spectral_norm(&j, n, &mut scratch);
                assert!(
                    (got - want).abs() <= 1e-12 * want.max(1e-300),
                    "n = {n}, trial {trial}: {got} vs {want}"
                );
                let mut v = vec![1.0 / (n as f64).sqrt(); n];
                let mut w = vec![0.0; n];
                let p = power_norm(&j, n, &mut v, &mut w, 500);
                assert!(p <= want * (1.0 + 1e-12), "n = {n}: {p} above {want}");
            }
        }
        let mut scratch = [0.0; 4];
        assert!(spectral_norm(&[1.0, f64::INFINITY, 0.0, 1.0], 2, &mut scratch).is_nan());
    }
}
