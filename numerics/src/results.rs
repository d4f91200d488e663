//! Result files, identical for every run mode (docs/model.md §7): `metrics.csv` (one row per grid
//! point), `trajectory.csv` (long format at recording points), `initial_conditions.json`,
//! `scenario.toml` (the scenario with every initial value explicit) and `summary.json`.
//!
//! Rows are streamed and flushed as they come, so a run that fails keeps everything it gathered;
//! `finish` writes the summary with the status and reason. The CSV files only ever end at a
//! complete row (module `rows`), and whole files appear complete or not at all
//! ([`write_atomic`]); when a write fails (a full disk) the summary is that of the rows on disk
//! (module `salvage`). Formatting and writing the rows
//! happen on a writer thread of their own: they cost about as much as the numerics of the
//! paper example, and in the coordinator they would otherwise sit on the lock-step's critical
//! path. A bounded queue keeps memory flat when the disk is slow.

use crate::agent::TelemetryLayout;
use crate::clock::{Clock, ClockEntry};
use crate::conditions::{Condition, conditions};
use crate::link_report::LinkReport;
use crate::scenario::Scenario;
use crate::spectra::Spectra;
use crate::step_control::{self, StepControl};
use rows::RowFile;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::thread::JoinHandle;
use thiserror::Error;

mod estimate;
mod rows;
mod run_metrics;
mod salvage;
mod windows;
pub use estimate::{
    CoarsePass, CoarseResult, ErrorEstimate, Estimated, FineProbe, PointEstimate, Probe, Sample,
};
pub use run_metrics::{MetricsAccumulator, RunMetrics};
pub use salvage::{salvage_summary, trim_to_complete_rows, write_atomic};
use windows::WindowEnds;
pub use windows::{WINDOW_TOLERANCE, WindowEnd};

/// The header line of metrics.csv.
pub const METRICS_HEADER: &str = "t,E_yhat,E_y,observer_error,disturbance_error,control_max";

/// Why the result files could not be written.
#[derive(Debug, Error)]
pub enum ResultsError {
    /// A file of the results directory could not be created or written.
    // The message is whole (the I/O error in it, not a source below it), so that a one-line
    // report of the chain does not say it twice.
    #[error("writing {path}: {}", io_text(error))]
    Io {
        /// The file.
        path: PathBuf,
        /// The error.
        error: std::io::Error,
    },
    /// The writer thread could not be started or ended early.
    #[error("results directory {path}: the writer thread {what}")]
    Writer {
        /// The results directory.
        path: PathBuf,
        /// What happened to the thread.
        what: &'static str,
    },
}

/// An I/O error in plain words; a full disk as such, whatever the platform's wording.
fn io_text(e: &std::io::Error) -> String {
    if e.kind() == std::io::ErrorKind::StorageFull {
        "no space left on device".into()
    } else {
        e.to_string()
    }
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> ResultsError + '_ {
    move |error| ResultsError::Io {
        path: path.to_path_buf(),
        error,
    }
}

/// Shortest text that reads back as the same f64 (Ryū), with an exponent below 1e-5 and from
/// 1e16 on (Rust's `{}` never uses one, which turns 1e-300 into 300 zeros); `NaN`, `inf`,
/// `-inf` otherwise. Formatting dominated writing the result files with `{}` (grisu plus an
/// allocation per number); this is several times faster.
pub fn push_f64(out: &mut String, v: f64) {
    if v.is_finite() {
        out.push_str(ryu::Buffer::new().format_finite(v));
    } else if v.is_nan() {
        out.push_str("NaN");
    } else if v > 0.0 {
        out.push_str("inf");
    } else {
        out.push_str("-inf");
    }
}

/// The metrics of one grid point.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MetricsRow {
    /// Time of the grid point.
    pub t: f64,
    /// E_ŷ = Σ_j ‖ŷ_1 − s_1j·ŷ_j‖ (agent 1 the reference).
    pub e_yhat: f64,
    /// E_y, the same of the outputs.
    pub e_y: f64,
    /// max_i ‖y_i − ŷ_i‖.
    pub observer_error: f64,
    /// max_i ‖ω_i − ω̂_i‖.
    pub disturbance_error: f64,
    /// max_i ‖u_i‖.
    pub control_max: f64,
}

impl MetricsRow {
    /// How many values a row holds (the columns of [`METRICS_HEADER`]).
    pub const LEN: usize = 6;

