//! The grid points of one segment of the run, in order and one at a time.
//!
//! A segment (the prescribed protocol before T, or a stretch of constant c) has "natural" points
//! spaced uniformly in stiffness time S, each computed from its index: closed form when S is
//! linear in t, a Newton solve of S(τ) = S_k before T. The segment restarts at every disturbance
//! onset in it, with small steps that grow as the observer transient decays. The natural points
//! are then merged with the points the grid must contain (checkpoints, onsets, T), a natural point
//! nearly on an inserted one yielding to it, and with the link instants (docs/model.md §10.3),
//! which never merge with anything but a natural point unless equal as doubles. Every stage holds
//! at most one point back, so a segment costs O(its restarts and inserts) memory however many
//! points it has.

use std::iter::Peekable;

/// A grid point before it becomes a clock entry.
#[derive(Debug, Clone, Copy)]
pub(super) struct Point {
    pub t: f64,
    /// Remaining time t0 + T − t, kept separately before T: near T it is many orders of magnitude
    /// below t and cannot be recovered from t by subtraction.
    pub r: Option<f64>,
}

/// How the step grows in stiffness time after a restart.
#[derive(Debug, Clone, Copy)]
pub(super) struct Ramp {
    /// The first step in S.
    pub z0: f64,
    /// The step in S once the transient has decayed.
    pub z_stab: f64,
    /// The scheme's order + 1.
    pub power: f64,
}

impl Ramp {
    /// Stiffness time after k steps from a restart, for real k: dS/dk = min(z_stab, z0·e^{S/p}),
    /// so the per-step error z^p·e^{−S} of the decaying stiff mode stays level while it decays.
    fn s_after(&self, k: f64, ramped: bool) -> f64 {
        if !ramped || self.z0 >= self.z_stab {
            return k * self.z_stab;
        }
        let p = self.power;
        let k_r = p * (1.0 - self.z0 / self.z_stab) / self.z0;
        if k <= k_r {
            -p * (-self.z0 * k / p).ln_1p()
        } else {
            p * (self.z_stab / self.z0).ln() + (k - k_r) * self.z_stab
        }
    }
}

/// Where a segment's natural points lie.
#[derive(Debug, Clone, Copy)]
pub(super) enum Law {
    /// Prescribed protocol before T: S(τ) = a·T·(1 − e^{−τ}) + b·τ relative to the segment's
    /// origin, with τ = ln(T/r).
    PreT {
        a: f64,
        b: f64,
        t_prescribed: f64,
        /// The segment's first point (t0).
        origin: Point,
        /// Fixed step in τ instead of the derived ones.
        fixed_dtau: Option<f64>,
    },
    /// Constant c: S linear in t.
    Linear {
        /// dS/dt.
        rate: f64,
        /// Fixed step in t instead of the derived ones.
        fixed_dt: Option<f64>,
    },
}

/// The running state of one stretch from a restart to the next restart or the segment's end.
#[derive(Debug, Clone, Copy)]
enum Stretch {
    PreT {
        tau_a: f64,
        tau_prev: f64,
        s_a: f64,
        s_b: f64,
        tau_end: f64,
    },
    Linear {
        t_a: f64,
        t_b: f64,
    },
}

impl Law {
    /// The order of the grid: −r before T (exact near T), t otherwise.
    fn key(&self, p: &Point) -> f64 {
        match self {
            Law::PreT { .. } => p.r.map_or(p.t, |r| -r),
            Law::Linear { .. } => p.t,
        }
    }

    fn tau_of(t_prescribed: f64, r: f64) -> f64 {
        (t_prescribed / r).ln()
    }

    fn s_of_tau(a: f64, b: f64, t_prescribed: f64, tau: f64) -> f64 {
        a * t_prescribed * -(-tau).exp_m1() + b * tau
    }

    /// The stretch from `from` up to `to` (`to_is_end`: the segment's end, not a restart).
    fn open(&self, from: &Point, to: &Point, to_is_end: bool) -> Stretch {
        match *self {
            Law::PreT {
                a, b, t_prescribed, ..
            } => {
                // Before T every point has its r; the fallbacks are never used.
                let tau_a = Self::tau_of(t_prescribed, from.r.unwrap_or(1.0));
                let fallback = if to_is_end { f64::MIN_POSITIVE } else { 1.0 };
                let tau_end = Self::tau_of(t_prescribed, to.r.unwrap_or(fallback));
                Stretch::PreT {
                    tau_a,
                    tau_prev: tau_a,
                    s_a: Self::s_of_tau(a, b, t_prescribed, tau_a),
                    s_b: Self::s_of_tau(a, b, t_prescribed, tau_end),
                    tau_end,
                }
            }
            Law::Linear { .. } => Stretch::Linear {
                t_a: from.t,
                t_b: to.t,
            },
        }
    }

