//! What the coordinator and the agent processes agree on beyond the wire types of [`crate::ipc`]:
//! the bootstrap an agent receives, clock-entry conversion, the abort codes that name a failing
//! quantity, the wait-strategy names of the command line, and default timeouts.

use crate::agent::{AgentConfig, StepError};
use crate::clock::{ClockEntry, StepKind};
use crate::ipc::{self, Topology, WaitStrategy};
use crate::scenario::{
    DisturbanceOverride, Scenario, ScenarioError, apply_disturbance_overrides, read_file,
};
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::time::Duration;

/// Spare reader/client slots on every service for outside tools (iox2, Python, viewers).
pub const EXTRA_READERS: u32 = 1;

/// Default clock window: how many grid points the coordinator publishes ahead of the slowest
/// agent's telemetry.
pub const DEFAULT_WINDOW: u32 = 16;

/// A peer that makes no progress for this long is reported as hung (SIGSTOP, deadlock, …).
pub const DEFAULT_PROGRESS_TIMEOUT: Duration = Duration::from_secs(4);

/// Waits are cut in slices this long so liveness, signals and deadlines are checked.
pub const WAIT_SLICE: Duration = Duration::from_millis(100);

/// What the coordinator hands agent i in the config handshake.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct AgentBootstrap {
    pub config: AgentConfig,
    pub topology: Topology,
    /// Agents give up when nothing moves for this long and the coordinator still looks alive.
    pub stall_timeout_ms: u64,
}

/// Loads a scenario with the command line's disturbance overrides, exactly as every ptbc
/// process must, so they all validate the same thing.
pub fn load_scenario(
    path: Option<&Path>,
    no_disturbance: bool,
    overrides: &[DisturbanceOverride],
) -> Result<Scenario, ScenarioError> {
    let (mut file, origin) = read_file(path)?;
    apply_disturbance_overrides(&mut file, no_disturbance, overrides);
    Scenario::from_file(file).map_err(|kind| ScenarioError { origin, kind })
}

/// The communication topology of a scenario: agent i reads exactly its graph neighbours.
pub fn topology(scenario: &Scenario, window: u32) -> Result<Topology, ipc::TopologyError> {
    let neighbours = (0..scenario.n_agents())
        .map(|i| {
            scenario
                .graph
                .neighbours(i)
                .iter()
                .map(|nb| nb.agent as u32)
                .collect()
        })
        .collect();
    Ok(Topology::new(neighbours, window)?.with_extra_readers(EXTRA_READERS))
}

pub fn to_wire(e: &ClockEntry) -> ipc::ClockEntry {
    ipc::ClockEntry {
        step: e.index,
        kind: e.kind as u32,
        _reserved: 0,
        t: e.t,
        h: e.h,
        c: e.c,
        g: e.g,
    }
}

/// `None` for an abort entry; `Err` for a kind this build does not know.
pub fn from_wire(w: &ipc::ClockEntry) -> Result<Option<ClockEntry>, u32> {
    if w.kind == ipc::ClockKind::Abort as u32 {
        return Ok(None);
    }
    let kind = StepKind::from_u32(w.kind).ok_or(w.kind)?;
    Ok(Some(ClockEntry {
        index: w.step,
        kind,
        t: w.t,
        h: w.h,
        c: w.c,
        g: w.g,
    }))
}

/// Quantities an abort code can name.
const QUANTITIES: [&str; 11] = [
    "x",
    "xhat",
    "d",
    "dhat",
    "y",
    "yhat",
    "u",
    "w",
    "what",
    "telemetry",
    "state",
];

/// Abort codes: 0 unspecified, 1 interrupted, 2 transport failure, 3 protocol violation,
/// 1000·(q + 1) + component for a non-finite value of quantity q.
pub mod abort_code {
    pub const UNSPECIFIED: u32 = 0;
    pub const INTERRUPTED: u32 = 1;
    pub const TRANSPORT: u32 = 2;
    pub const PROTOCOL: u32 = 3;
    pub const CONFIG: u32 = 4;
}

pub fn step_error_code(e: &StepError) -> u32 {
    match e {
        StepError::NonFinite {
            quantity,
            component,
            ..
        } => {
            let q = QUANTITIES.iter().position(|n| n == quantity).unwrap_or(9) as u32;
            1000 * (q + 1) + (*component as u32).min(999)
        }
        StepError::BadStage { .. } => abort_code::PROTOCOL,
    }
}

/// A person's reading of an abort code.
pub fn describe_abort_code(code: u32) -> String {
    match code {
        abort_code::UNSPECIFIED => "gave up (see its log)".into(),
        abort_code::INTERRUPTED => "was interrupted by a signal".into(),
        abort_code::TRANSPORT => "lost its iceoryx2 transport (see its log)".into(),
        abort_code::PROTOCOL => "saw a protocol violation (see its log)".into(),
        abort_code::CONFIG => "could not use its configuration (see its log)".into(),
        c if c >= 1000 => {
            let q = QUANTITIES
                .get((c / 1000 - 1) as usize)
                .unwrap_or(&"a value");
            format!("computed a non-finite {q}[{}]", c % 1000)
        }
        c => format!("aborted with code {c}"),
    }
}

/// `block`, `spin-block`, `yield` with a spin budget in microseconds.
pub fn wait_strategy(name: &str, spin_us: u64) -> Result<WaitStrategy, String> {
    match name {
        "block" => Ok(WaitStrategy::Block),
        "spin-block" => Ok(WaitStrategy::SpinThenBlock {
            spin: Duration::from_micros(spin_us),
        }),
        "yield" => Ok(WaitStrategy::Yield),
        other => Err(format!(
            "unknown wait strategy `{other}`: use block, spin-block or yield"
        )),
    }
}
