//! The crate's error type.

use std::path::PathBuf;

/// A key whose stored shape differs from the one the module expects.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MismatchedKey {
    /// The state-dict key as it appears in the file.
    pub key: String,
    /// The shape the module expects.
    pub expected: Vec<usize>,
    /// The shape stored in the file.
    pub found: Vec<usize>,
}

impl std::fmt::Display for MismatchedKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} (expected {:?}, found {:?})", self.key, self.expected, self.found)
    }
}

fn join_keys(keys: &[String]) -> String {
    if keys.is_empty() {
        "none".to_string()
    } else {
        keys.join(", ")
    }
}

fn join_mismatched(keys: &[MismatchedKey]) -> String {
    if keys.is_empty() {
        "none".to_string()
    } else {
        keys.iter().map(ToString::to_string).collect::<Vec<_>>().join(", ")
    }
}

/// Errors of the model crate.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// A tensor did not have the expected shape.
    #[error("shape mismatch: expected {expected}, found {found}")]
    Shape {
        /// What was expected, in words or as dims.
        expected: String,
        /// What was found.
        found: String,
    },
    /// A state dict does not fit the module.
    #[error(
        "weights do not fit the model: missing [{}]; unexpected [{}]; mis-shaped [{}]",
        join_keys(missing),
        join_keys(unexpected),
        join_mismatched(mismatched)
    )]
    Weights {
        /// Keys the module needs that the file lacks.
        missing: Vec<String>,
        /// Keys in the file the module does not use.
        unexpected: Vec<String>,
        /// Keys present with the wrong shape.
        mismatched: Vec<MismatchedKey>,
    },
    /// An invalid configuration value.
    #[error("invalid configuration: {0}")]
    Config(String),
    /// A file could not be parsed.
    #[error("cannot parse {path}: {reason}")]
    Format {
        /// The file.
        path: PathBuf,
        /// Why.
        reason: String,
    },
    /// A file's checksum differs from the pinned one.
    #[error("checksum mismatch for {path}: expected sha256 {expected}, found {found}")]
    Checksum {
        /// The file.
        path: PathBuf,
        /// The pinned digest (hex).
        expected: String,
        /// The computed digest (hex).
        found: String,
    },
    /// An external command (pip, python) failed.
    #[error("command `{command}` failed: {reason}")]
    Command {
        /// The command line.
        command: String,
        /// Exit status or stderr excerpt.
        reason: String,
    },
    /// An I/O error on a path.
    #[error("I/O error on {path}: {source}")]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
}

impl ModelError {
    /// Wraps an I/O error with the path it concerns.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io { path: path.into(), source }
    }

    /// A shape error from two displayable shapes.
    pub fn shape(expected: impl std::fmt::Debug, found: impl std::fmt::Debug) -> Self {
        Self::Shape { expected: format!("{expected:?}"), found: format!("{found:?}") }
    }
}

/// Result alias of the crate.
pub type Result<T> = std::result::Result<T, ModelError>;