    /// Natural point k ≥ 1 of the stretch, or `None` once it would reach the stretch's end.
    fn point(&self, st: &mut Stretch, ramp: &Ramp, ramped: bool, k: u64) -> Option<Point> {
        match (*self, st) {
            (
                Law::PreT {
                    a,
                    b,
                    t_prescribed,
                    origin,
                    fixed_dtau,
                },
                Stretch::PreT {
                    tau_a,
                    tau_prev,
                    s_a,
                    s_b,
                    tau_end,
                },
            ) => {
                let tau = match fixed_dtau {
                    Some(d) => *tau_a + k as f64 * d,
                    None => {
                        let target = *s_a + ramp.s_after(k as f64, ramped);
                        if target >= *s_b {
                            return None;
                        }
                        solve_tau(target, *tau_prev, *tau_end, a, b, t_prescribed)
                    }
                };
                if tau >= *tau_end - 1e-12 {
                    return None;
                }
                let r = t_prescribed * (-tau).exp();
                *tau_prev = tau;
                Some(Point {
                    t: origin.t + (origin.r.unwrap_or(0.0) - r),
                    r: Some(r),
                })
            }
            (Law::Linear { rate, fixed_dt }, Stretch::Linear { t_a, t_b }) => {
                let t = match fixed_dt {
                    Some(d) => *t_a + k as f64 * d,
                    None => *t_a + ramp.s_after(k as f64, ramped) / rate,
                };
                if t >= *t_b - 1e-12 * (*t_b - *t_a) {
                    return None;
                }
                Some(Point { t, r: None })
            }
            // A stretch is always opened by its own law.
            _ => None,
        }
    }
}

/// S(τ) = target by Newton from the left; S is increasing and concave, so the iterates rise
/// monotonically to the root.
fn solve_tau(target: f64, mut tau: f64, tau_hi: f64, a: f64, b: f64, t_prescribed: f64) -> f64 {
    let a_t = a * t_prescribed;
    for _ in 0..100 {
        let f = Law::s_of_tau(a, b, t_prescribed, tau) - target;
        let df = a_t * (-tau).exp() + b;
        let step = f / df;
        let next = (tau - step).min(tau_hi);
        if (next - tau).abs() <= 1e-15 * tau.abs().max(1.0) {
            return next;
        }
        tau = next;
    }
    tau
}

/// One segment of the run: [first start, end], restarting at every further start.
#[derive(Debug, Clone)]
pub(super) struct Segment {
    pub law: Law,
    pub ramp: Ramp,
    /// The segment's first point and its restarts, each with whether the steps after it ramp
    /// up. Empty for a segment that is its end point alone.
    pub starts: Vec<(Point, bool)>,
    pub end: Point,
    /// Points the grid must contain, in any order.
    pub inserts: Vec<Point>,
    /// Link instants the grid must land on exactly, in any order.
    pub links: Vec<Point>,
}

/// Where a point of the merged grid comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Source {
    /// A point of a stretch; yields to anything inserted nearby.
    Natural,
    /// A segment's start, restart or end.
    Bound,
    /// A checkpoint, onset or T.
    Insert,
    /// A link instant.
    Link,
}

/// The natural points of a segment: each start, the points of its stretch, and the end.
#[derive(Debug, Clone)]
struct Natural {
    law: Law,
    ramp: Ramp,
    starts: Vec<(Point, bool)>,
    end: Option<Point>,
    /// Index of the next start.
    w: usize,
    /// The open stretch, whether it ramps, and the index of its next point.
    open: Option<(Stretch, bool, u64)>,
}

impl Iterator for Natural {
    type Item = (Point, Source);

    fn next(&mut self) -> Option<(Point, Source)> {
        if let Some((st, ramped, k)) = &mut self.open {
            if let Some(p) = self.law.point(st, &self.ramp, *ramped, *k) {
                *k += 1;
                return Some((p, Source::Natural));
            }
            self.open = None;
        }
        if let Some(&(from, ramped)) = self.starts.get(self.w) {
            self.w += 1;
            let (to, to_is_end) = match self.starts.get(self.w) {
                Some(next) => (next.0, false),
                None => (self.end.unwrap_or(from), true),
            };
            self.open = Some((self.law.open(&from, &to, to_is_end), ramped, 1));
            return Some((from, Source::Bound));
        }
        self.end.take().map(|p| (p, Source::Bound))
    }
}

