//! magvlaq's file primitives: the one atomic file writer, and [`FileError`], the error
//! of a file that cannot be read or holds the wrong thing.
//!
//! The atomic writer: a reader sees the old content or the new, never
//! a torn file, and a failed write leaves what was at the path as it was.
//!
//! [`write_atomic_with`] writes a temporary file in the target's folder (named after the
//! target, `.NAME.XXXXXX.tmp`), through a buffer; with [`Durability::Durable`] it flushes
//! the file to disk (fsync), renames it over the target and syncs the folder so that the
//! rename itself survives a crash. [`Durability::Regenerable`] skips both syncs, for bulk
//! output that a seed regenerates (the synthetic world's tens of thousands of files:
//! measured ~1.2 ms per file for the two syncs on the build VM, about 30 s of the demo's
//! world). The rename is atomic either way. The folder must exist (the callers that make
//! folders say so).

use std::io::Write;
use std::path::{Path, PathBuf};

mod file_error;
pub use file_error::FileError;

/// A failed write: the file or folder and the OS error.
#[derive(Debug, thiserror::Error)]
#[error("{}: {source}", path.display())]
pub struct Error {
    /// The file (or its folder, for a failure to create the temporary file or to sync it).
    pub path: PathBuf,
    /// What the OS said.
    #[source]
    pub source: std::io::Error,
}

/// `Result` of this crate.
pub type Result<T> = std::result::Result<T, Error>;

/// How hard a write tries to survive a crash (both are atomic).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Durability {
    /// fsync the file before the rename, then the folder after it: what a run's results,
    /// checkpoints and indexes need.
    Durable,
    /// No syncs: after a crash the file may be empty, never torn; for output a seed
    /// regenerates.
    Regenerable,
}

fn at(path: &Path) -> impl FnOnce(std::io::Error) -> Error + '_ {
    move |source| Error { path: path.to_path_buf(), source }
}

/// The folder a path's file lives in (`.` for a bare name).
fn folder(path: &Path) -> PathBuf {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    }
}

/// Writes `bytes` to `path` atomically and durably.
pub fn write_atomic(path: impl AsRef<Path>, bytes: &[u8]) -> Result<()> {
    write_atomic_with(path, Durability::Durable, &mut |w: &mut dyn Write| w.write_all(bytes))
}

/// As [`write_atomic`], the content produced by `write` (through a buffer, so that large
/// files need not be held in memory), as durable as `durability` says.
pub fn write_atomic_with(
    path: impl AsRef<Path>,
    durability: Durability,
    write: &mut dyn FnMut(&mut dyn Write) -> std::io::Result<()>,
) -> Result<()> {
    let path = path.as_ref();
    let dir = folder(path);
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let mut tmp =
        tempfile::Builder::new().prefix(&format!(".{name}.")).suffix(".tmp").tempfile_in(&dir).map_err(at(&dir))?;
    {
        let mut buffered = std::io::BufWriter::new(tmp.as_file_mut());
        write(&mut buffered).and_then(|()| buffered.flush()).map_err(at(path))?;
    }
    if durability == Durability::Durable {
        tmp.as_file().sync_all().map_err(at(path))?;
    }
    // On failure `tmp` is dropped, which removes the temporary file.
    tmp.persist(path).map_err(|e| Error { path: path.to_path_buf(), source: e.error })?;
    if durability == Durability::Durable {
        sync_folder(&dir)?;
    }
    Ok(())
}