    /// The row's values in the order of [`METRICS_HEADER`]. The row is taken apart without
    /// `..`, so a field added here does not compile until this order (and the live wire sample
    /// built from it) has it too.
    pub fn values(&self) -> [f64; Self::LEN] {
        let Self {
            t,
            e_yhat,
            e_y,
            observer_error,
            disturbance_error,
            control_max,
        } = *self;
        [
            t,
            e_yhat,
            e_y,
            observer_error,
            disturbance_error,
            control_max,
        ]
    }
}

fn norm(a: &[f64]) -> f64 {
    a.iter().map(|v| v * v).sum::<f64>().sqrt()
}

fn norm_diff(a: &[f64], b: &[f64], sign: f64) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| {
            let d = x - sign * y;
            d * d
        })
        .sum::<f64>()
        .sqrt()
}

/// Metrics from every agent's telemetry at one grid point; `telemetry` holds the agents'
/// records back to back in agent order.
pub fn metrics_row(t: f64, layout: TelemetryLayout, signs: &[i8], telemetry: &[f64]) -> MetricsRow {
    let len = layout.len();
    let rec = |i: usize| &telemetry[i * len..(i + 1) * len];
    let first = rec(0);
    let mut row = MetricsRow {
        t,
        e_yhat: 0.0,
        e_y: 0.0,
        observer_error: 0.0,
        disturbance_error: 0.0,
        control_max: 0.0,
    };
    for (i, &s) in signs.iter().enumerate() {
        let r = rec(i);
        if i > 0 {
            let s1j = f64::from(signs[0] * s);
            row.e_yhat += norm_diff(layout.yhat(first), layout.yhat(r), s1j);
            row.e_y += norm_diff(layout.y(first), layout.y(r), s1j);
        }
        row.observer_error = row
            .observer_error
            .max(norm_diff(layout.y(r), layout.yhat(r), 1.0));
        row.disturbance_error =
            row.disturbance_error
                .max(norm_diff(layout.w(r), layout.what(r), 1.0));
        row.control_max = row.control_max.max(norm(layout.u(r)));
    }
    row
}

/// Status of a finished run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Status {
    /// Every grid point was computed.
    Completed,
    /// The run stopped on an error; `reason` says which.
    Failed,
    /// A signal stopped the run.
    Interrupted,
}

/// How the run was executed, for the summary.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Execution {
    /// `simulate` (one process) or `run` (the process network).
    pub mode: String,
    /// PIDs of the agent processes, in agent order (empty in-process).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub agent_pids: Vec<u32>,
    /// PID of the coordinator process.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub coordinator_pid: Option<u32>,
    /// The run id, the prefix of the run's iceoryx2 files.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub run_id: Option<String>,
    /// How waiters waited (`--wait`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub wait_strategy: Option<String>,
    /// Seconds from the coordinator's start to every agent connected and ready.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub startup_s: Option<f64>,
    /// Seconds from step 0 to the last grid point collected.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub run_phase_s: Option<f64>,
    /// Exchange rounds done (grid points × stages): each round every agent publishes one
    /// stage estimate and reads its neighbours'.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub exchange_rounds: Option<u64>,
    /// When the run was stopped early (Unix time, seconds): the moment the coordinator detected
    /// the failure or saw the signal. Absent for a completed run.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stopped_at_unix_s: Option<f64>,
    /// How the processes waited for their data (process network only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub waits: Option<WaitStats>,
}

/// How the waits of a process-network run went: which regime (polling or blocking) the
/// lock-step was in, from the waiters' own counts.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct WaitStats {
    /// Summed over the agents.
    pub agents: WaitTally,
    /// The coordinator's own waits.
    pub coordinator: WaitTally,
    /// The regime the coordinator chose (`spin-block` only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub regime: Option<RegimeStats>,
}

/// Time in each wait regime of a `spin-block` run, as the coordinator chose them.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RegimeStats {
    /// Seconds in the polling regime.
    pub poll_s: f64,
    /// Seconds in the blocking regime.
    pub block_s: f64,
    /// Changes of regime, probes included.
    pub switches: u64,
    /// The regime at the end (`poll` or `block`).
    pub last: String,
}

/// Counts of the waits that had to wait (the data was not there at the first look).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct WaitTally {
    /// Answered while polling.
    pub polled_hits: u64,
    /// Polled, then blocked.
    pub polled_then_blocked: u64,
    /// Blocked without polling (the blocking regime, or `--wait block`).
    pub blocked_unpolled: u64,
    /// Polls cut short by a yield that took longer than a cooperating peer's turns.
    pub long_yields: u64,
}

