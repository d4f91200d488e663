//! Peer liveness: which nodes of a run exist, whether a peer is dead, and dead-node cleanup.
//!
//! iceoryx2 decides alive/dead from a lock held by the node's process: a SIGKILLed process shows
//! up as `Dead` at once, a SIGSTOPped one stays `Alive` (hangs need deadlines, not this module).
//! A node that exited cleanly is gone from the list.

use iceoryx2::node::{NodeState, NodeView};
use iceoryx2::prelude::{CallbackProgression, ipc};

use super::run::{Node, RunError, RunId, run_config};

/// What iceoryx2 knows about a node.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PeerState {
    Alive,
    /// Its process died without cleaning up; [`cleanup_dead_nodes`] removes its resources.
    Dead,
    /// This process may not inspect it (other user).
    Inaccessible,
    /// Inconsistent files, e.g. a node in the middle of being created or torn down.
    Undefined,
}

/// One node of a run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NodeInfo {
    /// Node name; empty when the details could not be read.
    pub name: String,
    pub pid: Option<i32>,
    pub state: PeerState,
    /// iceoryx2's unique node id (decimal).
    pub id: String,
}

/// Failures while inspecting or cleaning a run's nodes.
#[derive(Debug, thiserror::Error)]
pub enum LivenessError {
    #[error(transparent)]
    Run(#[from] RunError),
    #[error("run {run}: listing nodes failed: {source}")]
    List {
        run: RunId,
        #[source]
        source: iceoryx2::node::NodeListFailure,
    },
}

/// All nodes of `run` with their state.
pub fn list_nodes(run: RunId) -> Result<Vec<NodeInfo>, LivenessError> {
    let cfg = run_config(run)?;
    let mut out = Vec::new();
    Node::list(&cfg, |state| {
        out.push(describe(&state));
        CallbackProgression::Continue
    })
    .map_err(|source| LivenessError::List { run, source })?;
    Ok(out)
}

fn describe(state: &NodeState<ipc::Service>) -> NodeInfo {
    let (details, state_kind) = match state {
        NodeState::Alive(v) => (v.details().clone(), PeerState::Alive),
        NodeState::Dead(v) => (v.details().clone(), PeerState::Dead),
        NodeState::Inaccessible(_) => (None, PeerState::Inaccessible),
        NodeState::Undefined(_) => (None, PeerState::Undefined),
    };
    NodeInfo {
        name: details
            .as_ref()
            .map(|d| d.name().as_str().to_owned())
            .unwrap_or_default(),
        pid: details.as_ref().map(|d| d.process_id().value()),
        state: state_kind,
        id: state.node_id().value().to_string(),
    }
}

/// State of the peer node called `name` (e.g. `ptbc-agent-3`); `None` if no such node exists
/// (never started, or exited cleanly). Should several nodes carry the name, an alive one wins.
pub fn peer_state(run: RunId, name: &str) -> Result<Option<PeerState>, LivenessError> {
    let rank = |s: PeerState| match s {
        PeerState::Alive => 3,
        PeerState::Inaccessible => 2,
        PeerState::Undefined => 1,
        PeerState::Dead => 0,
    };
    Ok(list_nodes(run)?
        .into_iter()
        .filter(|n| n.name == name)
        .map(|n| n.state)
        .max_by_key(|&s| rank(s)))
}

/// Outcome of a dead-node cleanup.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DeadNodeCleanup {
    pub cleaned: usize,
    pub failed: usize,
}

/// Removes the resources of all dead nodes of `run`.
///
/// This is also what makes iceoryx2 send `notifier_dead_event` to the listeners of a dead
/// peer's notifiers, so a coordinator that suspects a dead agent should call it.
pub fn cleanup_dead_nodes(run: RunId) -> Result<DeadNodeCleanup, LivenessError> {
    let cfg = run_config(run)?;
    let mut report = DeadNodeCleanup::default();
    Node::list(&cfg, |state| {
        if let NodeState::Dead(view) = state {
            let name = view
                .details()
                .as_ref()
                .map(|d| d.name().as_str().to_owned())
                .unwrap_or_default();
            match view.try_remove_stale_resources() {
                Ok(()) => report.cleaned += 1,
                Err(e) => {
                    tracing::warn!(%run, node = %name, "dead-node cleanup failed: {e:?}");
                    report.failed += 1;
                }
            }
        }
        CallbackProgression::Continue
    })
    .map_err(|source| LivenessError::List { run, source })?;
    Ok(report)
}
