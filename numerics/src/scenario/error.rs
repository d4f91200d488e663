//! Why a scenario could not be loaded: the error types every part of loading and validation
//! returns.

use super::limits::MAX_SCENARIO_BYTES;
use crate::expr::ExprError;
use crate::graph::GraphError;
use thiserror::Error;

/// What is wrong with a scenario, without saying which file it came from.
#[derive(Debug, Error)]
pub enum ScenarioErrorKind {
    /// The file could not be read.
    #[error("cannot read the file: {0}")]
    Io(#[from] std::io::Error),
    /// The file exceeds [`MAX_SCENARIO_BYTES`].
    #[error("the file is {size} bytes; scenario files are limited to {MAX_SCENARIO_BYTES} bytes")]
    TooLarge {
        /// Size of the file in bytes.
        size: u64,
    },
    /// The file is not UTF-8.
    #[error("the file is not valid UTF-8 text (byte {offset}): a scenario is a TOML text file")]
    NotText {
        /// Offset of the first byte that is not valid UTF-8.
        offset: usize,
    },
    /// TOML syntax or a key of the wrong type, on one paragraph.
    #[error("{0}")]
    Syntax(String),
    /// One key has a value validation refuses.
    #[error("{field}: {message}")]
    Invalid {
        /// The key, with the agent or edge index where there is one (`network.edges[3].weight`).
        field: String,
        /// What is wrong with it.
        message: String,
    },
    /// The signed graph is unusable (disconnected, not structurally balanced…).
    #[error(transparent)]
    Graph(#[from] GraphError),
    /// An expression of `dynamics.f` does not compile.
    #[error(transparent)]
    Expr(#[from] ExprError),
}

/// A scenario that could not be loaded; `origin` is the file name or `<default>`.
#[derive(Debug, Error)]
#[error("scenario {origin}: {kind}")]
pub struct ScenarioError {
    /// The file name, or `<default: paper-example-1>` for the embedded example.
    pub origin: String,
    /// What is wrong.
    pub kind: ScenarioErrorKind,
}

impl ScenarioError {
    /// The key the problem is in, when it is one key.
    pub fn field(&self) -> Option<&str> {
        match &self.kind {
            ScenarioErrorKind::Invalid { field, .. } => Some(field),
            _ => None,
        }
    }
}

/// The `Invalid` error of one key.
pub(super) fn invalid(field: impl Into<String>, message: impl Into<String>) -> ScenarioErrorKind {
    ScenarioErrorKind::Invalid {
        field: field.into(),
        message: message.into(),
    }
}
