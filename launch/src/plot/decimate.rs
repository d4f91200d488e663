//! Thinning a series for drawing without losing what the eye must see: per pixel column the
//! first, the smallest, the largest and the last point, in time order (the "M4" rule). A line
//! through them covers exactly the pixels the full series covers, so a spike of one grid point
//! or the fall to 1e-11 inside a column of width 0.01 s stays on the figure. Dropping every
//! k-th point would not: near T the grid has steps of 1e-13 s.

/// `(x, y)` points, in drawing coordinates (already log10 on a log axis).
pub type Pts = Vec<(f64, f64)>;

/// M4 thinning of one connected segment to `columns` pixel columns over `[x0, x1]`.
pub fn m4(seg: &[(f64, f64)], x0: f64, x1: f64, columns: usize) -> Pts {
    if seg.len() <= 4 * columns.max(1) || x1 <= x0 {
        return seg.to_vec();
    }
    let w = columns as f64 / (x1 - x0);
    let col = |x: f64| ((x - x0) * w).floor() as i64;
    let mut out = Vec::with_capacity(4 * columns + 4);
    let mut i = 0;
    while i < seg.len() {
        let c = col(seg[i].0);
        let start = i;
        let (mut lo, mut hi) = (i, i);
        while i < seg.len() && col(seg[i].0) == c {
            if seg[i].1 < seg[lo].1 {
                lo = i;
            }
            if seg[i].1 > seg[hi].1 {
                hi = i;
            }
            i += 1;
        }
        let end = i - 1;
        let mut keep = [start, lo, hi, end];
        keep.sort_unstable();
        let mut last = usize::MAX;
        for k in keep {
            if k != last {
                out.push(seg[k]);
                last = k;
            }
        }
    }
    out
}

/// Splits `(x, f(y))` into the connected runs where `f` gives a finite value; returns the runs
/// and how many points were left out.
pub fn segments(xs: &[f64], ys: &[f64], f: impl Fn(f64) -> Option<f64>) -> (Vec<Pts>, usize) {
    let mut out: Vec<Pts> = Vec::new();
    let mut cur: Pts = Vec::new();
    let mut dropped = 0;
    for (&x, &y) in xs.iter().zip(ys) {
        match f(y).filter(|v| v.is_finite()) {
            Some(v) if x.is_finite() => cur.push((x, v)),
            _ => {
                dropped += 1;
                if !cur.is_empty() {
                    out.push(std::mem::take(&mut cur));
                }
            }
        }
    }
    if !cur.is_empty() {
        out.push(cur);
    }
    (out, dropped)
}

/// log10 for a log axis; zeros and negative values cannot be drawn there.
pub fn log10_pos(y: f64) -> Option<f64> {
    (y > 0.0).then(|| y.log10())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keeps_the_extremes_of_every_column() {
        // 100 000 points in one unit; a single spike and a single dip must survive.
        let n = 100_000;
        let mut seg: Pts = (0..n)
            .map(|i| (i as f64 / n as f64, (i as f64 * 0.01).sin()))
            .collect();
        seg[31_415].1 = 50.0;
        seg[77_777].1 = -60.0;
        let out = m4(&seg, 0.0, 1.0, 500);
        assert!(out.len() <= 4 * 500);
        assert!(out.contains(&seg[31_415]));
        assert!(out.contains(&seg[77_777]));
        assert_eq!(out.first(), seg.first());
        assert_eq!(out.last(), seg.last());
        assert!(out.windows(2).all(|w| w[0].0 <= w[1].0), "time order kept");
        // Per column the drawn range equals the data's range.
        let col = |x: f64| (x * 500.0).floor() as i64;
        for c in [0, 157, 388, 499] {
            let range = |p: &Pts| {
                p.iter()
                    .filter(|q| col(q.0) == c)
                    .fold((f64::MAX, f64::MIN), |(a, b), q| (a.min(q.1), b.max(q.1)))
            };
            assert_eq!(range(&out), range(&seg));
        }
    }

    #[test]
    fn dense_steps_toward_t_keep_the_minimum() {
        // Geometric steps toward 3 as the clock makes them; E falls like (3 − t) to 1e-11.
        let seg: Pts = (0..20_000)
            .map(|k| {
                let t = 3.0 * (1.0 - (-(k as f64) * 0.00125).exp());
                (t, (3.0 - t).max(1e-11).log10())
            })
            .collect();
        let out = m4(&seg, 0.0, 10.0, 1000);
        let min = out.iter().map(|p| p.1).fold(f64::MAX, f64::min);
        let true_min = seg.iter().map(|p| p.1).fold(f64::MAX, f64::min);
        assert_eq!(min, true_min);
        assert!(out.len() < seg.len() / 4);
    }

    #[test]
    fn zeros_and_non_finite_values_split_the_line() {
        let xs = [0.0, 1.0, 2.0, 3.0, 4.0, 5.0];
        let ys = [0.0, 1e-3, 1e-2, 0.0, f64::NAN, 10.0];
        let (segs, dropped) = segments(&xs, &ys, log10_pos);
        assert_eq!(dropped, 3);
        assert_eq!(segs, vec![vec![(1.0, -3.0), (2.0, -2.0)], vec![(5.0, 1.0)]]);
    }
}

/// The parts of `segs` inside `lo ≤ x ≤ hi`, cut exactly at the bounds (plotters would pin
/// points outside the panel to its border, bending the line).
pub fn clip_x(segs: Vec<Pts>, lo: f64, hi: f64) -> Vec<Pts> {
    let mut out = Vec::new();
    let cut = |a: (f64, f64), b: (f64, f64), x: f64| {
        let f = (x - a.0) / (b.0 - a.0);
        (x, a.1 + (b.1 - a.1) * f)
    };
    for seg in segs {
        if seg.iter().all(|p| p.0 >= lo && p.0 <= hi) {
            out.push(seg);
            continue;
        }
        let mut cur: Pts = Vec::new();
        for (i, &p) in seg.iter().enumerate() {
            let inside = p.0 >= lo && p.0 <= hi;
            if i > 0 {
                let q = seg[i - 1];
                let q_in = q.0 >= lo && q.0 <= hi;
                if !q_in && inside {
                    cur.push(cut(q, p, if q.0 < lo { lo } else { hi }));
                } else if q_in && !inside {
                    cur.push(cut(q, p, if p.0 > hi { hi } else { lo }));
                    out.push(std::mem::take(&mut cur));
                }
            }
            if inside {
                cur.push(p);
            }
        }
        if !cur.is_empty() {
            out.push(cur);
        }
    }
    out
}

#[cfg(test)]
mod clip_tests {
    use super::*;

    #[test]
    fn clipping_cuts_at_the_bounds() {
        let segs = vec![vec![(0.0, 0.0), (1.0, 10.0), (2.0, 20.0), (3.0, 30.0)]];
        assert_eq!(
            clip_x(segs, 0.5, 2.5),
            vec![vec![(0.5, 5.0), (1.0, 10.0), (2.0, 20.0), (2.5, 25.0)]]
        );
    }
}
