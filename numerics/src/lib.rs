//! ptbc-numerics: the mathematics of ptbc with no inter-process communication — scenario files
//! and their validation, the signed graph, the expression compiler, the spectra and the
//! conditions check, the gain-keyed clock, the agent step function, the in-process reference
//! simulation and the result files. Every run mode (one process or a process network) computes
//! with exactly this code.
//!
//! Module dependencies run one way: `rng`, `interval` → `expr`, `graph` → `rho` → `spectra` →
//! `scenario` → `conditions`, `clock` → `step_control`, `agent` → `link_report` → `results` → `simulate`
//! (`links` is plain settings, used from `scenario` on).

#![warn(missing_docs)]

pub mod agent;
pub mod clock;
pub mod conditions;
pub mod expr;
pub mod graph;
pub mod interval;
pub mod link_events;
pub mod link_report;
pub mod links;
pub mod results;
pub mod rho;
pub mod rng;
pub mod scenario;
pub mod simulate;
pub mod spectra;
pub mod step_control;
pub mod sweep;

pub use agent::{AgentConfig, AgentStepper, StepError, TelemetryLayout};
pub use clock::{Clock, ClockCursor, ClockEntry, GridPoint, StepKind};
pub use results::{LiveViewReport, MetricsRow, PointSink, ResultWriter, Status, Summary};
pub use scenario::{Scenario, ScenarioError};
