//! The part of the clock in flight: the grid points published to the agents and not yet
//! written, walked from the clock's cursor as the run goes, so the coordinator's memory does
//! not grow with the grid (a window of points, however many the run has).
//!
//! Invariant: `ring[i]` is grid point `done + i`, and the ring holds exactly the points
//! `[done, next)`: those the clock feed published and the collection has not written.

use ptbc_numerics::{Clock, ClockCursor, ClockEntry, GridPoint, StepKind};
use std::collections::VecDeque;
use std::iter::Peekable;

#[derive(Debug)]
pub struct ClockWindow {
    cursor: Peekable<ClockCursor>,
    ring: VecDeque<GridPoint>,
    /// Grid points written.
    done: usize,
    total: usize,
    /// Agent stages of one integration step (the scheme's stage count).
    stages: u64,
    /// Exchange rounds of the points written: the stage count for a step, 1 otherwise.
    rounds: u64,
    /// The last point written.
    last: Option<ClockEntry>,
}

impl ClockWindow {
    /// The window of a run whose clock feed publishes at most `window` points ahead.
    pub fn new(clock: &Clock, window: usize, stages: usize) -> Self {
        Self {
            cursor: clock.cursor().peekable(),
            ring: VecDeque::with_capacity(window + 2),
            done: 0,
            total: clock.len(),
            stages: stages as u64,
            rounds: 0,
            last: None,
        }
    }

    /// Grid points written.
    pub fn done(&self) -> usize {
        self.done
    }

    /// Grid points published (taken from the cursor).
    pub fn next(&self) -> usize {
        self.done + self.ring.len()
    }

    /// Number of grid points of the run.
    pub fn total(&self) -> usize {
        self.total
    }

    /// Exchange rounds of the points written.
    pub fn rounds(&self) -> u64 {
        self.rounds
    }

    /// The next point to publish, taken from the cursor; it joins the window with
    /// [`Self::push`] once published.
    pub fn take(&mut self) -> Option<GridPoint> {
        self.cursor.next()
    }

    /// The next point to publish, left in the cursor.
    pub fn peek(&mut self) -> Option<&GridPoint> {
        self.cursor.peek()
    }

    /// A point taken and published.
    pub fn push(&mut self, p: GridPoint) {
        self.ring.push_back(p);
    }

    /// The point to write next (point `done`), once published.
    pub fn front(&self) -> Option<&GridPoint> {
        self.ring.front()
    }

    /// The front point was written.
    pub fn pop_written(&mut self) {
        if let Some(p) = self.ring.pop_front() {
            self.rounds += match p.entry.kind {
                StepKind::Step => self.stages,
                _ => 1,
            };
            self.last = Some(p.entry);
            self.done += 1;
        }
    }

    /// Grid point `k` for messages: from the window (or the point just written), else the
    /// last point published; `None` before the first.
    pub fn entry(&self, k: usize) -> Option<&ClockEntry> {
        let last_published = || self.ring.back().map(|p| &p.entry).or(self.last.as_ref());
        match k.checked_sub(self.done) {
            Some(i) => self.ring.get(i).map(|p| &p.entry).or_else(last_published),
            None if k + 1 == self.done => self.last.as_ref(),
            None => last_published(),
        }
    }
}
