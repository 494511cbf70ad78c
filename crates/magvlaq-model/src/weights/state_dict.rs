//! A framework-neutral state dict: named f32 tensors read from safetensors or torch `.pth`
//! files, and written as safetensors.

use std::collections::BTreeMap;
use std::path::Path;

use burn::store::pytorch_reader::{DType as PtDType, PytorchReader};
use safetensors::{Dtype, SafeTensors};

use crate::error::{ModelError, Result};

/// One tensor: shape and row-major f32 values.
#[derive(Debug, Clone, PartialEq)]
pub struct RawTensor {
    /// Dims, outermost first.
    pub shape: Vec<usize>,
    /// Row-major values.
    pub data: Vec<f32>,
}

impl RawTensor {
    /// A tensor, checking that the value count fits the shape.
    pub fn new(shape: Vec<usize>, data: Vec<f32>) -> Result<Self> {
        let want: usize = shape.iter().product();
        if want != data.len() {
            return Err(ModelError::shape(&shape, data.len()));
        }
        Ok(Self { shape, data })
    }
}

/// Named tensors in key order.
pub type StateDict = BTreeMap<String, RawTensor>;

fn format_err(path: &Path, reason: impl ToString) -> ModelError {
    ModelError::Format { path: path.to_path_buf(), reason: reason.to_string() }
}

fn f32_from_le(bytes: &[u8], width: usize, conv: impl Fn(&[u8]) -> f32) -> Vec<f32> {
    bytes.chunks_exact(width).map(conv).collect()
}

fn le2(b: &[u8]) -> [u8; 2] {
    [b[0], b[1]]
}

fn le4(b: &[u8]) -> [u8; 4] {
    [b[0], b[1], b[2], b[3]]
}

fn le8(b: &[u8]) -> [u8; 8] {
    [b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]
}

/// Decodes little-endian float bytes of a named dtype into f32 values.
fn decode(bytes: &[u8], dtype: &str, path: &Path, key: &str) -> Result<Vec<f32>> {
    Ok(match dtype {
        "f32" => f32_from_le(bytes, 4, |b| f32::from_le_bytes(le4(b))),
        "f64" => f32_from_le(bytes, 8, |b| f64::from_le_bytes(le8(b)) as f32),
        "f16" => f32_from_le(bytes, 2, |b| half::f16::from_le_bytes(le2(b)).to_f32()),
        "bf16" => f32_from_le(bytes, 2, |b| half::bf16::from_le_bytes(le2(b)).to_f32()),
        other => return Err(format_err(path, format!("tensor {key}: unsupported dtype {other}"))),
    })
}

/// Reads every floating-point tensor of a safetensors file (f32, f64, f16, bf16).
pub fn read_safetensors(path: &Path) -> Result<StateDict> {
    let bytes = std::fs::read(path).map_err(|e| ModelError::io(path, e))?;
    let st = SafeTensors::deserialize(&bytes).map_err(|e| format_err(path, e))?;
    let mut out = StateDict::new();
    for (name, view) in st.tensors() {
        let dtype = match view.dtype() {
            Dtype::F32 => "f32",
            Dtype::F64 => "f64",
            Dtype::F16 => "f16",
            Dtype::BF16 => "bf16",
            _ => continue,
        };
        let data = decode(view.data(), dtype, path, &name)?;
        out.insert(name, RawTensor::new(view.shape().to_vec(), data)?);
    }
    Ok(out)
}

