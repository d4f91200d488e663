//! Inter-process transport of ptbc on iceoryx2 0.10 shared memory.
//!
//! This module owns everything that crosses a process boundary at run time: the per-run
//! iceoryx2 namespace, the wire types, the services and their limits, the wake-up events, the
//! wait strategy, the start-up handshake, peer liveness, removal of leftovers in `/dev/shm` and
//! the user's iceoryx2 root ([`iceoryx2_root`]), and the file-descriptor budget. Nothing outside
//! this module should touch iceoryx2 directly, so that the layout described here stays the
//! single source of truth.
//!
//! # Run namespace
//!
//! Every run has a random [`RunId`]; all iceoryx2 files of the run start with the prefix
//! `ptbc_<16 hex digits>_` (see [`RunId::prefix`]), so concurrent runs never see each other.
//! Service and node names below are *inside* that namespace. The node, service and event files
//! go into the iceoryx2 root of the user ([`iceoryx2_root`]: `$XDG_RUNTIME_DIR/iceoryx2/`,
//! `/dev/shm/iceoryx2-<uid>/` or `/tmp/iceoryx2-<uid>/`), so runs of different users share no folder, and every file of a
//! run is its user's alone (mode 0600, the global management segment included).
//!
//! # Nodes
//!
//! | node name            | process                                  |
//! |----------------------|------------------------------------------|
//! | `ptbc-coordinator`   | the coordinator                          |
//! | `ptbc-coordinator-control` | the coordinator's `control` subscriber |
//! | `ptbc-agent-<i>`     | agent `i` (0-based)                      |
//! | anything else        | outside tools (viewers, `iox2`, Python)  |
//!
//! # Services
//!
//! N = number of agents, W = clock window, `deg_in(i)` = number of agents that list `i` as a
//! neighbour (they read `i`'s estimate), `deg(i)` = number of neighbours of `i`, X = extra
//! reader slots reserved for outside tools ([`Topology::extra_readers`], default 1).
//! All pub/sub services have history 0 and safe overflow on; every sample carries a sequence
//! number and the receiving side reports a gap as an error (metrics: counted, see below).
//! Every user header / payload is `#[repr(C)]`, little-endian, natural alignment.
//!
//! | service               | pattern | publisher / notifier        | subscriber / listener           | payload (type name, size, align)                     | user header (type name, size, align)             | limits                                                   |
//! |-----------------------|---------|-----------------------------|---------------------------------|------------------------------------------------------|--------------------------------------------------|----------------------------------------------------------|
//! | `clock`               | pub/sub | coordinator                 | all agents (+X)                 | `ptbc::ClockEntry`, 80, 8 (fixed size)               | `ptbc::SeqHeader`, 8, 8                          | pub 1, sub N+X, nodes N+1+X, buffer W+2                   |
//! | `agent/<i>/xhat`      | pub/sub | agent i                     | agents listing i as neighbour (+X) | slice of `f64` (type name `f64`, 8, 8), length n  | `ptbc::XhatHeader`, 24, 8                        | pub 1, sub deg_in(i)+X, nodes deg_in(i)+1+X, buffer 4     |
//! | `agent/<i>/telemetry` | pub/sub | agent i                     | coordinator (+X)                | slice of `f64` (type name `f64`, 8, 8), length m     | `ptbc::TelemetryHeader`, 24, 8                   | pub 1, sub 1+X, nodes 2+X, buffer W+2                     |
//! | `metrics`             | pub/sub | coordinator                 | outside readers (up to 1+X)     | `ptbc::MetricsSample`, 56, 8 (fixed size)            | `ptbc::SeqHeader`, 8, 8                          | pub 1, sub 1+X, nodes 2+X, buffer 64, lossy by contract   |
//! | `control`             | pub/sub | agents, outside tools (X)   | coordinator (+X)                | `ptbc::ControlMsg`, 24, 8 (fixed size)               | `ptbc::SeqHeader`, 8, 8                          | pub N+X+8, sub 1+X, nodes N+1+2X+8, buffer 8 (8 for late `config` callers, who open it first) |
//! | `config`              | req/resp| agents (client) send `ptbc::Hello`, 32, 8 | coordinator (server) answers | response: slice of `u8` (`u8`, 1, 1): bincode config or UTF-8 reason | request header none; response header `ptbc::ConfigReplyHeader`, 8, 4 | servers 1, clients N+X+8, nodes N+1+X+8 (agents keep their client for the run; 8 for late callers), 2 active requests/client |
//! | `agent/<i>/wake`      | event   | coordinator, neighbours of i (+X) | agent i                    | event ids: 0 data, 1 notifier dead, 2 notifier dropped |                                               | notifiers deg(i)+1+X, listeners 1, nodes deg(i)+2+X       |
//! | `coordinator/wake`    | event   | all agents (+X)             | coordinator                     | event ids as above                                   |                                                  | notifiers N+X, listeners 1, nodes N+1+X                   |
//!
//! The sleep board (`/dev/shm/<prefix>sleepers`, [`SleepBoard`]) holds, per waiter, its sleep
//! flag, its publication counters and its wait counts; the coordinator's slot also holds the
//! run's wait regime, which the coordinator chooses for every `spin-block` waiter at once
//! ([`RegimeChooser`]).
//!
//! Who wakes whom: the coordinator notifies `agent/<i>/wake` of every agent after publishing
//! clock entries; agent i notifies `agent/<j>/wake` of every reader j of its estimate after
//! publishing it, and `coordinator/wake` after publishing telemetry or a control message.
//!
//! # Start-up protocol
//!
//! 1. Coordinator creates its node, the `config` server, the `control` and telemetry
//!    subscribers, the `clock` publisher and its wake listener, then prints `ready <run>`;
//!    only then does `ptbc run` spawn the agents (so their connect timeout covers the
//!    handshake alone, not the coordinator's set-up).
//! 2. Agent i creates its node, opens its `config` client ([`ConfigRequest::open`]) and its
//!    `control` publisher, and asks for its configuration with a [`Hello`] that carries the
//!    publisher's id ([`ConfigRequest::ask`]); the coordinator answers with the bincode of the
//!    agent's config, encoded once per agent ([`encode_config`]), or a rejection
//!    ([`ConfigServer::poll`]), and from then on takes `Ready` and `Abort` of agent i only from
//!    that publisher ([`ControlSubscriber::admit`]).
//! 3. Agent i creates all its other ports (subscribers first), then publishes
//!    `ControlKind::Ready` on `control` and notifies `coordinator/wake`.
//! 4. The coordinator waits until all N agents are ready (checking meanwhile that the admitted
//!    ones are alive) and only then publishes step 0. Because every subscriber exists before
//!    the first sample of any stream is sent, no sample needs history (history does not
//!    reliably reach late subscribers).
//! 5. The run ends with a clock entry of kind `Final` (or `Abort`); an agent that has to give up
//!    publishes `ControlKind::Abort` on `control`.
//!
//! The coordinator keeps answering `config` during the run: a late hello (an agent started by
//! hand) is rejected with a reason — id taken, id out of range, wrong run — and the run goes on.
//! An agent whose `--agents` does not match the run finds out from the service's limits before
//! it sends anything ([`HandshakeError::AgentCountMismatch`]).
//!
//! # Faults
//!
//! Every wait is cut into slices of `runtime::WAIT_SLICE`; after a quiet slice each process
//! checks what can have gone wrong, so nothing waits unboundedly.
//!
//! | fault                          | noticed by  | how                                                                 |
//! |--------------------------------|-------------|---------------------------------------------------------------------|
//! | agent killed / crashed         | coordinator | its node is `Dead` in [`list_nodes`] (matched by name and pid)       |
//! | agent stopped / hung           | coordinator | no grid point for `--progress-timeout`; `/proc` state `T` names it   |
//! | agent gives up (non-finite, …) | coordinator | `ControlKind::Abort` with step and code (quantity, component, NaN/±inf), from the agent's own publisher |
//! | outside process on `control`   | coordinator | a `Ready`/`Abort` not from the named agent's admitted publisher is forged: logged and ignored; a `Stop` ends the run as `interrupted`, recorded as unverified |
//! | coordinator killed             | agents      | [`peer_state`] of `ptbc-coordinator` is `Dead` or gone               |
//! | coordinator stopped / hung     | `ptbc run`, agents | launcher: `/proc` state `T` and no output for the progress timeout; agents: no progress for their stall timeout |
//! | launcher killed                | coordinator | parent-death signal (SIGTERM): stops in order, then removes the run's files itself |
//!
//! A stopped run's coordinator publishes an `Abort` clock entry; agents exit on it. Leftovers of
//! runs whose processes were all killed are removed by `ptbc clean` ([`clean_stale`]), which
//! never touches a run with a live node.

