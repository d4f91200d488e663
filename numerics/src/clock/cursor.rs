//! Walking the grid: the points of the plan's segments in order, finished into clock entries
//! (step, kind, gains) and recording flags, one at a time with one point of lookahead.

use super::entry::{ClockEntry, GridPoint, StepKind};
use super::grid::{Point, SegmentGrid};
use super::plan::{Gains, Plan, RecordRule};
use std::iter::FusedIterator;

/// A grid point with whether it lies in a segment before T (a prescribed-time window), and the
/// index of its segment.
#[derive(Debug, Clone, Copy)]
struct Tagged {
    p: Point,
    pre_t: bool,
    seg: usize,
}

/// The points of every segment, in order.
#[derive(Debug, Clone)]
struct Points {
    /// The segments still to come, last first.
    rest: Vec<SegmentGrid>,
    current: Option<SegmentGrid>,
    /// Index of `current`.
    seg: usize,
    unsorted_at: Option<f64>,
}

impl Iterator for Points {
    type Item = Tagged;

    fn next(&mut self) -> Option<Tagged> {
        loop {
            if let Some(g) = &mut self.current {
                if let Some(p) = g.next() {
                    let pre_t = g.is_pre_t();
                    return Some(Tagged {
                        p,
                        pre_t,
                        seg: self.seg,
                    });
                }
                self.unsorted_at = self.unsorted_at.or(g.unsorted_at());
                self.current = None;
                self.seg += 1;
            }
            self.current = Some(self.rest.pop()?);
        }
    }
}

/// One finished grid point, with what the clock needs to know about it.
#[derive(Debug, Clone, Copy)]
pub(super) struct Tick {
    pub entry: ClockEntry,
    pub recorded: bool,
    /// The last point before the jump (asymptotic protocol: the point at T).
    pub t_minus: bool,
    /// The point at t0 + T (the same point as `t_minus` when there is no jump).
    pub t_star: bool,
}

/// The engine of [`ClockCursor`]: entries and flags from the plan, in order.
#[derive(Debug, Clone)]
pub(super) struct Ticks {
    gains: Gains,
    record: RecordRule,
    asymptotic_t_star: Option<f64>,
    points: Points,
    /// The point after the current one, read ahead (`None` before the first call, see
    /// `started`, and after the last point).
    ahead: Option<Tagged>,
    started: bool,
    k: u64,
    /// The segment of the previous point.
    prev_seg: Option<usize>,
    /// Asymptotic protocol: the point at T has been passed.
    t_star_seen: bool,
    /// The next multiple of the record interval due.
    next_multiple: u64,
}

impl Ticks {
    pub fn new(plan: &Plan) -> Self {
        Self {
            gains: plan.gains,
            record: plan.record.clone(),
            asymptotic_t_star: plan.asymptotic_t_star,
            points: Points {
                rest: plan
                    .segments
                    .iter()
                    .rev()
                    .cloned()
                    .map(SegmentGrid::new)
                    .collect(),
                current: None,
                seg: 0,
                unsorted_at: None,
            },
            ahead: None,
            started: false,
            k: 0,
            prev_seg: None,
            t_star_seen: false,
            next_multiple: 0,
        }
    }

    /// Time of the first point the grid's construction put out of order, among the segments
    /// walked to their end so far.
    pub fn unsorted_at(&self) -> Option<f64> {
        self.points.unsorted_at
    }

    pub fn next(&mut self) -> Option<Tick> {
        if !self.started {
            self.started = true;
            self.ahead = self.points.next();
        }
        let cur = self.ahead.take()?;
        self.ahead = self.points.next();
        let next = self.ahead;
        let k = self.k;
        let entry = self.entry(k, cur, next);
        let (t_minus, t_star) = self.marks(cur, next);
        // Every window's T− and start, as T− and T (repeated windows, docs/model.md §3).
        let window_bound =
            entry.kind == StepKind::Jump || self.prev_seg.is_some_and(|s| s != cur.seg);
        let recorded = self.recorded(cur.p.t)
            || k == 0
            || next.is_none()
            || t_minus
            || t_star
            || window_bound
            || self.record.marks.contains(&cur.p.t);
        self.k += 1;
        self.prev_seg = Some(cur.seg);
        Some(Tick {
            entry,
            recorded,
            t_minus,
            t_star,
        })
    }

    /// The entry of point `cur`, whose successor is `next`.
    fn entry(&self, k: u64, cur: Tagged, next: Option<Tagged>) -> ClockEntry {
        let g = &self.gains;
        let pt = cur.p;
        let (kind, h, c) = match next {
            None => (StepKind::Final, 0.0, [g.c(pt.r); 3]),
            Some(n) if cur.pre_t && n.seg != cur.seg => (StepKind::Jump, 0.0, [g.c(pt.r); 3]),
            Some(n) => match (pt.r, n.p.r) {
                (Some(r0), Some(r1)) => {
                    let h = r0 - r1;
                    let mid = r0 - 0.5 * h;
                    (
                        StepKind::Step,
                        h,
                        [g.c(Some(r0)), g.c(Some(mid)), g.c(Some(r1))],
                    )
                }
                _ => (StepKind::Step, n.p.t - pt.t, [g.c(pt.r); 3]),
            },
        };
        ClockEntry {
            index: k,
            kind,
            t: pt.t,
            h,
            c,
            g: c.map(|c| g.g0 * c),
        }
    }

    /// Is `cur` T−, and is it T? (With repeated windows: those of the first window.)
    fn marks(&mut self, cur: Tagged, next: Option<Tagged>) -> (bool, bool) {
        match self.asymptotic_t_star {
            None => {
                // The prescribed protocol's first segment is the (first) window before T.
                let t_minus = cur.seg == 0 && next.is_none_or(|n| n.seg != 0);
                let t_star =
                    (cur.seg == 1 && self.prev_seg == Some(0)) || (t_minus && next.is_none());
                (t_minus, t_star)
            }
            Some(t_star) => {
                let at = !self.t_star_seen && (cur.p.t >= t_star || next.is_none());
                self.t_star_seen |= at;
                (at, at)
            }
        }
    }

    /// The record-interval part of the recording rule, for the point at `t`.
    fn recorded(&mut self, t: f64) -> bool {
        let RecordRule { t0, interval, .. } = self.record;
        let due = t0 + self.next_multiple as f64 * interval;
        if t >= due - 1e-9 * interval {
            self.next_multiple = ((t - t0) / interval + 1e-9).floor() as u64 + 1;
            return true;
        }
        false
    }
}

/// The clock's grid in order, each point computed as the walk reaches it: memory stays at the
/// size of the plan (its restarts and inserted points), however many points the run has. Made
/// by [`super::Clock::cursor`]; any number of cursors may walk one clock, each from the start.
#[derive(Debug, Clone)]
pub struct ClockCursor {
    ticks: Ticks,
    remaining: usize,
}

impl ClockCursor {
    pub(super) fn new(plan: &Plan, len: usize) -> Self {
        Self {
            ticks: Ticks::new(plan),
            remaining: len,
        }
    }
}

impl Iterator for ClockCursor {
    type Item = GridPoint;

    fn next(&mut self) -> Option<GridPoint> {
        let tick = self.ticks.next()?;
        self.remaining = self.remaining.saturating_sub(1);
        Some(GridPoint {
            entry: tick.entry,
            recorded: tick.recorded,
        })
    }

    fn size_hint(&self) -> (usize, Option<usize>) {
        (self.remaining, Some(self.remaining))
    }
}

impl ExactSizeIterator for ClockCursor {}

impl FusedIterator for ClockCursor {}