/// Reads every floating-point tensor of a torch `.pth` / `.pt` checkpoint (zip, legacy or
/// tar pickle), optionally under a top-level key such as `"model"` or `"state_dict"`. No
/// code in the pickle runs; a checkpoint holding anything but tensors, plain containers
/// and scalars (anywhere in the file) is refused ([`super::pickle_guard`]).
pub fn read_pth(path: &Path, top_level_key: Option<&str>) -> Result<StateDict> {
    super::pickle_guard::check_plain_pickle(path)?;
    let reader = match top_level_key {
        Some(key) => PytorchReader::with_top_level_key(path, key),
        None => PytorchReader::new(path),
    }
    .map_err(|e| format_err(path, e))?;
    let mut out = StateDict::new();
    for (name, tensor) in reader.into_tensors() {
        let dtype = match tensor.dtype() {
            PtDType::F32 => "f32",
            PtDType::F64 => "f64",
            PtDType::F16 => "f16",
            PtDType::BF16 => "bf16",
            _ => continue,
        };
        let bytes = tensor.read().map_err(|e| format_err(path, e))?;
        let data = decode(&bytes, dtype, path, &name)?;
        out.insert(name, RawTensor::new(tensor.shape().to_vec(), data)?);
    }
    Ok(out)
}

/// Reads a state dict by extension: `.safetensors`, else a torch checkpoint.
pub fn read_state_dict(path: &Path) -> Result<StateDict> {
    match path.extension().and_then(|e| e.to_str()) {
        Some("safetensors") => read_safetensors(path),
        _ => read_pth(path, None),
    }
}

/// Writes f32 tensors as a safetensors file.
pub fn write_safetensors(path: &Path, dict: &StateDict) -> Result<()> {
    let bytes: Vec<(String, Vec<u8>, Vec<usize>)> = dict
        .iter()
        .map(|(k, t)| {
            let b: Vec<u8> = t.data.iter().flat_map(|v| v.to_le_bytes()).collect();
            (k.clone(), b, t.shape.clone())
        })
        .collect();
    let mut views = Vec::with_capacity(bytes.len());
    for (k, b, shape) in &bytes {
        let view =
            safetensors::tensor::TensorView::new(Dtype::F32, shape.clone(), b).map_err(|e| format_err(path, e))?;
        views.push((k.clone(), view));
    }
    let out = safetensors::serialize(views, None).map_err(|e| format_err(path, e))?;
    write_file_atomic(path, &out)
}

/// Writes `bytes` to `path` atomically (creating its folder): a crash leaves the old file
/// or the new one, never half of one. The temporary file has a name of its own, so
/// processes that write the same file at once (two runs sharing a feature cache) do not
/// take each other's temporary file away; the last rename wins.
pub(crate) fn write_file_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    magvlaq_data::atomic::write_atomic(path, bytes).map_err(|e| match e {
        magvlaq_data::DataError::Io { path, source } | magvlaq_data::DataError::Write { path, source } => {
            ModelError::io(path, source)
        }
        other => ModelError::Data(other),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Writers of one file at once (two runs filling one feature cache) all succeed and
    /// leave one whole file: with a shared temporary name, one writer's rename took the
    /// other's temporary file away ("No such file or directory" on the entry).
    #[test]
    fn concurrent_writers_of_one_file_all_succeed() {
        let dir = tempfile::tempdir().expect("tmp");
        let path = dir.path().join("sub").join("entry.safetensors");
        let writers: Vec<_> = (0..8)
            .map(|w| {
                let path = path.clone();
                std::thread::spawn(move || {
                    for i in 0..25 {
                        let mut dict = StateDict::new();
                        let v = (w * 100 + i) as f32;
                        dict.insert("x".into(), RawTensor::new(vec![2, 64], vec![v; 128]).expect("tensor"));
                        write_safetensors(&path, &dict).expect("a concurrent write");
                    }
                })
            })
            .collect();
        for w in writers {
            w.join().expect("writer");
        }
        let back = read_safetensors(&path).expect("one whole file");
        let x = &back["x"];
        assert_eq!(x.shape, vec![2, 64]);
        assert!(x.data.iter().all(|v| *v == x.data[0]), "one writer's content");
        let names: Vec<_> = std::fs::read_dir(path.parent().expect("dir")).expect("ls").collect();
        assert_eq!(names.len(), 1, "no temporary file left");
    }
}
