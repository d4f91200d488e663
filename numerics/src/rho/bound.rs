//! The rigorous side of ρ: an upper bound of sup ‖J(x)‖₂ over the box from interval enclosures
//! of the Jacobian's entries, refined by bisecting the box, and a rigorous lower bound at a point.
//!
//! For an interval matrix [J] (every J(x), x in the box, lies in it entrywise) two bounds hold
//! for every member J and the smaller is taken:
//! - magnitude: ‖J‖₂ ≤ ‖|J|‖₂ ≤ ‖M‖₂ with M the entrywise magnitudes, and for the non-negative M,
//!   ‖M‖₂² = ρ(MᵀM) ≤ max_i (MᵀMv)_i / v_i for any positive v (Collatz–Wielandt), computed with
//!   upward rounding from a power-iteration v. Exact when the entries do not cancel (one entry a
//!   row, as in the paper's f), but it cannot see cancellation (a rotation has ‖J‖₂ = 1, ‖|J|‖₂
//!   up to √2);
//! - midpoint-radius: ‖J‖₂ ≤ ‖C‖₂ + ‖R‖₂ with [J] ⊆ [C − R, C + R]; ‖R‖₂ as above, ‖C‖₂ from an
//!   approximate SVD C ≈ UΣVᵀ: E = UᵀCV is enclosed in intervals, and ‖C‖₂ ≤ ‖|E|‖₂ /
//!   (σmin(U)·σmin(V)) with σmin(U)² ≥ 1 − ‖UᵀU − I‖₂ (also enclosed). This one tends to ρ as
//!   the boxes shrink.
//!
//! The refinement keeps the sub-boxes in a max-heap by bound, bisects the worst along its widest
//! coordinate that the Jacobian reads, and evaluates the centre of each box it splits (raising
//! the lower bound), until the worst bound is within [`super::CLOSE_RTOL`] of the lower bound or
//! a budget of boxes, which shrinks with n³, is spent.

use super::CLOSE_RTOL;
use super::sample::power_norm;
use crate::expr::Jacobian;
use crate::interval::{Interval, add_down, add_up, mul_down, mul_up};
use nalgebra::DMatrix;
use std::cmp::Ordering;
use std::collections::BinaryHeap;

fn up(v: f64) -> f64 {
    v.next_up()
}

/// Sum of products of non-negative numbers, rounded up.
fn dot_up(a: impl Iterator<Item = (f64, f64)>) -> f64 {
    a.fold(0.0, |s, (x, y)| add_up(s, mul_up(x, y)))
}

/// Rigorous upper bound of ‖M‖₂ for the n×n row-major non-negative `m` (upper bounds of the
/// magnitudes), by Collatz–Wielandt on MᵀM.
pub(super) fn nonneg_norm_upper(m: &[f64], n: usize) -> f64 {
    if m.iter().any(|v| !v.is_finite()) {
        return f64::INFINITY;
    }
    let mut v = vec![1.0; n];
    let mut w = vec![0.0; n];
    for _ in 0..40 {
        for (r, wr) in w.iter_mut().enumerate() {
            *wr = (0..n).map(|c| m[r * n + c] * v[c]).sum();
        }
        for (c, vc) in v.iter_mut().enumerate() {
            *vc = (0..n).map(|r| m[r * n + c] * w[r]).sum();
        }
        let top = v.iter().copied().fold(0.0, f64::max);
        if top == 0.0 || !top.is_finite() {
            return if top == 0.0 { 0.0 } else { f64::INFINITY };
        }
        // The floor keeps decaying components out of the subnormals, where each operation
        // costs a hundred times more.
        v.iter_mut().for_each(|x| *x = (*x / top).max(1e-20));
    }
    // Any positive v gives a bound; the floor keeps it positive where the iteration left zeros.
    v.iter_mut().for_each(|x| *x = x.max(1e-3));
    for (r, wr) in w.iter_mut().enumerate() {
        *wr = dot_up((0..n).map(|c| (m[r * n + c], v[c])));
    }
    let lambda = (0..n)
        .map(|c| up(dot_up((0..n).map(|r| (m[r * n + c], w[r]))) / v[c]))
        .fold(0.0, f64::max);
    up(lambda.sqrt())
}

/// Encloses Σ_k a_k·b_k for intervals a_k and points b_k (the hot loop of the midpoint-radius
/// bound: two products a term rather than the four of a general interval product).
fn dot_interval(a: impl Iterator<Item = (Interval, f64)>) -> Interval {
    let (lo, hi) = a.fold((0.0f64, 0.0f64), |(lo, hi), (x, y)| {
        let (p, q) = if y >= 0.0 {
            (mul_down(x.lo, y), mul_up(x.hi, y))
        } else {
            (mul_down(x.hi, y), mul_up(x.lo, y))
        };
        (add_down(lo, p), add_up(hi, q))
    });
    Interval::new(lo, hi)
}

