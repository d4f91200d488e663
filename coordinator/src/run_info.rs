//! `DIR/run.json`: what an outside reader needs to attach to the run while it is going.
//!
//! Written once, right after the coordinator has created its services (so a reader that finds
//! the file can open `metrics` and the telemetry streams at once) and before any agent is
//! admitted. The run id is otherwise only known at the end (`summary.json`, `execution.run_id`).
//! Written to a temporary file and renamed, so a reader never sees half a file; a run.json left
//! by an earlier run in the same directory is replaced.
//!
//! ```json
//! {
//!   "run_id": "0123456789abcdef",
//!   "iceoryx2_prefix": "ptbc_0123456789abcdef_",
//!   "iceoryx2_root": "/dev/shm/iceoryx2-1000/",
//!   "coordinator_pid": 4242,
//!   "agents": 10,
//!   "grid_points": 9680,
//!   "telemetry": { "n": 3, "m": 2, "len": 19, "layout": "y(m) yhat(m) x(n) xhat(n) u(n) w(n) what(n)" }
//! }
//! ```

use crate::session::RunFailure;
use anyhow::Context;
use ptbc_numerics::results;
use ptbc_numerics::{Clock, Scenario, TelemetryLayout};
use ptbc_runtime::ipc::{self, RunId};
use std::path::Path;

pub fn write(dir: &Path, run: RunId, scenario: &Scenario, clock: &Clock) -> anyhow::Result<()> {
    let (n, m) = (scenario.n(), scenario.m());
    // A reader needs the root as much as the prefix: it is this user's (see ipc::iceoryx2_root).
    let root = ipc::iceoryx2_root()?.to_string_lossy().into_owned();
    let info = serde_json::json!({
        "run_id": run.to_string(),
        "iceoryx2_prefix": run.prefix(),
        "iceoryx2_root": root,
        "coordinator_pid": std::process::id(),
        "agents": scenario.n_agents(),
        "grid_points": clock.len(),
        "telemetry": {
            "n": n,
            "m": m,
            "len": TelemetryLayout::of(scenario).len(),
            "layout": TelemetryLayout::DESCRIPTION,
        },
    });
    let path = dir.join("run.json");
    let text = serde_json::to_string_pretty(&info).context("serialising run.json")?;
    results::write_atomic(&path, (text + "\n").as_bytes())
        .map_err(|e| RunFailure(format!("writing {}: {e}", path.display())).into())
}
