//! Folder listing with errors that name the folder.

use std::path::Path;

use crate::error::{DataError, Result};

/// Requires `path` to be a folder.
pub fn require_dir(path: &Path, hint: &str) -> Result<()> {
    if path.is_dir() {
        Ok(())
    } else {
        Err(DataError::MissingDir { path: path.to_path_buf(), hint: hint.to_string() })
    }
}

/// Sorted file names (not paths) in `dir` ending with `ext`. Hidden files are skipped;
/// any other file that lacks the extension is an error (nothing is silently dropped).
pub fn list_files(dir: &Path, ext: &str, hint: &str) -> Result<Vec<String>> {
    require_dir(dir, hint)?;
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(|e| DataError::io(dir, e))? {
        let entry = entry.map_err(|e| DataError::io(dir, e))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        if name.starts_with('.') || entry.path().is_dir() {
            continue;
        }
        if !name.ends_with(ext) {
            return Err(DataError::MissingFile {
                path: entry.path(),
                hint: format!("unexpected file in {}: every entry must end with {ext}", dir.display()),
            });
        }
        out.push(name);
    }
    out.sort();
    Ok(out)
}

/// Sorted sub-folder names of `dir`.
pub fn list_dirs(dir: &Path, hint: &str) -> Result<Vec<String>> {
    require_dir(dir, hint)?;
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(|e| DataError::io(dir, e))? {
        let entry = entry.map_err(|e| DataError::io(dir, e))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        if !name.starts_with('.') && entry.path().is_dir() {
            out.push(name);
        }
    }
    out.sort();
    Ok(out)
}