impl std::ops::AddAssign for WaitTally {
    fn add_assign(&mut self, o: Self) {
        self.polled_hits += o.polled_hits;
        self.polled_then_blocked += o.polled_then_blocked;
        self.blocked_unpolled += o.blocked_unpolled;
        self.long_yields += o.long_yields;
    }
}

impl WaitTally {
    /// Waits that had to wait.
    pub fn waits(&self) -> u64 {
        self.polled_hits + self.polled_then_blocked + self.blocked_unpolled
    }

    /// Share of those answered while polling (0 without waits).
    pub fn polled_share(&self) -> f64 {
        let w = self.waits();
        if w == 0 {
            0.0
        } else {
            self.polled_hits as f64 / w as f64
        }
    }
}

/// summary.json.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Summary {
    /// How the run ended.
    pub status: Status,
    /// Why it stopped early.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
    /// The scenario's name.
    pub scenario: String,
    /// N.
    pub agents: usize,
    /// `prescribed` or `asymptotic`.
    pub protocol: String,
    /// `rk4` or `euler`.
    pub scheme: String,
    /// Its order.
    pub scheme_order: u32,
    /// Integration steps of the grid.
    pub steps: usize,
    /// Points of the grid.
    pub grid_points: usize,
    /// Points the run computed.
    pub grid_points_done: usize,
    /// Time of the last point computed.
    pub t_reached: Option<f64>,
    /// Seconds the run took.
    pub wall_time_s: f64,
    /// t0 + T.
    pub t_prescribed: f64,
    /// Time of T−, the last point before t0 + T (asymptotic: the first at or after it).
    pub t_minus: f64,
    /// The consensus error at t0, T− and after T (flattened into the JSON object).
    #[serde(flatten)]
    pub consensus: ConsensusMetrics,
    /// Time from which E_y stays below 1e-3·E_y(t0) up to t_end (completed runs only).
    pub stays_below_1e3_from: Option<f64>,
    /// Time from which E_y stays below 1e-6·E_y(t0) up to t_end (completed runs only).
    pub stays_below_1e6_from: Option<f64>,
    /// Largest `control_max`.
    pub control_max: Option<f64>,
    /// The last `disturbance_error`.
    pub disturbance_error_final: Option<f64>,
    /// Theorem 1's sufficient conditions.
    pub conditions: Vec<Condition>,
    /// Whether every one holds.
    pub conditions_all_hold: bool,
    /// The scenario's spectra.
    pub spectra: Spectra,
    /// How the run was executed.
    pub execution: Execution,
    /// Remarks on the results (no settling time, a failing condition).
    pub notes: Vec<String>,
    /// Link settings, sample counts and topology epochs (docs/model.md §10.6); only for a
    /// scenario with sampled or switching links or agents of their own f, which also get
    /// links.csv.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub links: Option<LinkReport>,
    /// With `protocol.after_T = "repeat"`: every window end the run reached, in order.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub windows: Option<Vec<WindowEnd>>,
    /// The estimated error of E_ŷ, E_y and the observer error at the checkpoints and T−, and
    /// the run's overall estimated relative error (module `estimate`); absent when the run did
    /// not complete or the coarse pass could not be made (a note says why).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error_estimate: Option<ErrorEstimate>,
    /// With `ptbc run --foxglove`: what the live view delivered (absent without it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub foxglove: Option<LiveViewReport>,
    /// The tolerance, the step scale the run used, where it came from and whether the error
    /// estimate met the tolerance (module `crate::step_control`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub step_control: Option<StepControl>,
}

impl step_control::Estimated for Summary {
    fn estimate(&self) -> Option<&ErrorEstimate> {
        self.error_estimate
            .as_ref()
            .filter(|_| self.status == Status::Completed)
    }
}

/// summary.json's `foxglove`: what the live Foxglove view of a run delivered. Dropping is how
/// it keeps a slow viewer from slowing the run, so these say whether a viewer saw everything.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct LiveViewReport {
    /// Viewers that connected (completed the WebSocket handshake).
    pub clients: u64,
    /// Messages written to viewers, all viewers together.
    pub sent: u64,
    /// Messages of a channel a viewer subscribed to that did not fit its queue (it lagged
    /// behind), all viewers together.
    pub dropped: u64,
    /// Grid points the server never got to serve (it fell behind the run).
    pub points_not_served: u64,
}

