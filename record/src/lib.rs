//! Recordings and live views of a ptbc run in the tools robotics people use: the run's channels
//! ([`channels`]: metrics, clock, links, each agent) as an MCAP file ([`mcap_file`], opened by
//! Foxglove, PlotJuggler and the `mcap` libraries) and live over the Foxglove WebSocket protocol
//! ([`live`]). Each is a [`ptbc_numerics::PointSink`] of the
//! result writer, so every run mode (simulate, run, compare) records the same messages, and
//! none changes a result file.

pub mod channels;
pub mod live;
pub mod mcap_file;

pub use live::LiveServer;
pub use mcap_file::McapRecorder;
use std::path::{Path, PathBuf};
use thiserror::Error;

/// Why a recording could not be made.
#[derive(Debug, Error)]
pub enum RecordError {
    /// The file could not be created or written.
    #[error("writing {path}: {error}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The error.
        error: std::io::Error,
    },
    /// The live server could not listen.
    #[error("--foxglove {addr}: {error}")]
    Listen {
        /// The address asked for.
        addr: std::net::SocketAddr,
        /// The error.
        error: std::io::Error,
    },
    /// The MCAP writer failed.
    #[error("writing {path}: {error}")]
    Mcap {
        /// The file.
        path: PathBuf,
        /// The error.
        error: mcap::McapError,
    },
}

impl RecordError {
    fn io(path: &Path, error: std::io::Error) -> Self {
        Self::Io {
            path: path.to_path_buf(),
            error,
        }
    }

    fn mcap(path: &Path, error: mcap::McapError) -> Self {
        Self::Mcap {
            path: path.to_path_buf(),
            error,
        }
    }
}
