//! What the clock hands out: grid points with their step and gains, and why a clock cannot be
//! built.

use thiserror::Error;

/// What an agent does at a grid point.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum StepKind {
    /// Integrate from this point to the next.
    Step = 0,
    /// T− to T: the state carries over unchanged, μ falls back to 1.
    Jump = 1,
    /// The last point: evaluate outputs only.
    Final = 2,
}

impl StepKind {
    /// The kind of its `u32` value; `None` for an unknown one.
    pub fn from_u32(v: u32) -> Option<Self> {
        match v {
            0 => Some(Self::Step),
            1 => Some(Self::Jump),
            2 => Some(Self::Final),
            _ => None,
        }
    }
}

/// One grid point and the step that leaves it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClockEntry {
    /// Position on the grid, from 0.
    pub index: u64,
    /// What to do at this point.
    pub kind: StepKind,
    /// Time of the grid point.
    pub t: f64,
    /// Step to the next point (0 for Jump and Final).
    pub h: f64,
    /// c at the stage times t, t + h/2, t + h.
    pub c: [f64; 3],
    /// g = g0·c at the same times.
    pub g: [f64; 3],
}

/// A grid point as a [`super::ClockCursor`] yields it: the entry and whether it goes into
/// trajectory.csv.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GridPoint {
    /// The entry.
    pub entry: ClockEntry,
    /// Recorded in trajectory.csv (t0, each multiple of the record interval, T−, T,
    /// checkpoints, onsets, t_end).
    pub recorded: bool,
}

/// Why a scenario has no clock.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum ClockError {
    /// The schedule would exceed `solver.max_steps`.
    #[error(
        "the step schedule needs about {estimate} steps, more than solver.max_steps = {max}; \
         the gains or spectra make the closed loop too stiff (Λ up to {lambda:e} 1/s) for a \
         run of this length — lower the gains, shorten solver.t_end, or raise solver.max_steps"
    )]
    TooManySteps {
        /// Estimated number of steps (`u64::MAX` when not finite).
        estimate: u64,
        /// `solver.max_steps`.
        max: u64,
        /// The largest Λ of the run.
        lambda: f64,
    },
    /// A step came out empty, negative or not finite.
    #[error("the step schedule degenerated at t = {t}: {why}")]
    Degenerate {
        /// Time of the grid point.
        t: f64,
        /// What went wrong.
        why: String,
    },
}