/// Encloses Σ_k a_k·b_k for points.
fn dot_points(a: impl Iterator<Item = (f64, f64)>) -> Interval {
    let (lo, hi) = a.fold((0.0f64, 0.0f64), |(lo, hi), (x, y)| {
        (add_down(lo, mul_down(x, y)), add_up(hi, mul_up(x, y)))
    });
    Interval::new(lo, hi)
}

/// A lower bound of σmin(U) for the n×n row-major `u`, from ‖UᵀU − I‖₂ (0 if that reaches 1).
fn sigma_min_lower(u: &[f64], n: usize) -> f64 {
    let mut g = vec![0.0; n * n];
    for i in 0..n {
        for j in 0..n {
            let e = dot_points((0..n).map(|k| (u[k * n + i], u[k * n + j])));
            let e = if i == j { e - Interval::point(1.0) } else { e };
            g[i * n + j] = e.mag();
        }
    }
    let d = nonneg_norm_upper(&g, n);
    if d >= 1.0 {
        return 0.0;
    }
    // √(1 − d) rounded down.
    (1.0 - d).next_down().sqrt().next_down().max(0.0)
}

/// Rigorous upper bound of ‖C‖₂ for the point matrix C (n×n, row-major).
pub(super) fn point_norm_upper(c: &[f64], n: usize) -> f64 {
    if c.iter().any(|v| !v.is_finite()) {
        return f64::INFINITY;
    }
    let svd = DMatrix::from_row_slice(n, n, c).svd(true, true);
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return nonneg_norm_upper(&c.iter().map(|x| x.abs()).collect::<Vec<_>>(), n);
    };
    // Row-major copies of U and V.
    let u: Vec<f64> = (0..n * n).map(|k| u[(k / n, k % n)]).collect();
    let v: Vec<f64> = (0..n * n).map(|k| v_t[(k % n, k / n)]).collect();
    // T = Uᵀ C, then E = T V, enclosed.
    let mut t = vec![Interval::point(0.0); n * n];
    for i in 0..n {
        for j in 0..n {
            t[i * n + j] = dot_points((0..n).map(|k| (u[k * n + i], c[k * n + j])));
        }
    }
    let mut e = vec![0.0; n * n];
    for i in 0..n {
        for j in 0..n {
            e[i * n + j] = dot_interval((0..n).map(|k| (t[i * n + k], v[k * n + j]))).mag();
        }
    }
    let denom = sigma_min_lower(&u, n) * sigma_min_lower(&v, n);
    let denom = denom.next_down();
    if denom <= 0.0 {
        return f64::INFINITY;
    }
    up(nonneg_norm_upper(&e, n) / denom)
}

/// Rigorous upper bound of ‖J‖₂ over every J in the interval matrix `j`; the midpoint-radius
/// bound only when the magnitude bound is above `enough`.
pub(super) fn interval_norm_upper(j: &[Interval], n: usize, enough: f64) -> f64 {
    let mag: Vec<f64> = j.iter().map(|x| x.mag()).collect();
    let by_mag = nonneg_norm_upper(&mag, n);
    if by_mag <= enough {
        return by_mag;
    }
    let (c, r): (Vec<f64>, Vec<f64>) = j.iter().map(|x| x.mid_rad()).unzip();
    if r.iter().any(|x| !x.is_finite()) {
        return by_mag;
    }
    let by_mid = up(point_norm_upper(&c, n) + nonneg_norm_upper(&r, n));
    by_mag.min(by_mid)
}

/// Rigorous lower bound of ‖J(x)‖₂: ‖J v‖/‖v‖ for the approximate top right singular vector v,
/// with J(x) enclosed in intervals. 0 where J(x) is not finite.
pub(super) fn lower_at(jac: &Jacobian, x: &[f64]) -> f64 {
    let n = jac.dim();
    let xi: Vec<Interval> = x.iter().map(|&v| Interval::point(v)).collect();
    let mut j = vec![Interval::point(0.0); n * n];
    jac.eval_interval(&xi, &mut j);
    if j.iter().any(|e| !e.lo.is_finite() || !e.hi.is_finite()) {
        return 0.0;
    }
    let c: Vec<f64> = j.iter().map(|e| e.mid_rad().0).collect();
    let mut v = vec![1.0 / (n as f64).sqrt(); n];
    let mut w = vec![0.0; n];
    power_norm(&c, n, &mut v, &mut w, 200);
    let jv_sq = (0..n).fold(Interval::point(0.0), |s, r| {
        let row = dot_interval((0..n).map(|k| (j[r * n + k], v[k])));
        s + Interval::point(row.mig()).sqr()
    });
    let v_sq = v
        .iter()
        .fold(Interval::point(0.0), |s, &x| s + Interval::point(x).sqr());
    let num = jv_sq.sqrt().lo;
    let den = v_sq.sqrt().hi;
    if den > 0.0 {
        (num / den).next_down().max(0.0)
    } else {
        0.0
    }
}

