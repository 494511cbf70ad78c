//! The arithmetic of the frozen encoders' fused inference path.

use magvlaq_kernels::rows::DenseLinear;

/// How the dense layers of frozen blocks compute when they run on the fused CPU path
/// (inference and the frozen prefix of training; blocks with a gradient always run in
/// f32).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FrozenPrecision {
    /// f32 throughout (the default; the official code's arithmetic).
    #[default]
    F32,
    /// Dense-layer operands rounded to bfloat16, sums in f32: `vdpbf16ps` where the CPU
    /// has AVX512-BF16 (about 2x the f32 layers), an f32 emulation of the same arithmetic
    /// elsewhere (no faster than f32). Attention, LayerNorm and GELU stay f32.
    Bf16,
}

impl FrozenPrecision {
    /// Whether this is the default (left out of saved configs, so their hashes stay).
    pub fn is_default(&self) -> bool {
        *self == Self::default()
    }

    /// Puts a dense layer snapshot into this precision: bf16, or f32 against a weight
    /// packed once where the CPU runs that faster (`DenseLinear::prepack`: AVX2 + FMA
    /// without AVX-512; same sums, in another order).
    pub fn apply(self, layer: &mut DenseLinear) {
        match self {
            Self::Bf16 => layer.to_bf16(),
            Self::F32 => layer.prepack(),
        }
    }

    /// Every value, as configs spell it.
    pub const NAMES: &'static str = "f32 or bf16";

    /// Short name, as configs spell it.
    pub fn name(self) -> &'static str {
        match self {
            Self::F32 => "f32",
            Self::Bf16 => "bf16",
        }
    }
}

impl std::str::FromStr for FrozenPrecision {
    type Err = String;

    /// `f32` or `bf16` (the CLI's `--frozen-precision`).
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "f32" => Ok(Self::F32),
            "bf16" => Ok(Self::Bf16),
            other => Err(format!("frozen precision {other:?}: {}", Self::NAMES)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_parse_back() {
        for p in [FrozenPrecision::F32, FrozenPrecision::Bf16] {
            assert_eq!(p.name().parse::<FrozenPrecision>(), Ok(p));
        }
        let e = "fp8".parse::<FrozenPrecision>().unwrap_err();
        assert!(e.contains("fp8") && e.contains("bf16"), "{e}");
    }
}
