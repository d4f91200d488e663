//! `ptbc-coordinator` as a library. The coordinator takes the scenario (resolved and validated
//! by `ptbc run`, or loaded when started by hand), creates the run's services, admits the
//! agent processes and hands each its configuration and its part of the signed graph
//! ([`admission`]), publishes the clock (grid points, step sizes, c and g at every stage) a
//! bounded window ahead of the slowest agent ([`clock_feed`]), walking the grid as the run goes
//! ([`clock_window`]), collects every agent's
//! telemetry and writes the result files — the same files `ptbc simulate` writes — and the
//! live `metrics` stream ([`collection`], [`readers`]), and watches its peers' liveness and progress
//! ([`peer_watch`]). [`session`] runs these from the arguments to the summary.
//!
//! Stdout carries a line protocol for `ptbc run` ([`launcher`]): `ready <run-id>`, then
//! `progress <done> <total> <t>` lines, then `failed <reason>` if the run failed, and
//! `done <status>` once summary.json is written.
//! Exit codes: 0 completed, 1 failed (also: the run's iceoryx2 node or root could not be set up,
//! or an outside process asked for a stop), 2 bad input, 128 + signal when interrupted.

pub mod admission;
mod args;
pub mod clock_feed;
pub mod clock_window;
pub mod collection;
pub mod control;
mod drive;
pub mod launcher;
pub mod orphan;
pub mod peer_watch;
pub mod readers;
pub mod run_info;
pub mod session;
mod stop;

pub use args::Args;
pub use session::run;
pub use stop::Stop;

pub(crate) use launcher::say;
