//! The summary numbers of one run without its files, for runs that are one row of a sweep:
//! the same accumulation over the metrics rows as summary.json's, so every number equals the
//! one `ptbc simulate` of the same scenario writes, bit for bit.

use super::{Accumulator, MetricsRow, Summary};
use crate::clock::Clock;
use serde::{Deserialize, Serialize};

/// What summary.json says of a run's consensus error and control effort.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct RunMetrics {
    /// Grid points computed.
    pub points: usize,
    /// E_y(t0).
    pub e_y0: Option<f64>,
    /// E_ŷ at T−.
    pub e_yhat_t_minus: Option<f64>,
    /// E_y at T−.
    pub e_y_t_minus: Option<f64>,
    /// Largest E_ŷ from t0 + T on.
    pub e_yhat_max_after_t: Option<f64>,
    /// Largest E_y from t0 + T on.
    pub e_y_max_after_t: Option<f64>,
    /// First time with E_y < 1e-3·E_y(t0).
    pub first_below_1e3: Option<f64>,
    /// First time with E_y < 1e-6·E_y(t0).
    pub first_below_1e6: Option<f64>,
    /// Largest max_i ‖u_i‖.
    pub control_max: Option<f64>,
}

impl RunMetrics {
    /// The numbers of a summary.
    pub fn of_summary(s: &Summary) -> Self {
        Self {
            points: s.grid_points_done,
            e_y0: s.e_y0,
            e_yhat_t_minus: s.e_yhat_t_minus,
            e_y_t_minus: s.e_y_t_minus,
            e_yhat_max_after_t: s.e_yhat_max_after_t,
            e_y_max_after_t: s.e_y_max_after_t,
            first_below_1e3: s.first_below_1e3,
            first_below_1e6: s.first_below_1e6,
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
            e_y0: a.e_y0,
            e_yhat_t_minus: a.e_yhat_t_minus,
            e_y_t_minus: a.e_y_t_minus,
            e_yhat_max_after_t: a.e_yhat_max_after,
            e_y_max_after_t: a.e_y_max_after,
            first_below_1e3: a.first_below[0],
            first_below_1e6: a.first_below[1],
            control_max: a.control_max,
        }
    }
}