/// What a run says of its consensus error E at t0, at T− and after T: the numbers summary.json
/// and a sweep's row share.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct ConsensusMetrics {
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
}

/// Thresholds relative to E_y(0) for the first-below / stays-below times.
const THRESHOLDS: [f64; 2] = [1e-3, 1e-6];

#[derive(Debug, Default)]
struct Accumulator {
    e_y0: Option<f64>,
    e_yhat_t_minus: Option<f64>,
    e_y_t_minus: Option<f64>,
    e_yhat_max_after: Option<f64>,
    e_y_max_after: Option<f64>,
    first_below: [Option<f64>; 2],
    /// Time of the point after the last one at or above the threshold.
    stays_candidate: [Option<f64>; 2],
    control_max: Option<f64>,
    last_t: Option<f64>,
    last_disturbance_error: Option<f64>,
    points: usize,
    windows: WindowEnds,
}

impl Accumulator {
    /// The consensus numbers so far.
    fn consensus(&self) -> ConsensusMetrics {
        ConsensusMetrics {
            e_y0: self.e_y0,
            e_yhat_t_minus: self.e_yhat_t_minus,
            e_y_t_minus: self.e_y_t_minus,
            e_yhat_max_after_t: self.e_yhat_max_after,
            e_y_max_after_t: self.e_y_max_after,
            first_below_1e3: self.first_below[0],
            first_below_1e6: self.first_below[1],
        }
    }

    /// For the rows of a run over `clock` (its window ends, if it repeats windows).
    fn for_clock(window_ends: &[usize]) -> Self {
        Self {
            windows: WindowEnds::at(window_ends),
            ..Self::default()
        }
    }

    /// Takes in grid point `k` (T− and T at `t_minus_index`, `t_star_index`).
    fn add(&mut self, k: usize, row: &MetricsRow, t_minus_index: usize, t_star_index: usize) {
        let a = self;
        a.points += 1;
        a.last_t = Some(row.t);
        a.last_disturbance_error = Some(row.disturbance_error);
        a.windows.add(k, row);
        if k == 0 {
            a.e_y0 = Some(row.e_y);
        }
        if k == t_minus_index {
            a.e_yhat_t_minus = Some(row.e_yhat);
            a.e_y_t_minus = Some(row.e_y);
        }
        if k >= t_star_index {
            a.e_yhat_max_after = Some(a.e_yhat_max_after.map_or(row.e_yhat, |m| m.max(row.e_yhat)));
            a.e_y_max_after = Some(a.e_y_max_after.map_or(row.e_y, |m| m.max(row.e_y)));
        }
        a.control_max = Some(
            a.control_max
                .map_or(row.control_max, |m| m.max(row.control_max)),
        );
        if let Some(e0) = a.e_y0 {
            for (i, rel) in THRESHOLDS.iter().enumerate() {
                let tol = rel * e0;
                if row.e_y < tol {
                    if a.first_below[i].is_none() {
                        a.first_below[i] = Some(row.t);
                    }
                    if a.stays_candidate[i].is_none() {
                        a.stays_candidate[i] = Some(row.t);
                    }
                } else {
                    a.stays_candidate[i] = None;
                }
            }
        }
    }
}

/// A consumer of every grid point besides the CSV files (in ptbc-record: the MCAP recording and
/// the live Foxglove view). It is handed exactly the points and metrics rows the result files
/// get, in order, on the caller's thread, and the summary at the end; so every run mode feeds
/// it the same way. It must not block for long (hand work to a thread of its own), and its
/// failures are its own: it never fails the run nor changes a result file.
pub trait PointSink: Send {
    /// Grid point `entry` with its metrics row and every agent's telemetry (agent order, back
    /// to back); `recorded` when trajectory.csv gets the point too.
    fn point(&mut self, entry: &ClockEntry, recorded: bool, telemetry: &[f64], row: &MetricsRow);
    /// Called once before summary.json is written: a sink that reports on itself there (the
    /// live view's delivery counts) stops now and adds its record to `summary`.
    fn report(&mut self, _summary: &mut Summary) {}
    /// The run's summary, as written to summary.json; the sink finishes its output.
    fn finish(self: Box<Self>, summary: &Summary);
}

