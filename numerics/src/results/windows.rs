//! summary.json's report of repeated prescribed-time windows (`protocol.after_T = "repeat"`,
//! docs/model.md §3, §7): E_ŷ and E_y at every window's T− and whether consensus was reached
//! there to the 10⁻⁶ tolerance of the other reports.

use super::MetricsRow;
use serde::{Deserialize, Serialize};

/// The tolerance of [`WindowEnd::e_yhat_below_1e6`], relative to E_y(t0).
pub const WINDOW_TOLERANCE: f64 = 1e-6;

/// One window's end, as the run reached it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct WindowEnd {
    /// k, from 1: the window [t0 + (k−1)T, t0 + kT).
    pub k: u64,
    /// t_k = t0 + kT, the window's end.
    pub t_k: f64,
    /// Time of its T−, the last grid point before t_k.
    pub t_minus: f64,
    /// E_ŷ(t_k⁻).
    pub e_yhat: f64,
    /// E_y(t_k⁻).
    pub e_y: f64,
    /// E_ŷ(t_k⁻) ≤ 10⁻⁶·E_y(t0).
    pub e_yhat_below_1e6: bool,
}

/// The window ends a run's rows pass, taken in as the rows come.
#[derive(Debug, Clone, Default)]
pub(super) struct WindowEnds {
    /// Grid index of every window's T− (from the clock).
    indices: Vec<usize>,
    /// Rows at the ends reached so far.
    rows: Vec<(f64, f64, f64)>,
}

impl WindowEnds {
    /// For a clock whose window ends lie at `indices`.
    pub fn at(indices: &[usize]) -> Self {
        Self {
            indices: indices.to_vec(),
            rows: Vec::new(),
        }
    }

    /// The same window ends, none reached yet.
    pub fn restarted(&self) -> Self {
        Self::at(&self.indices)
    }

    /// Takes in grid point `k`.
    pub fn add(&mut self, k: usize, row: &MetricsRow) {
        if self.indices.get(self.rows.len()) == Some(&k) {
            self.rows.push((row.t, row.e_yhat, row.e_y));
        }
    }

    /// The report, window by window: `t_k(k)` gives t0 + kT.
    pub fn report(&self, e_y0: Option<f64>, t_k: impl Fn(u64) -> f64) -> Vec<WindowEnd> {
        self.rows
            .iter()
            .zip(1u64..)
            .map(|(&(t_minus, e_yhat, e_y), k)| WindowEnd {
                k,
                t_k: t_k(k),
                t_minus,
                e_yhat,
                e_y,
                e_yhat_below_1e6: e_y0.is_some_and(|e0| e_yhat <= WINDOW_TOLERANCE * e0),
            })
            .collect()
    }
}

/// The summary's note when some window ends without consensus to [`WINDOW_TOLERANCE`].
pub fn missed_note(windows: &[WindowEnd]) -> Option<String> {
    let missed: Vec<String> = windows
        .iter()
        .filter(|w| !w.e_yhat_below_1e6)
        .map(|w| w.k.to_string())
        .collect();
    (!missed.is_empty()).then(|| {
        format!(
            "E_yhat(t_k−) is above {WINDOW_TOLERANCE:e}·E_y(0) at the end of window k = {}",
            missed.join(", ")
        )
    })
}
