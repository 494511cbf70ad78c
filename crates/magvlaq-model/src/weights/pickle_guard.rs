//! What a torch checkpoint's pickle may hold: tensors and plain containers only.
//!
//! The `.pth` reader (burn's pure-Rust pickle reader) never runs code: a call such as
//! `os.system(...)` in a pickle becomes an opaque value naming the callable. Such a value
//! is still refused here, with its place in the checkpoint, because a state dict has no
//! business holding one: the file is hostile or not a state dict (a whole pickled module).

use std::path::Path;

use burn::store::pytorch_reader::{PickleValue, PytorchReader};

use crate::error::{ModelError, Result};

/// Python types a checkpoint may hold beside plain containers and scalars: tensors and
/// their storages, shapes, devices, wide integers and numpy scalars (training
/// checkpoints keep e.g. the best metric as one).
const DATA_TYPES: &[&str] = &[
    "torch.Tensor",
    "torch.TypedStorage",
    "torch.UntypedStorage",
    "torch.Size",
    "torch.device",
    "int",
    "numpy.dtype",
    "numpy.core.multiarray.scalar",
    "numpy._core.multiarray.scalar",
];

/// torch dtypes, which a checkpoint may name as values (`torch.float32`, ...).
const TORCH_DTYPES: &[&str] = &[
    "float16",
    "float32",
    "float64",
    "bfloat16",
    "half",
    "float",
    "double",
    "int8",
    "int16",
    "int32",
    "int64",
    "uint8",
    "bool",
    "long",
    "short",
    "complex64",
    "complex128",
];

/// Whether a value of this Python type is data (not a callable or an instance).
fn is_data_type(name: &str) -> bool {
    DATA_TYPES.contains(&name) || name.strip_prefix("torch.").is_some_and(|d| TORCH_DTYPES.contains(&d))
}

/// The first value of `v` (depth first, keys in sorted order) that is not a tensor, a plain
/// container or a scalar: `(where, python type)`.
fn first_foreign(v: &PickleValue, at: &str) -> Option<(String, String)> {
    let place = |k: &str| if at.is_empty() { k.to_string() } else { format!("{at}.{k}") };
    match v {
        PickleValue::Unsupported(name) if !is_data_type(name) => {
            Some((if at.is_empty() { "the top level".to_string() } else { format!("`{at}`") }, name.clone()))
        }
        PickleValue::List(items) => {
            items.iter().enumerate().find_map(|(i, x)| first_foreign(x, &place(&i.to_string())))
        }
        PickleValue::Dict(map) => {
            let mut keys: Vec<&String> = map.keys().collect();
            keys.sort();
            keys.into_iter().find_map(|k| first_foreign(&map[k], &place(k)))
        }
        _ => None,
    }
}

/// Refuses a torch checkpoint whose pickle holds anything but tensors, plain containers
/// (dict, list, tuple) and scalars, naming the file, the place and the Python type.
pub fn check_plain_pickle(path: &Path) -> Result<()> {
    let root = PytorchReader::read_pickle_data(path, None)
        .map_err(|e| ModelError::Format { path: path.to_path_buf(), reason: e.to_string() })?;
    match first_foreign(&root, "") {
        None => Ok(()),
        Some((at, name)) => Err(ModelError::Format {
            path: path.to_path_buf(),
            reason: format!(
                "the checkpoint holds a `{name}` object at {at}; magvlaq reads only tensors and plain \
                 containers from a pickle and never runs its code. Save the weights alone \
                 (torch.save(model.state_dict(), ...)) or as safetensors"
            ),
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    #[test]
    fn finds_the_first_foreign_value_with_its_place() {
        let tensor = PickleValue::Unsupported("torch.Tensor".into());
        let mut inner = HashMap::new();
        inner.insert("w".to_string(), tensor.clone());
        inner.insert("dtype".to_string(), PickleValue::Unsupported("torch.float32".into()));
        inner.insert("list".to_string(), PickleValue::List(vec![PickleValue::Int(1), PickleValue::None]));
        let mut root = HashMap::new();
        root.insert("state_dict".to_string(), PickleValue::Dict(inner.clone()));
        assert_eq!(first_foreign(&PickleValue::Dict(root.clone()), ""), None);
        inner.insert(
            "hooks".to_string(),
            PickleValue::List(vec![PickleValue::Int(0), PickleValue::Unsupported("posix.system".into())]),
        );
        root.insert("state_dict".to_string(), PickleValue::Dict(inner));
        assert_eq!(
            first_foreign(&PickleValue::Dict(root), ""),
            Some(("`state_dict.hooks.1`".to_string(), "posix.system".to_string()))
        );
        assert_eq!(
            first_foreign(&PickleValue::Unsupported("builtins.eval".into()), ""),
            Some(("the top level".to_string(), "builtins.eval".to_string()))
        );
        assert!(!is_data_type("torch.load") && is_data_type("torch.bfloat16") && is_data_type("torch.Tensor"));
    }
}