/// Streams the result files of one run.
pub struct ResultWriter {
    dir: PathBuf,
    layout: TelemetryLayout,
    t_minus_index: usize,
    t_star_index: usize,
    signs: Vec<i8>,
    acc: Accumulator,
    /// Rows not yet handed over (handing over one by one would wake the thread per row).
    batch: Vec<Row>,
    /// Telemetry values in `batch`.
    batch_values: usize,
    /// Batches to the writer thread; `None` once it was closed.
    jobs: Option<SyncSender<Job>>,
    thread: Option<JoinHandle<Result<(), ResultsError>>>,
    /// A write failed: the files hold fewer rows than were pushed.
    broken: bool,
    /// Who else gets every point ([`PointSink`]).
    sinks: Vec<Box<dyn PointSink>>,
    /// The points the error estimate is made at, and the run's samples there.
    fine: FineProbe,
    /// The coarse pass of the error estimate, once one was handed over.
    coarse: Option<CoarsePass>,
    /// What the tolerance's search concludes from this try's estimate, when the run is one.
    verdict: Option<step_control::Verdict>,
}

impl std::fmt::Debug for ResultWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ResultWriter")
            .field("dir", &self.dir)
            .field("batch", &self.batch.len())
            .field("broken", &self.broken)
            .field("sinks", &self.sinks.len())
            .field("coarse", &self.coarse.is_some())
            .finish_non_exhaustive()
    }
}

enum Row {
    /// One metrics row: t, E_ŷ, E_y, observer error, disturbance error, max ‖u‖.
    Metrics([f64; 6]),
    /// Every agent's telemetry at a recording point.
    Trajectory { t: f64, telemetry: Vec<f64> },
}

/// Work for the writer thread.
enum Job {
    Rows(Vec<Row>),
    Flush,
}

/// A batch goes to the writer thread at this many rows or telemetry values, whichever comes
/// first; `QUEUE` batches may wait (at most ~16 MB of telemetry for any N).
const BATCH: usize = 256;
const BATCH_VALUES: usize = 32 * 1024;
const QUEUE: usize = 64;

/// The writer thread's side: the open CSV files.
struct CsvFiles {
    metrics: RowFile,
    trajectory: RowFile,
    layout: TelemetryLayout,
    signs: Vec<i8>,
    line: String,
}

impl CsvFiles {
    fn run(mut self, jobs: Receiver<Job>) -> Result<(), ResultsError> {
        for job in jobs {
            match job {
                Job::Rows(rows) => {
                    for row in rows {
                        match row {
                            Row::Metrics(values) => self.metrics_row(&values)?,
                            Row::Trajectory { t, telemetry } => {
                                self.trajectory_rows(t, &telemetry)?
                            }
                        }
                    }
                }
                Job::Flush => self.flush()?,
            }
        }
        self.flush()
    }

    fn metrics_row(&mut self, values: &[f64; 6]) -> Result<(), ResultsError> {
        let line = &mut self.line;
        line.clear();
        for (i, &v) in values.iter().enumerate() {
            if i > 0 {
                line.push(',');
            }
            push_f64(line, v);
        }
        line.push('\n');
        self.metrics.push(line.as_bytes())
    }

    fn trajectory_rows(&mut self, t: f64, telemetry: &[f64]) -> Result<(), ResultsError> {
        use std::fmt::Write as _;
        let len = self.layout.len();
        let line = &mut self.line;
        line.clear();
        for (i, &s) in self.signs.iter().enumerate() {
            let rec = &telemetry[i * len..(i + 1) * len];
            push_f64(line, t);
            let _ = write!(line, ",{},{}", i + 1, if s > 0 { 1 } else { 2 });
            for &v in rec {
                line.push(',');
                push_f64(line, v);
            }
            line.push('\n');
        }
        self.trajectory.push(line.as_bytes())
    }

    fn flush(&mut self) -> Result<(), ResultsError> {
        self.metrics.write_out()?;
        self.trajectory.write_out()
    }
}

