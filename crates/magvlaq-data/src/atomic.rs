//! Atomic file writes through magvlaq-io's one writer (temp file, fsync, rename, folder
//! sync), making the target's folder first.

use std::path::Path;

use crate::error::{DataError, Result};

/// The folder of `path` (`.` for a bare name), created when missing.
fn make_folder(path: &Path) -> Result<()> {
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e))
}

/// Writes `bytes` to `path` atomically and durably: readers see the old file or the new
/// one, never a partial write; on error nothing already at `path` is lost. Missing folders
/// are created.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    make_folder(path)?;
    magvlaq_io::write_atomic(path, bytes).map_err(DataError::from)
}

/// Places the file `src` at `dst` atomically, sharing its bytes on disk (a hard link, or a
/// copy where the file system cannot link; see [`magvlaq_io::link_atomic`]). Missing
/// folders are created. Safe for files that are only ever replaced by rename.
pub fn link_atomic(src: &Path, dst: &Path) -> Result<()> {
    make_folder(dst)?;
    magvlaq_io::link_atomic(src, dst).map_err(DataError::from)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// What this wrapper adds to magvlaq-io's writer (tested there): the missing folders
    /// of both the written and the linked file are made, and errors name the file.
    #[test]
    fn writes_and_links_make_their_folders() {
        let dir = tempfile::tempdir().expect("tmp");
        let (src, dst) = (dir.path().join("a/b/src.bin"), dir.path().join("c/dst.bin"));
        write_atomic(&src, b"bytes").expect("src");
        link_atomic(&src, &dst).expect("link");
        assert_eq!(std::fs::read(&dst).expect("read"), b"bytes");
        let e = link_atomic(&dir.path().join("nope.bin"), &dst).expect_err("missing source");
        assert!(e.to_string().contains("nope.bin"), "{e}");
        assert_eq!(std::fs::read(&dst).expect("read"), b"bytes");
    }
}
