//! ptbc-numerics: the mathematics of ptbc with no inter-process communication — scenario files
//! and their validation, the signed graph, the expression compiler, the gain-keyed clock, the
//! agent step function, the conditions check, the in-process reference simulation and the result
//! files. Every run mode (one process or a process network) computes with exactly this code.

pub mod agent;
pub mod clock;
pub mod conditions;
pub mod expr;
pub mod graph;
pub mod links;
pub mod results;
pub mod scenario;
pub mod simulate;

pub use agent::{AgentConfig, AgentStepper, StepError, TelemetryLayout};
pub use clock::{Clock, ClockEntry, StepKind};
pub use results::{MetricsRow, ResultWriter, Status, Summary};
pub use scenario::{Scenario, ScenarioError};
