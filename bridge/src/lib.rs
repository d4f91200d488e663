//! ptbc-bridge: a run over several hosts. Inside a host nothing changes (iceoryx2 shared
//! memory); what crosses hosts — the estimates of agents with neighbours elsewhere, the clock,
//! telemetry, readiness and aborts — goes over Zenoh, numbered and checked. The only crate of
//! the workspace that links Zenoh: `ptbc host` and `ptbc run --hosts` start its binary,
//! `ptbc-host`.
//!
//! `daemon` (one per machine: start requests, the secret, one run at a time), `host_side`
//! (a host's end of a run: the coordinator's stand-in and the agents), `launcher_side` (the
//! launcher's end: the remote agents' stand-ins), `relay` (the estimates across hosts and the
//! wake-ups), `wire` (keys and messages), `zlink` (the Zenoh session).

pub mod daemon;
pub mod host_side;
pub mod launcher_side;
pub mod relay;
pub mod wire;
pub mod zlink;