impl ResultWriter {
    /// Creates `dir` (and parents) and writes the files known before the run.
    pub fn create(dir: &Path, scenario: &Scenario, clock: &Clock) -> Result<Self, ResultsError> {
        std::fs::create_dir_all(dir).map_err(io_err(dir))?;
        let path = dir.join("scenario.toml");
        write_atomic(&path, scenario.resolved_toml().as_bytes()).map_err(io_err(&path))?;
        let path = dir.join("initial_conditions.json");
        let ic = initial_conditions_json(scenario);
        write_atomic(&path, ic.as_bytes()).map_err(io_err(&path))?;
        // A stale summary from an earlier run in the same directory would be misleading while
        // this one is going.
        let _ = std::fs::remove_file(dir.join("summary.json"));

        let (n, m) = (scenario.n(), scenario.m());
        let layout = TelemetryLayout::of(scenario);
        let mut metrics = RowFile::create(&dir.join("metrics.csv"))?;
        metrics.push(format!("{METRICS_HEADER}\n").as_bytes())?;
        let mut trajectory = RowFile::create(&dir.join("trajectory.csv"))?;
        trajectory.push(format!("{}\n", trajectory_header(n, m)).as_bytes())?;
        let signs = scenario.graph.signs().to_vec();
        let files = CsvFiles {
            metrics,
            trajectory,
            layout,
            signs: signs.clone(),
            line: String::with_capacity(4096),
        };
        let (jobs, queue) = sync_channel(QUEUE);
        let thread = std::thread::Builder::new()
            .name("ptbc-results".into())
            .spawn(move || files.run(queue))
            .map_err(io_err(dir))?;
        Ok(Self {
            dir: dir.to_path_buf(),
            layout,
            t_minus_index: clock.t_minus_index(),
            t_star_index: clock.t_star_index(),
            signs,
            acc: Accumulator::for_clock(clock.window_ends()),
            batch: Vec::with_capacity(BATCH),
            batch_values: 0,
            jobs: Some(jobs),
            thread: Some(thread),
            broken: false,
            sinks: Vec::new(),
            fine: FineProbe::new(&scenario.solver.checkpoints, clock),
            coarse: None,
            verdict: None,
        })
    }

    /// Hands a job to the writer thread; if it has stopped, its error.
    fn send(&mut self, job: Job) -> Result<(), ResultsError> {
        let sent = match &self.jobs {
            Some(jobs) => jobs.send(job).is_ok(),
            None => false,
        };
        if sent {
            Ok(())
        } else {
            // The thread only stops early on an I/O error; report that one.
            self.close()?;
            Err(ResultsError::Writer {
                path: self.dir.clone(),
                what: "has stopped",
            })
        }
    }

    fn queue(&mut self, row: Row) -> Result<(), ResultsError> {
        if let Row::Trajectory { telemetry, .. } = &row {
            self.batch_values += telemetry.len();
        }
        self.batch.push(row);
        if self.batch.len() >= BATCH || self.batch_values >= BATCH_VALUES {
            self.send_batch()?;
        }
        Ok(())
    }

    fn send_batch(&mut self) -> Result<(), ResultsError> {
        if self.batch.is_empty() {
            return Ok(());
        }
        let rows = std::mem::replace(&mut self.batch, Vec::with_capacity(BATCH));
        self.batch_values = 0;
        self.send(Job::Rows(rows))
    }

    /// Closes the queue and waits until everything queued is on disk.
    fn close(&mut self) -> Result<(), ResultsError> {
        if self.jobs.is_some() && !self.batch.is_empty() {
            let rows = std::mem::take(&mut self.batch);
            if let Some(jobs) = &self.jobs {
                // A stopped thread reports its error on join below.
                let _ = jobs.send(Job::Rows(rows));
            }
        }
        self.jobs = None;
        let joined = match self.thread.take() {
            Some(t) => t.join().map_err(|_| ResultsError::Writer {
                path: self.dir.clone(),
                what: "panicked",
            })?,
            None => Ok(()),
        };
        self.broken |= joined.is_err();
        joined
    }

    /// Takes the coarse pass the summary's error estimate compares the run with.
    pub fn add_coarse_pass(&mut self, pass: CoarsePass) {
        self.coarse = Some(pass);
    }

    /// The run is a try of the tolerance's search (`crate::step_control::choose`): its
    /// summary states why the search stops above the tolerance after it, when it does, so
    /// that summary.json and every sink's copy (run.mcap) say it as written.
    pub fn set_verdict(&mut self, verdict: step_control::Verdict) {
        self.verdict = Some(verdict);
    }

    /// Hands every following grid point and the summary to `sink` as well.
    pub fn add_sink(&mut self, sink: Box<dyn PointSink>) {
        self.sinks.push(sink);
    }

