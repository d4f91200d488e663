//! The run's files when the launcher is gone.
//!
//! The launcher removes a run's iceoryx2 files once every process has ended. When it is gone
//! (killed; the coordinator then got SIGTERM through its parent-death signal), the coordinator
//! does it: it waits a little for the agents to leave, then removes the files, which iceoryx2
//! refuses while any node of the run is still alive.

use ptbc_runtime::bootstrap;
use ptbc_runtime::ipc::{self, PeerState, RunId};
use std::time::{Duration, Instant};

pub fn clean_up_without_launcher(run: RunId) {
    let deadline = Instant::now() + Duration::from_secs(3);
    loop {
        let alive = ipc::list_nodes(run)
            .map(|nodes| nodes.iter().any(|n| n.state == PeerState::Alive))
            .unwrap_or(false);
        if !alive || Instant::now() >= deadline {
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    match ipc::remove_run_resources(run) {
        Ok(_) => tracing::info!(%run, "the launcher is gone; removed the run's files"),
        Err(e) => bootstrap::eprint_line(&format!(
            "ptbc-coordinator: the launcher is gone and the run's files could not be removed \
             ({e}); `ptbc clean` removes them later"
        )),
    }
}
