//! ptbc-common: the numerics core shared by every ptbc process — scenario files and their
//! validation, the signed graph, the gain-keyed clock, the agent step function, the conditions
//! check, the in-process reference simulation and the result files.

pub mod agent;
pub mod clock;
pub mod conditions;
pub mod expr;
pub mod graph;
pub mod ipc;
pub mod results;
pub mod runtime;
pub mod scenario;
pub mod signals;
pub mod simulate;

pub use agent::{AgentConfig, AgentStepper, StepError, TelemetryLayout};
pub use clock::{Clock, ClockEntry, StepKind};
pub use results::{MetricsRow, ResultWriter, Status, Summary};
pub use scenario::{Scenario, ScenarioError};
