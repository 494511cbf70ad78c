//! Atomic file writes: a temp file in the same folder, fsync, rename.

use std::io::Write;
use std::path::Path;

use crate::error::{DataError, Result};

/// Writes `bytes` to `path` atomically: readers see the old file or the new one, never a
/// partial write; on error nothing already at `path` is lost.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e))?;
    let mut tmp = tempfile::NamedTempFile::new_in(dir).map_err(|e| DataError::io(dir, e))?;
    tmp.write_all(bytes).map_err(|e| DataError::io(path, e))?;
    tmp.as_file().sync_all().map_err(|e| DataError::io(path, e))?;
    tmp.persist(path).map_err(|e| DataError::io(path, e.error))?;
    Ok(())
}

/// Places the file `src` at `dst` atomically, sharing its bytes on disk: a hard link made
/// under a temp name in `dst`'s folder, then renamed over `dst`. Where the file system
/// cannot link (another device, no hard links), the bytes are copied instead, still
/// atomically. Safe for files that are only ever replaced by rename, never edited in place.
pub fn link_atomic(src: &Path, dst: &Path) -> Result<()> {
    let dir = match dst.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e))?;
    // A fresh temp name: the temp file tempfile creates is removed first, then the link
    // takes its name (nothing else writes into this folder meanwhile).
    let tmp = tempfile::Builder::new().prefix(".link").tempfile_in(dir).map_err(|e| DataError::io(dir, e))?;
    let tmp_path = tmp.into_temp_path();
    std::fs::remove_file(&tmp_path).map_err(|e| DataError::io(&tmp_path, e))?;
    if std::fs::hard_link(src, &tmp_path).is_err() {
        std::fs::copy(src, &tmp_path).map_err(|e| DataError::io(src, e))?;
    }
    // `TempPath` removes the temp name if the rename fails; after it succeeds there is
    // nothing left to remove.
    tmp_path.persist(dst).map_err(|e| DataError::io(dst, e.error))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_linked_file_replaces_the_old_one_and_survives_its_source() {
        let dir = tempfile::tempdir().expect("tmp");
        let (src, dst) = (dir.path().join("a/src.bin"), dir.path().join("b/dst.bin"));
        write_atomic(&src, b"new bytes").expect("src");
        write_atomic(&dst, b"old").expect("dst");
        link_atomic(&src, &dst).expect("link");
        assert_eq!(std::fs::read(&dst).expect("read"), b"new bytes");
        // Replacing or removing the source leaves the linked copy as it was.
        write_atomic(&src, b"later").expect("rewrite");
        std::fs::remove_dir_all(dir.path().join("a")).expect("rm");
        assert_eq!(std::fs::read(&dst).expect("read"), b"new bytes");
        // No temp names are left behind.
        let names: Vec<_> =
            std::fs::read_dir(dir.path().join("b")).expect("ls").flatten().map(|e| e.file_name()).collect();
        assert_eq!(names, vec![std::ffi::OsString::from("dst.bin")]);
    }

    #[test]
    fn a_missing_source_is_an_error_and_keeps_the_old_file() {
        let dir = tempfile::tempdir().expect("tmp");
        let dst = dir.path().join("dst.bin");
        write_atomic(&dst, b"old").expect("dst");
        let e = link_atomic(&dir.path().join("nope.bin"), &dst).expect_err("missing source");
        assert!(e.to_string().contains("nope.bin"), "{e}");
        assert_eq!(std::fs::read(&dst).expect("read"), b"old");
    }
}
