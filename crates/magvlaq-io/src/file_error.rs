//! The error of a file a crate reads: it cannot be read, or what it holds is wrong. One
//! definition for the crates above (training, localisation), so their messages read the
//! same and none repeats the constructors.

use std::path::PathBuf;

/// A file that cannot be read, or whose contents are not what the reader needs.
#[derive(Debug, thiserror::Error)]
pub enum FileError {
    /// The OS refused (missing, permissions, a failed read).
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// What the OS said.
        source: std::io::Error,
    },
    /// The file was read and its contents are wrong (not the format, damaged, another
    /// model's).
    #[error("{}: {reason}", path.display())]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
}

impl FileError {
    /// An OS error on `path`.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io { path: path.into(), source }
    }

    /// Wrong contents of `path`.
    pub fn format(path: impl Into<PathBuf>, reason: impl std::fmt::Display) -> Self {
        Self::Format { path: path.into(), reason: reason.to_string() }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn messages_name_the_file_first() {
        let e = FileError::io("/runs/a/optim.safetensors", std::io::Error::from(std::io::ErrorKind::NotFound));
        assert!(e.to_string().starts_with("/runs/a/optim.safetensors: "), "{e}");
        let e = FileError::format("/runs/a/ema.safetensors", "format 7 (this build reads 1)");
        assert_eq!(e.to_string(), "/runs/a/ema.safetensors: format 7 (this build reads 1)");
    }
}