mod cleanup;
mod fds;
mod handshake;
mod liveness;
mod messages;
mod regime;
mod root;
mod run;
mod sleepers;
mod streams;
mod topology;
mod wait;
mod wake;

pub use cleanup::{
    CleanupError, CleanupReport, LiveNodes, RunResources, clean_stale, list_run_files,
    list_run_resources, list_runs, list_stale_runs, remove_run_resources,
};
pub use fds::{
    FdLimit, FdLimitError, PortCounts, UNLIMITED, ensure_fd_limit, estimate_fds, open_fd_count,
};
pub use handshake::{
    Admitted, ConfigLease, ConfigRequest, ConfigServer, GIVE_UP_CHECK, HandshakeError,
    RejectReason, encode_config, request_config_with,
};
pub use liveness::{
    DeadNodeCleanup, LivenessError, NodeInfo, PeerState, cleanup_dead_nodes, list_nodes, peer_state,
};
pub use messages::{
    ClockKind, ClockSample, ConfigReplyHeader, ControlKind, ControlMsg, Hello, MetricsSample,
    SeqHeader, TelemetryHeader, XhatHeader,
};
pub use regime::{Regime, RegimeCell, RegimeChooser};
pub use root::{RootError, iceoryx2_root};
pub use run::{
    COORDINATOR_CONTROL_NODE, COORDINATOR_NODE, Node, RunError, RunId, RunIdParseError,
    agent_node_name, create_node, init_iceoryx2_logging, run_config,
};
pub use sleepers::{
    Counter, Doorbell, SleepBoard, SleepBoardError, Slept, announce_awake, announce_sleep,
    is_sleeping, sleep_on, wake_sleeper,
};
pub use streams::{
    ClockPublisher, ClockSubscriber, ControlPublisher, ControlSubscriber, MetricsPublisher,
    MetricsReader, MetricsSubscriber, ReceivedControl, StreamError, TelemetryPublisher,
    TelemetrySubscriber, XhatPublisher, XhatSubscriber, service_names,
};
pub use topology::{Topology, TopologyError};
pub use wait::{
    DEFAULT_SPIN, MAX_BLOCK_SLICE, SpinAdapt, WaitError, WaitStrategy, YIELD_POLL_BUDGET,
};
pub use wake::{WakeError, WakeListener, Waker, event_ids};

#[cfg(test)]
mod tests;
