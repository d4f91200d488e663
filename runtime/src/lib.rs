//! ptbc-runtime: what turns the numerics of `ptbc-numerics` into a process network — the
//! iceoryx2 layer (services, wire types, handshake, waits, cleanup), the bootstrap an agent
//! receives, signal handling, and process and limit probing. The agent, coordinator and launcher
//! binaries build on it; the numerics crate never does.

pub mod bootstrap;
pub mod hosts;
pub mod ipc;
pub mod process_args;
pub mod procfs;
pub mod signals;
pub mod wait_args;
