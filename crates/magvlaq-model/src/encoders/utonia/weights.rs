//! Utonia state dicts (the released `utonia.pth`, a zip pickle `{"config", "state_dict"}`,
//! or a safetensors conversion) onto [`Utonia`], with every missing, unexpected and
//! mis-shaped key listed on failure.

use std::path::Path;

use burn::module::Param;
use burn::nn::{LayerNorm, Linear};

use super::model::Utonia;
use super::neighbours::KERNEL_VOLUME;
use super::sparse_conv::SubMConv3d;
use crate::error::{ModelError, Result};
use crate::weights::loader::{strip_prefixes, Loader};
use crate::weights::state_dict::{read_pth, read_safetensors, RawTensor, StateDict};

/// Top-level key of the released checkpoint.
pub const CHECKPOINT_KEY: &str = "state_dict";
/// Wrapper prefixes stripped when every key carries one (DDP, MAG-VLAQ's `backbone.`).
const STRIP_PREFIXES: [&str; 3] = ["module.", "backbone.", "model."];

/// Reads a Utonia state dict: `.safetensors`, or a torch checkpoint (under `state_dict`
/// when present, as in the released file).
pub fn read_utonia_state_dict(path: &Path) -> Result<StateDict> {
    if path.extension().and_then(|e| e.to_str()) == Some("safetensors") {
        return read_safetensors(path);
    }
    read_pth(path, Some(CHECKPOINT_KEY)).or_else(|_| read_pth(path, None))
}

impl Loader<'_> {
    /// torch `[out, in]` -> burn `[in, out]`.
    fn linear(&mut self, linear: &mut Linear, prefix: &str) {
        let [d_in, d_out] = linear.weight.shape().dims();
        if let Some(t) = self.take(&format!("{prefix}.weight"), &[d_out, d_in]) {
            let w = Loader::transposed(&t.data, d_out, d_in);
            linear.weight = Param::from_tensor(self.tensor(w, [d_in, d_out]));
        }
        if let Some(bias) = linear.bias.as_mut() {
            self.param(bias, &format!("{prefix}.bias"));
        }
    }

    /// spconv `[C_out, 3, 3, 3, C_in]` -> `[27, C_in, C_out]`.
    fn conv(&mut self, conv: &mut SubMConv3d, prefix: &str) {
        let [_, c_in, c_out] = conv.weight.shape().dims();
        if let Some(t) = self.take(&format!("{prefix}.weight"), &[c_out, 3, 3, 3, c_in]) {
            let mut w = vec![0.0; t.data.len()];
            for o in 0..c_out {
                for k in 0..KERNEL_VOLUME {
                    for i in 0..c_in {
                        w[(k * c_in + i) * c_out + o] = t.data[(o * KERNEL_VOLUME + k) * c_in + i];
                    }
                }
            }
            conv.weight = Param::from_tensor(self.tensor(w, [KERNEL_VOLUME, c_in, c_out]));
        }
        self.param(&mut conv.bias, &format!("{prefix}.bias"));
    }
}

/// Loads a Utonia state dict (keys as in the released checkpoint, optionally under
/// `module.` / `backbone.`) into `model`, or fails listing every missing, unexpected and
/// mis-shaped key.
pub fn load_utonia(model: Utonia, dict: StateDict) -> Result<Utonia> {
    let dict = strip_prefixes(dict, &STRIP_PREFIXES);
    let mut model = model;
    let device = model.embedding.norm.gamma.val().device();
    let mut l = Loader::new(&dict, device);
    let e = &mut model.embedding;
    l.linear(&mut e.linear, "embedding.stem.linear");
    l.norm(&mut e.norm, "embedding.stem.norm");
    if let Some(mask) = e.mask_token.as_mut() {
        l.param(mask, "embedding.mask_token");
    }
    for (s, stage) in model.stages.iter_mut().enumerate() {
        let p = format!("enc.enc{s}");
        if let Some(down) = stage.down.as_mut() {
            l.linear(&mut down.proj, &format!("{p}.down.proj"));
            l.norm(&mut down.norm, &format!("{p}.down.norm.0"));
        }
        for (i, block) in stage.blocks.iter_mut().enumerate() {
            let b = format!("{p}.block{i}");
            l.conv(&mut block.cpe.conv, &format!("{b}.cpe.0"));
            l.linear(&mut block.cpe.linear, &format!("{b}.cpe.1"));
            l.norm(&mut block.cpe.norm, &format!("{b}.cpe.2"));
            l.norm(&mut block.norm1, &format!("{b}.norm1.0"));
            l.linear(&mut block.attn.qkv, &format!("{b}.attn.qkv"));
            l.linear(&mut block.attn.proj, &format!("{b}.attn.proj"));
            l.param(&mut block.attn.rope.inv_freq, &format!("{b}.attn.rope.inv_freq"));
            l.norm(&mut block.norm2, &format!("{b}.norm2.0"));
            l.linear(&mut block.mlp.fc1, &format!("{b}.mlp.0.fc1"));
            l.linear(&mut block.mlp.fc2, &format!("{b}.mlp.0.fc2"));
        }
    }
    l.finish(&[])?;
    Ok(model)
}