    /// The results directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Adds grid point `entry` with every agent's telemetry (agent order, back to back).
    pub fn push(
        &mut self,
        entry: &ClockEntry,
        recorded: bool,
        telemetry: &[f64],
    ) -> Result<MetricsRow, ResultsError> {
        let row = metrics_row(entry.t, self.layout, &self.signs, telemetry);
        let k = entry.index as usize;
        self.queue(Row::Metrics([
            row.t,
            row.e_yhat,
            row.e_y,
            row.observer_error,
            row.disturbance_error,
            row.control_max,
        ]))?;
        if recorded {
            self.queue(Row::Trajectory {
                t: entry.t,
                telemetry: telemetry.to_vec(),
            })?;
        }
        self.acc.add(k, &row, self.t_minus_index, self.t_star_index);
        self.fine.push(
            (k, entry.t),
            [row.e_yhat, row.e_y, row.observer_error],
            (self.layout, &self.signs),
            telemetry,
        );
        for sink in &mut self.sinks {
            sink.point(entry, recorded, telemetry, &row);
        }
        Ok(row)
    }

    /// Asks the writer thread to put everything so far on disk (it does so after the rows
    /// queued before; this call does not wait).
    pub fn flush(&mut self) -> Result<(), ResultsError> {
        self.send_batch()?;
        self.send(Job::Flush)
    }

    /// Flushes the streams and writes summary.json.
    #[allow(clippy::too_many_arguments)]
    pub fn finish(
        mut self,
        scenario: &Scenario,
        clock: &Clock,
        status: Status,
        reason: Option<String>,
        wall_time_s: f64,
        execution: Execution,
    ) -> Result<Summary, ResultsError> {
        // A write that fails at the end fails the run; after a failed write the rows on disk
        // are fewer than those pushed, and the summary is that of the rows on disk.
        let (status, reason) = match self.close() {
            Err(e) if status == Status::Completed => (Status::Failed, Some(e.to_string())),
            _ => (status, reason),
        };
        let disk;
        let acc = if self.broken {
            disk = salvage::accumulate_metrics_file(
                &self.dir,
                (self.t_minus_index, self.t_star_index),
                &self.acc.windows,
            )?;
            &disk
        } else {
            &self.acc
        };
        let end = RunEnd {
            status,
            reason,
            wall_time_s,
            execution,
        };
        let mut summary = summary_of(acc, scenario, clock, end);
        if let Some(pass) = self.coarse.take() {
            let complete = summary.status == Status::Completed;
            // A run that did not complete says so whatever the coarse pass found: the pass is
            // stopped when the run ends, so its own outcome is a race (interrupted, or where
            // it failed first) and would make the note differ between runs of one scenario.
            match pass.join(complete).map_err(|why| (complete, why)) {
                Ok(coarse) if complete => {
                    let order = scenario.solver.scheme.order();
                    let estimate = self.fine.estimate(&coarse, order);
                    if let Some(c) = &mut summary.step_control {
                        let segments = step_control::Segments::of(scenario);
                        c.judge_segments(step_control::Estimates::of(&estimate, segments));
                        c.judge(estimate.overall_relative);
                        if let Some(stop) = self.verdict.as_ref().and_then(|v| v.stop(&estimate)) {
                            c.reason = Some(stop.to_string());
                        }
                    }
                    summary.error_estimate = Some(estimate);
                }
                Ok(_) | Err((false, _)) => summary
                    .notes
                    .push("no error estimate: the run did not complete".into()),
                Err((true, why)) => summary.notes.push(format!("no error estimate: {why}")),
            }
        }
        if let Some(report) = &summary.links {
            let path = self.dir.join("links.csv");
            write_atomic(&path, report.csv().as_bytes()).map_err(io_err(&path))?;
        }
        for sink in &mut self.sinks {
            sink.report(&mut summary);
        }
        write_summary(&self.dir, &summary)?;
        for sink in std::mem::take(&mut self.sinks) {
            sink.finish(&summary);
        }
        Ok(summary)
    }
}

/// How a run ended, for its summary.
#[derive(Debug, Clone)]
pub struct RunEnd {
    /// Completed, failed or interrupted.
    pub status: Status,
    /// Why it stopped early.
    pub reason: Option<String>,
    /// Seconds the run took.
    pub wall_time_s: f64,
    /// How it was executed.
    pub execution: Execution,
}

