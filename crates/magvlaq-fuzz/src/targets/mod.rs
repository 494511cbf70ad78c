//! The fuzz targets, one per format a user's files or a client's request reach.

mod calibration;
mod devkit;
mod form;
mod index;
mod text;
mod weights;

use std::path::{Path, PathBuf};

use crate::{FuzzError, Outcome, Target};

/// Names of every target, in the order `all` runs them.
pub const NAMES: [&str; 11] =
    ["tile_name", "oxts", "points", "pcd_bin", "calibration", "devkit", "safetensors", "pth", "onnx", "index", "form"];

/// Builds the target called `name` (temporary folders and fixtures it needs included).
pub fn build(name: &str) -> Result<Box<dyn Target>, FuzzError> {
    Ok(match name {
        "tile_name" => Box::new(text::TileName),
        "oxts" => Box::new(text::Oxts),
        "points" => Box::new(text::Points::kitti()),
        "pcd_bin" => Box::new(text::Points::nuscenes()),
        "calibration" => Box::new(calibration::Calibration::new()?),
        "devkit" => Box::new(devkit::Devkit::new()?),
        "safetensors" => Box::new(weights::Safetensors::new()?),
        "pth" => Box::new(weights::Pth::new()?),
        "onnx" => Box::new(weights::Onnx),
        "index" => Box::new(index::IndexFiles::new()?),
        "form" => Box::new(form::Form::new()?),
        other => return Err(FuzzError::UnknownTarget(other.to_string(), NAMES.join(", "))),
    })
}

/// The committed corpus folder of a target: `crates/magvlaq-fuzz/corpus/<name>`.
pub fn corpus_dir(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("corpus").join(name)
}

/// Where the file-based targets keep their files: `$MAGVLAQ_FUZZ_TMP`, else `/dev/shm`
/// (memory; writing each input there is several times faster than to a disk), else the
/// system's temporary folder.
pub(crate) fn scratch_dir() -> std::io::Result<tempfile::TempDir> {
    if let Some(dir) = std::env::var_os(SCRATCH_ENV) {
        return tempfile::tempdir_in(dir);
    }
    let shm = Path::new(SHM_DIR);
    if shm.is_dir() {
        if let Ok(d) = tempfile::tempdir_in(shm) {
            return Ok(d);
        }
    }
    tempfile::tempdir()
}

/// Environment variable naming the scratch folder.
pub const SCRATCH_ENV: &str = "MAGVLAQ_FUZZ_TMP";
/// The memory-backed folder used when it exists.
const SHM_DIR: &str = "/dev/shm";

/// `Ok` as accepted, `Err` as refused: a reader's result as an [`Outcome`].
pub(crate) fn outcome<T, E>(r: Result<T, E>) -> Outcome {
    if r.is_ok() {
        Outcome::Accepted
    } else {
        Outcome::Refused
    }
}

/// A set-up error of `target`.
pub(crate) fn setup(target: &'static str) -> impl Fn(String) -> FuzzError {
    move |reason| FuzzError::Setup { target, reason }
}

/// Splits an input into a selector (its first byte, picking one of `n` files or modes)
/// and the rest.
pub(crate) fn select(input: &[u8], n: usize) -> (usize, &[u8]) {
    match input.split_first() {
        Some((b, rest)) => (usize::from(*b) % n, rest),
        None => (0, input),
    }
}

/// `[selector] + bytes`: a seed for a target that uses [`select`].
pub(crate) fn with_selector(selector: usize, bytes: &[u8]) -> Vec<u8> {
    let mut v = vec![selector as u8];
    v.extend_from_slice(bytes);
    v
}