/// The state dict of `model` in the reference's names and layouts (for conversion to
/// safetensors and round trips).
pub fn utonia_state_dict(model: &Utonia) -> Result<StateDict> {
    let mut out = StateDict::new();
    let mut put = |key: String, t: RawTensor| {
        out.insert(key, t);
    };
    let raw = |data: burn::tensor::TensorData| -> Result<RawTensor> {
        let shape = data.shape().to_vec();
        let v = data.convert::<f32>().try_into_vec::<f32>().map_err(ModelError::readback)?;
        RawTensor::new(shape, v)
    };
    let linear = |l: &Linear| -> Result<Vec<(String, RawTensor)>> {
        let w = raw(l.weight.val().transpose().into_data())?;
        let mut v = vec![("weight".to_string(), w)];
        if let Some(b) = &l.bias {
            v.push(("bias".to_string(), raw(b.val().into_data())?));
        }
        Ok(v)
    };
    let norm = |n: &LayerNorm| -> Result<Vec<(String, RawTensor)>> {
        let mut v = vec![("weight".to_string(), raw(n.gamma.val().into_data())?)];
        if let Some(b) = &n.beta {
            v.push(("bias".to_string(), raw(b.val().into_data())?));
        }
        Ok(v)
    };
    let mut group = |prefix: &str, parts: Vec<(String, RawTensor)>| {
        for (k, t) in parts {
            put(format!("{prefix}.{k}"), t);
        }
    };
    let e = &model.embedding;
    group("embedding.stem.linear", linear(&e.linear)?);
    group("embedding.stem.norm", norm(&e.norm)?);
    if let Some(m) = &e.mask_token {
        group("embedding", vec![("mask_token".to_string(), raw(m.val().into_data())?)]);
    }
    for (s, stage) in model.stages.iter().enumerate() {
        let p = format!("enc.enc{s}");
        if let Some(down) = &stage.down {
            group(&format!("{p}.down.proj"), linear(&down.proj)?);
            group(&format!("{p}.down.norm.0"), norm(&down.norm)?);
        }
        for (i, block) in stage.blocks.iter().enumerate() {
            let b = format!("{p}.block{i}");
            let [_, c_in, c_out] = block.cpe.conv.weight.shape().dims();
            // [27, C_in, C_out] -> [C_out, 27, C_in] -> [C_out, 3, 3, 3, C_in]
            let w = block.cpe.conv.weight.val().permute([2, 0, 1]).reshape([c_out, 3, 3, 3, c_in]);
            group(
                &format!("{b}.cpe.0"),
                vec![
                    ("weight".into(), raw(w.into_data())?),
                    ("bias".into(), raw(block.cpe.conv.bias.val().into_data())?),
                ],
            );
            group(&format!("{b}.cpe.1"), linear(&block.cpe.linear)?);
            group(&format!("{b}.cpe.2"), norm(&block.cpe.norm)?);
            group(&format!("{b}.norm1.0"), norm(&block.norm1)?);
            group(&format!("{b}.attn.qkv"), linear(&block.attn.qkv)?);
            group(&format!("{b}.attn.proj"), linear(&block.attn.proj)?);
            group(
                &format!("{b}.attn.rope"),
                vec![("inv_freq".into(), raw(block.attn.rope.inv_freq.val().into_data())?)],
            );
            group(&format!("{b}.norm2.0"), norm(&block.norm2)?);
            group(&format!("{b}.mlp.0.fc1"), linear(&block.mlp.fc1)?);
            group(&format!("{b}.mlp.0.fc2"), linear(&block.mlp.fc2)?);
        }
    }
    Ok(out)
}
