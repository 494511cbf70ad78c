//! Atomic file writes through magvlaq-io's one writer: a reader sees the old content or
//! the new, never a torn file; results, indexes and stores are written durably.

use std::io::Write;
use std::path::Path;

use magvlaq_io::Durability;

use crate::error::{Result, RetrievalError};

fn io_err(e: magvlaq_io::Error) -> RetrievalError {
    RetrievalError::Io { path: e.path, source: e.source }
}

/// Writes `bytes` to `path` atomically: a temporary file in the same directory is
/// written, flushed to disk (fsync), renamed over `path`, and (on Unix) the directory is
/// synced so that the rename itself survives a crash. On failure the temporary file is
/// removed and `path` is untouched.
pub fn write_atomic(path: impl AsRef<Path>, bytes: &[u8]) -> Result<()> {
    magvlaq_io::write_atomic(path, bytes).map_err(io_err)
}

/// As [`write_atomic`], the content produced by `write` (through a buffer), so that large
/// files need not be held in memory.
pub fn write_atomic_with(
    path: impl AsRef<Path>,
    write: &mut dyn FnMut(&mut dyn Write) -> std::io::Result<()>,
) -> Result<()> {
    magvlaq_io::write_atomic_with(path, Durability::Durable, write).map_err(io_err)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn replaces_content_and_leaves_no_temp_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("results.json");
        write_atomic(&path, b"first").unwrap();
        write_atomic(&path, b"second, longer").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"second, longer");
        let names: Vec<String> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        assert_eq!(names, vec!["results.json".to_string()]);
    }

    #[test]
    fn missing_directory_is_an_error_naming_it() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("no_such_dir").join("r.md");
        let e = write_atomic(&path, b"x").unwrap_err();
        assert!(matches!(&e, RetrievalError::Io { path: p, .. } if p.ends_with("no_such_dir")));
        assert!(!path.exists());
    }
}
