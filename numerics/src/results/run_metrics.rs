//! The summary numbers of one run without its files, for runs that are one row of a sweep:
//! the same accumulation over the metrics rows as summary.json's, so every number equals the
//! one `ptbc simulate` of the same scenario writes, bit for bit.

use super::{Accumulator, ConsensusMetrics, MetricsRow, Summary};
use crate::clock::Clock;
use serde::{Deserialize, Serialize};

/// What summary.json says of a run's consensus error and control effort.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct RunMetrics {
    /// Grid points computed.
    pub points: usize,
    /// The consensus error at t0, T− and after T (flattened into the JSON object).
    #[serde(flatten)]
    pub consensus: ConsensusMetrics,
    /// Largest max_i ‖u_i‖.
    pub control_max: Option<f64>,
}

impl RunMetrics {
    /// The numbers of a summary.
    pub fn of_summary(s: &Summary) -> Self {
        Self {
            points: s.grid_points_done,
            consensus: s.consensus,
            control_max: s.control_max,
        }
    }
}

/// Sums up a run's metrics rows as they come, as the result writer does.
#[derive(Debug)]
pub struct MetricsAccumulator {
    acc: Accumulator,
    t_minus_index: usize,
    t_star_index: usize,
}

impl MetricsAccumulator {
    /// For a run over `clock`.
    pub fn new(clock: &Clock) -> Self {
        Self {
            acc: Accumulator::default(),
            t_minus_index: clock.t_minus_index(),
            t_star_index: clock.t_star_index(),
        }
    }

    /// Takes in the row of grid point `k`.
    pub fn add(&mut self, k: usize, row: &MetricsRow) {
        self.acc.add(k, row, self.t_minus_index, self.t_star_index);
    }

    /// The numbers so far.
    pub fn metrics(&self) -> RunMetrics {
        let a = &self.acc;
        RunMetrics {
            points: a.points,
            consensus: a.consensus(),
            control_max: a.control_max,
        }
    }
}