/// A segment's points in order: the natural points merged with the inserted ones.
#[derive(Debug, Clone)]
pub(super) struct SegmentGrid {
    law: Law,
    natural: Peekable<Natural>,
    /// Checkpoints, onsets and link instants, sorted by key; the next one is
    /// `inserts[next_insert]`.
    inserts: Vec<(Point, Source)>,
    next_insert: usize,
    /// The last point kept, not yet handed out: a later inserted point may still replace it.
    held: Option<(Point, Source)>,
    last_natural_key: Option<f64>,
    /// Time of the first natural point that came out of order, if one did.
    unsorted_at: Option<f64>,
}

impl SegmentGrid {
    pub fn new(seg: Segment) -> Self {
        let law = seg.law;
        let mut inserts: Vec<(Point, Source)> = seg
            .inserts
            .into_iter()
            .map(|p| (p, Source::Insert))
            .chain(seg.links.into_iter().map(|p| (p, Source::Link)))
            .collect();
        // Stable, as the sort of natural and inserted points together was; link instants one ulp
        // apart in t may share a key before T (r cannot tell them apart), so they come by t.
        inserts.sort_by(|x, y| {
            law.key(&x.0)
                .total_cmp(&law.key(&y.0))
                .then(x.0.t.total_cmp(&y.0.t))
        });
        let natural = Natural {
            law,
            ramp: seg.ramp,
            starts: seg.starts,
            end: Some(seg.end),
            w: 0,
            open: None,
        };
        Self {
            law,
            natural: natural.peekable(),
            inserts,
            next_insert: 0,
            held: None,
            last_natural_key: None,
            unsorted_at: None,
        }
    }

    /// Whether this is the prescribed protocol's segment before T.
    pub fn is_pre_t(&self) -> bool {
        matches!(self.law, Law::PreT { .. })
    }

    /// Time of the first natural point that came out of order (the merge assumes they are in
    /// order, which their construction guarantees).
    pub fn unsorted_at(&self) -> Option<f64> {
        self.unsorted_at
    }

    /// The next point of the sorted union and where it comes from; on equal keys the inserted
    /// point comes first.
    fn pull(&mut self) -> Option<(Point, Source)> {
        let insert = self.inserts.get(self.next_insert);
        let take_insert = match (self.natural.peek(), insert) {
            (None, None) => return None,
            (Some(_), None) => false,
            (None, Some(_)) => true,
            (Some(n), Some(i)) => self.law.key(&i.0).total_cmp(&self.law.key(&n.0)).is_le(),
        };
        if take_insert {
            self.next_insert += 1;
            return insert.copied();
        }
        let (p, source) = self.natural.next()?;
        let key = self.law.key(&p);
        if self
            .last_natural_key
            .is_some_and(|last| key.total_cmp(&last).is_lt())
        {
            self.unsorted_at.get_or_insert(p.t);
        }
        self.last_natural_key = Some(key);
        Some((p, source))
    }
}

/// What happens to `next` when it nearly coincides with the point `last` held before it.
enum Merge {
    /// `next` replaces `last`.
    Replace,
    /// `next` is dropped.
    Drop,
    /// Both stay: two instants the grid must land on.
    Keep,
}

/// Near points merge as they always have (a natural point yields to an inserted one, of two
/// inserted ones the first stays), except that a link instant never yields, and merges only with
/// a natural point of a stretch or with a point at the same double.
fn merge(last: Source, next: Source, same_t: bool) -> Merge {
    let is_insert = |s| s == Source::Insert;
    match (last, next) {
        (Source::Link, Source::Natural) => Merge::Drop,
        (Source::Natural, Source::Link) => Merge::Replace,
        (Source::Link, _) | (_, Source::Link) if same_t => Merge::Drop,
        (Source::Link, _) | (_, Source::Link) => Merge::Keep,
        (l, n) if is_insert(n) && !is_insert(l) => Merge::Replace,
        _ => Merge::Drop,
    }
}

impl Iterator for SegmentGrid {
    type Item = Point;

    /// A natural point that nearly coincides with an inserted one (within 1e-9 of the local
    /// step) yields to it.
    fn next(&mut self) -> Option<Point> {
        while let Some((p, source)) = self.pull() {
            let Some((last, last_source)) = &mut self.held else {
                self.held = Some((p, source));
                continue;
            };
            let gap = (p.t - last.t).abs();
            let scale = p.r.map_or(p.t.abs().max(1.0), |r| r) * 1e-9;
            if gap <= scale.max(1e-300) || p.t == last.t {
                match merge(*last_source, source, p.t == last.t) {
                    Merge::Replace => {
                        *last = p;
                        *last_source = source;
                    }
                    Merge::Drop => {}
                    Merge::Keep => return self.held.replace((p, source)).map(|(p, _)| p),
                }
                continue;
            }
            return self.held.replace((p, source)).map(|(p, _)| p);
        }
        self.held.take().map(|(p, _)| p)
    }
}