/// Places the file `src` at `dst` atomically, sharing its bytes on disk: a hard link made
/// under a temp name in `dst`'s folder, then renamed over `dst` (and the folder synced).
/// Where the file system cannot link (another device, no hard links), the bytes are copied
/// instead, still atomically. Safe for files that are only ever replaced by rename, never
/// edited in place. `dst`'s folder must exist.
pub fn link_atomic(src: &Path, dst: &Path) -> Result<()> {
    let dir = folder(dst);
    // A fresh temp name: the temp file tempfile creates is removed first, then the link
    // takes its name (nothing else writes into this folder meanwhile).
    let tmp = tempfile::Builder::new().prefix(".link").tempfile_in(&dir).map_err(at(&dir))?;
    let tmp_path = tmp.into_temp_path();
    std::fs::remove_file(&tmp_path).map_err(at(&tmp_path))?;
    if std::fs::hard_link(src, &tmp_path).is_err() {
        std::fs::copy(src, &tmp_path).map_err(at(src))?;
        std::fs::File::open(&tmp_path).and_then(|f| f.sync_all()).map_err(at(&tmp_path))?;
    }
    // `TempPath` removes the temp name if the rename fails; after it succeeds there is
    // nothing left to remove.
    tmp_path.persist(dst).map_err(|e| Error { path: dst.to_path_buf(), source: e.error })?;
    sync_folder(&dir)
}

/// Syncs a folder's entries (the renames into it) to disk; nothing to do off Unix.
fn sync_folder(dir: &Path) -> Result<()> {
    #[cfg(unix)]
    std::fs::File::open(dir).and_then(|d| d.sync_all()).map_err(at(dir))?;
    #[cfg(not(unix))]
    let _ = dir;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(dir: &Path) -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(dir)
            .expect("ls")
            .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    }

    #[test]
    fn replaces_content_and_leaves_no_temp_file() {
        let dir = tempfile::tempdir().expect("tmp");
        let path = dir.path().join("results.json");
        write_atomic(&path, b"first").expect("first");
        write_atomic(&path, b"second, longer").expect("second");
        assert_eq!(std::fs::read(&path).expect("read"), b"second, longer");
        let regen = dir.path().join("tile.png");
        write_atomic_with(&regen, Durability::Regenerable, &mut |w| w.write_all(b"png")).expect("regenerable");
        assert_eq!(std::fs::read(&regen).expect("read"), b"png");
        assert_eq!(names(dir.path()), ["results.json", "tile.png"]);
    }

    #[test]
    fn a_failing_writer_keeps_the_old_file_and_names_the_path() {
        let dir = tempfile::tempdir().expect("tmp");
        let path = dir.path().join("index.bin");
        write_atomic(&path, b"old").expect("old");
        let e = write_atomic_with(&path, Durability::Durable, &mut |w| {
            w.write_all(b"partial")?;
            Err(std::io::Error::other("disk full"))
        })
        .expect_err("writer fails");
        assert_eq!(e.path, path);
        assert!(e.to_string().contains("index.bin") && e.to_string().contains("disk full"), "{e}");
        assert_eq!(std::fs::read(&path).expect("read"), b"old");
        assert_eq!(names(dir.path()), ["index.bin"]);
    }

    #[test]
    fn missing_directory_is_an_error_naming_it() {
        let dir = tempfile::tempdir().expect("tmp");
        let path = dir.path().join("no_such_dir").join("r.md");
        let e = write_atomic(&path, b"x").expect_err("no folder");
        assert!(e.path.ends_with("no_such_dir"), "{e}");
        assert!(!path.exists());
    }

    #[test]
    fn a_linked_file_replaces_the_old_one_and_survives_its_source() {
        let dir = tempfile::tempdir().expect("tmp");
        std::fs::create_dir_all(dir.path().join("a")).expect("a");
        std::fs::create_dir_all(dir.path().join("b")).expect("b");
        let (src, dst) = (dir.path().join("a/src.bin"), dir.path().join("b/dst.bin"));
        write_atomic(&src, b"new bytes").expect("src");
        write_atomic(&dst, b"old").expect("dst");
        link_atomic(&src, &dst).expect("link");
        assert_eq!(std::fs::read(&dst).expect("read"), b"new bytes");
        // Replacing or removing the source leaves the linked copy as it was.
        write_atomic(&src, b"later").expect("rewrite");
        std::fs::remove_dir_all(dir.path().join("a")).expect("rm");
        assert_eq!(std::fs::read(&dst).expect("read"), b"new bytes");
        assert_eq!(names(&dir.path().join("b")), ["dst.bin"]);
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