/// The result of the bisection.
pub(super) struct Refined {
    /// Rigorous upper bound (infinite if no finite one was found).
    pub upper: f64,
    /// Rigorous lower bound and where it holds.
    pub lower: (f64, Vec<f64>),
    /// Largest approximate ‖J‖₂ at the box centres evaluated.
    pub sampled: (f64, Vec<f64>),
    /// Sub-boxes whose enclosure was evaluated, the whole box included.
    pub boxes: usize,
    /// Whether the bounds met within the tolerance.
    pub closed: bool,
}

struct Node {
    upper: f64,
    cell: Vec<Interval>,
}

impl PartialEq for Node {
    fn eq(&self, other: &Self) -> bool {
        self.upper.total_cmp(&other.upper) == Ordering::Equal
    }
}
impl Eq for Node {}
impl PartialOrd for Node {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for Node {
    fn cmp(&self, other: &Self) -> Ordering {
        self.upper.total_cmp(&other.upper)
    }
}

/// Sub-boxes the refinement may evaluate for an n×n Jacobian: the work of some 250 boxes at n = 16.
pub(super) fn box_budget(n: usize) -> usize {
    (1_000_000 / (n * n * n).max(1)).clamp(8, 2_000)
}

/// Bisects the box `root` until the bounds meet or `max_boxes` enclosures are spent, starting
/// from the rigorous lower bound `lower` at its point.
pub(super) fn refine(
    jac: &Jacobian,
    root: &[Interval],
    lower: (f64, Vec<f64>),
    max_boxes: usize,
) -> Refined {
    let n = jac.dim();
    let reads = jac.reads();
    let mut scratch = vec![Interval::point(0.0); n * n];
    let mut lower = lower;
    let mut sampled = (0.0, Vec::new());
    let mut boxes = 0usize;
    let mut enclose = |cell: &[Interval], enough: f64, boxes: &mut usize| {
        *boxes += 1;
        jac.eval_interval(cell, &mut scratch);
        interval_norm_upper(&scratch, n, enough)
    };
    let enough = |lo: f64| lo * (1.0 + CLOSE_RTOL);
    let mut heap = BinaryHeap::new();
    heap.push(Node {
        upper: enclose(root, enough(lower.0), &mut boxes),
        cell: root.to_vec(),
    });
    let (mut buf, mut v, mut w) = (vec![0.0; n * n], vec![0.0; n], vec![0.0; n]);
    let closed = loop {
        let Some(top) = heap.peek() else {
            break true;
        };
        if top.upper <= enough(lower.0) {
            break true;
        }
        if boxes + 2 > max_boxes {
            break false;
        }
        // Widest coordinate, relative to the whole box, among those the Jacobian reads.
        let split = (0..n)
            .filter(|&d| reads[d] && top.cell[d].width() > 0.0)
            .max_by(|&a, &b| {
                let rel = |d: usize| top.cell[d].width() / root[d].width().max(f64::MIN_POSITIVE);
                rel(a).total_cmp(&rel(b))
            });
        let Some(d) = split else {
            break false;
        };
        let Some(node) = heap.pop() else {
            break false;
        };
        let centre: Vec<f64> = node.cell.iter().map(|c| c.mid_rad().0).collect();
        jac.eval(&centre, &mut buf);
        v.iter_mut().for_each(|x| *x = 1.0 / (n as f64).sqrt());
        let s = power_norm(&buf, n, &mut v, &mut w, 60);
        if s.is_finite() && s > sampled.0 {
            sampled = (s, centre.clone());
            let l = lower_at(jac, &centre);
            if l > lower.0 {
                lower = (l, centre);
            }
        }
        let (a, b) = node.cell[d].bisect();
        for half in [a, b] {
            let mut cell = node.cell.clone();
            cell[d] = half;
            let upper = enclose(&cell, enough(lower.0), &mut boxes);
            heap.push(Node { upper, cell });
        }
    };
    Refined {
        upper: heap.peek().map_or(0.0, |t| t.upper),
        lower,
        sampled,
        boxes,
        closed,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;

    fn svd_norm(m: &[f64], n: usize) -> f64 {
        DMatrix::from_row_slice(n, n, m)
            .svd(false, false)
            .singular_values
            .max()
    }

    #[test]
    fn norm_bounds_are_above_the_norm_and_close_to_it() {
        let mut rng = SplitMix64::new(3);
        for n in [1, 2, 3, 7, 16] {
            for _ in 0..20 {
                let c: Vec<f64> = (0..n * n).map(|_| rng.uniform(-2.0, 2.0)).collect();
                let want = svd_norm(&c, n);
                let got = point_norm_upper(&c, n);
                // `want` is itself rounded: a proven bound may sit an ulp below it.
                assert!(
                    got >= want * (1.0 - 1e-14) && got <= want * (1.0 + 1e-12),
                    "n = {n}: {got} vs {want}"
                );
                let mag: Vec<f64> = c.iter().map(|x| x.abs()).collect();
                let m = nonneg_norm_upper(&mag, n);
                let want_mag = svd_norm(&mag, n);
                assert!(
                    m >= want_mag * (1.0 - 1e-14) && m <= want_mag * (1.0 + 1e-6),
                    "{m} vs {want_mag}"
                );
            }
        }
    }
}