/// summary.json of a run whose grid points `a` sums up.
fn summary_of(a: &Accumulator, scenario: &Scenario, clock: &Clock, end: RunEnd) -> Summary {
    let RunEnd {
        status,
        reason,
        wall_time_s,
        execution,
    } = end;
    let conds = conditions(scenario);
    let complete = status == Status::Completed;
    let mut notes = Vec::new();
    for (i, rel) in THRESHOLDS.iter().enumerate() {
        if complete && a.stays_candidate[i].is_none() {
            notes.push(format!(
                "E_y does not stay below {rel:e}·E_y(0) up to t_end: no settling time for that tolerance"
            ));
        }
    }
    notes.extend(conds.iter().filter_map(|c| c.failure_note()));
    let window_ends = scenario.protocol.repeats().then(|| {
        a.windows
            .report(a.e_y0, |k| scenario.protocol.window_end(k))
    });
    notes.extend(window_ends.as_deref().and_then(windows::missed_note));
    // The link counts up to the last grid point on disk (t0 before the first).
    let links = scenario.has_links().then(|| {
        let t_last = a.last_t.unwrap_or(f64::NEG_INFINITY);
        LinkReport::new(scenario, t_last)
    });
    Summary {
        status,
        reason,
        scenario: scenario.name.clone(),
        agents: scenario.n_agents(),
        protocol: scenario.protocol.kind.as_str().into(),
        scheme: scenario.solver.scheme.as_str().into(),
        scheme_order: scenario.solver.scheme.order(),
        steps: clock.steps(),
        grid_points: clock.len(),
        grid_points_done: a.points,
        t_reached: a.last_t,
        wall_time_s,
        t_prescribed: scenario.protocol.t_star(),
        t_minus: clock.t_minus(),
        consensus: a.consensus(),
        stays_below_1e3_from: if complete { a.stays_candidate[0] } else { None },
        stays_below_1e6_from: if complete { a.stays_candidate[1] } else { None },
        control_max: a.control_max,
        disturbance_error_final: a.last_disturbance_error,
        conditions_all_hold: conds.iter().all(|c| c.holds),
        conditions: conds,
        spectra: scenario.spectra.clone(),
        execution,
        windows: window_ends,
        notes,
        links,
        error_estimate: None,
        foxglove: None,
        step_control: Some(StepControl::of(scenario)),
    }
}

/// Writes `dir/summary.json`, complete or not at all.
pub fn write_summary(dir: &Path, summary: &Summary) -> Result<(), ResultsError> {
    let path = dir.join("summary.json");
    let text = serde_json::to_string_pretty(summary).unwrap_or_else(|e| {
        format!("{{\"status\":\"failed\",\"reason\":\"summary not serialisable: {e}\"}}")
    });
    write_atomic(&path, (text + "\n").as_bytes()).map_err(io_err(&path))
}

impl Drop for ResultWriter {
    /// A writer dropped without `finish` (a run failing on the way) still puts every row it
    /// was given on disk.
    fn drop(&mut self) {
        if let Err(e) = self.close() {
            tracing::warn!("{e}");
        }
    }
}

/// The header line of trajectory.csv for state dimension n and output dimension m.
pub fn trajectory_header(n: usize, m: usize) -> String {
    let mut h = String::from("t,agent,group");
    let layout = TelemetryLayout { n, m };
    for (name, len) in layout.blocks() {
        for k in 1..=len {
            h.push_str(&format!(",{name}_{k}"));
        }
    }
    h
}

#[derive(Serialize)]
struct InitialAgentJson<'a> {
    id: usize,
    group: u8,
    x0: &'a [f64],
    xhat0: &'a [f64],
    d0: &'a [f64],
    dhat0: &'a [f64],
    sigma: bool,
    onset: Option<f64>,
}

#[derive(Serialize)]
struct InitialJson<'a> {
    scenario: &'a str,
    seed: u64,
    x_range: [f64; 2],
    d_range: [f64; 2],
    generator: &'static str,
    agents: Vec<InitialAgentJson<'a>>,
}

/// initial_conditions.json: the seed, the ranges, the generator and every agent's values.
pub fn initial_conditions_json(s: &Scenario) -> String {
    let doc = InitialJson {
        scenario: &s.name,
        seed: s.resolved.initial.seed,
        x_range: s.resolved.initial.x_range,
        d_range: s.resolved.initial.d_range,
        generator: "SplitMix64(seed); per agent in order: x0 (n draws from x_range), then d0 (l draws from d_range); u = (next >> 11)·2^-53, value = lo + (hi − lo)·u; explicit values override draws",
        agents: s
            .agents
            .iter()
            .enumerate()
            .map(|(i, a)| InitialAgentJson {
                id: i + 1,
                group: if s.graph.signs()[i] > 0 { 1 } else { 2 },
                x0: &a.x0,
                xhat0: &a.xhat0,
                d0: &a.d0,
                dhat0: &a.dhat0,
                sigma: a.onset.is_some(),
                onset: a.onset,
            })
            .collect(),
    };
    serde_json::to_string_pretty(&doc).unwrap_or_default() + "\n"
}
