//! The one CPU feature probe: which vector extension every kernel family dispatches to
//! (attention, row operations, k-NN dot blocks), the run-time switch for loops written for
//! the auto-vectoriser, and the feature list `magvlaq doctor` prints.

/// Defines `$name($args)` calling `$inner($args)` compiled for AVX-512 or AVX2 + FMA when
/// the CPU has them (the inner loops are written for the auto-vectoriser), else for the
/// baseline target. Exported for the kernels of other crates (GeM pooling's rows).
#[macro_export]
macro_rules! multiversion {
    ($name:ident => $inner:ident($($arg:ident: $ty:ty),*)) => {
        fn $name($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx2,fma")]
                fn avx512($($arg: $ty),*) {
                    $inner($($arg),*)
                }
                #[target_feature(enable = "avx2,fma")]
                fn avx2($($arg: $ty),*) {
                    $inner($($arg),*)
                }
                match $crate::cpu::isa() {
                    // SAFETY: `isa` detected these features on this CPU.
                    $crate::cpu::Isa::Avx512 => return unsafe { avx512($($arg),*) },
                    // SAFETY: as above.
                    $crate::cpu::Isa::Avx2 => return unsafe { avx2($($arg),*) },
                    $crate::cpu::Isa::Portable => {}
                }
            }
            $inner($($arg),*)
        }
    };
}

/// The widest vector extension the kernels use on this CPU.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Isa {
    /// AVX-512F (with AVX2, FMA and F16C, which every AVX-512 CPU has; all are checked).
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    Avx512,
    /// AVX2 + FMA + F16C (F16C comes with every AVX2 CPU but is checked all the same).
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    Avx2,
    /// Plain Rust for the target's baseline (SSE2 on x86-64, NEON on aarch64).
    Portable,
}

impl Isa {
    /// The level in one word, as the README's benchmark tables name it.
    pub fn level(self) -> &'static str {
        match self {
            Isa::Avx512 => "AVX-512",
            Isa::Avx2 => "AVX2+FMA",
            Isa::Portable if cfg!(target_arch = "aarch64") => "NEON (the kernels run their portable path)",
            Isa::Portable => "none (portable kernels)",
        }
    }

    /// The kernels' name for the path, with its width.
    pub fn path(self) -> &'static str {
        match self {
            Isa::Avx512 => "avx512 (16 lanes)",
            Isa::Avx2 => "avx2+fma (8 lanes)",
            Isa::Portable => "portable",
        }
    }
}

/// Environment variable that caps the level every kernel family dispatches to:
/// `avx512`, `avx2` or `portable` (a level above the CPU's changes nothing). For
/// benchmarks and bug reports: the AVX2 paths on an AVX-512 machine, or the portable ones
/// anywhere. Read once, at the first kernel call. It covers this crate's kernels (and
/// the bf16 path); the `gemm` crate's products pick their own level.
pub const SIMD_CAP_VAR: &str = "MAGVLAQ_SIMD";

/// The level the kernels use (computed once): the probe's answer for this CPU, capped by
/// [`SIMD_CAP_VAR`] when it is set. A value that names no level is reported on stderr and
/// ignored.
pub fn isa() -> Isa {
    static ISA: std::sync::OnceLock<Isa> = std::sync::OnceLock::new();
    *ISA.get_or_init(|| {
        let cpu = level_of(&features());
        match std::env::var(SIMD_CAP_VAR) {
            Err(_) => cpu,
            Ok(name) => match parse_level(&name) {
                Some(cap) => capped(cpu, cap),
                None => {
                    eprintln!("magvlaq: {SIMD_CAP_VAR}={name:?} is not avx512, avx2 or portable; ignored");
                    cpu
                }
            },
        }
    })
}

/// The CPU's level before any cap (what [`isa`] gives without [`SIMD_CAP_VAR`]).
pub fn cpu_level() -> Isa {
    level_of(&features())
}

/// A level by its [`SIMD_CAP_VAR`] name (case-insensitive; `avx2+fma` and `none` too).
pub fn parse_level(name: &str) -> Option<Isa> {
    match name.trim().to_ascii_lowercase().as_str() {
        "avx512" | "avx-512" => Some(Isa::Avx512),
        "avx2" | "avx2+fma" => Some(Isa::Avx2),
        "portable" | "none" => Some(Isa::Portable),
        _ => None,
    }
}

/// The lower of the CPU's level and the cap.
pub fn capped(cpu: Isa, cap: Isa) -> Isa {
    let rank = |l: Isa| match l {
        Isa::Portable => 0,
        Isa::Avx2 => 1,
        Isa::Avx512 => 2,
    };
    if rank(cap) < rank(cpu) {
        cap
    } else {
        cpu
    }
}

/// The level a CPU with these [`features`] gets (name, present).
pub fn level_of(features: &[(&str, bool)]) -> Isa {
    let has = |name: &str| features.iter().any(|(f, on)| *f == name && *on);
    match (has("avx2") && has("fma") && has("f16c"), has("avx512f")) {
        (true, true) => Isa::Avx512,
        (true, false) => Isa::Avx2,
        (false, _) => Isa::Portable,
    }
}

/// Whether this CPU can run a kernel written for `level` (the portable one everywhere).
pub fn supports(level: Isa) -> bool {
    match level {
        Isa::Portable => true,
        Isa::Avx2 => isa() != Isa::Portable,
        Isa::Avx512 => isa() == Isa::Avx512,
    }
}

/// x86 and ARM features that decide a kernel path or a future one (name, present).
pub fn features() -> Vec<(&'static str, bool)> {
    #[cfg(target_arch = "x86_64")]
    {
        vec![
            ("avx2", is_x86_feature_detected!("avx2")),
            ("fma", is_x86_feature_detected!("fma")),
            ("f16c", is_x86_feature_detected!("f16c")),
            ("avx512f", is_x86_feature_detected!("avx512f")),
            ("avx512bw", is_x86_feature_detected!("avx512bw")),
            ("avx512bf16", is_x86_feature_detected!("avx512bf16")),
            ("avxvnni", is_x86_feature_detected!("avxvnni")),
        ]
    }
    #[cfg(target_arch = "aarch64")]
    {
        vec![
            ("neon", std::arch::is_aarch64_feature_detected!("neon")),
            ("bf16", std::arch::is_aarch64_feature_detected!("bf16")),
            ("fp16", std::arch::is_aarch64_feature_detected!("fp16")),
        ]
    }
    #[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
    {
        Vec::new()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cap_lowers_the_level_and_never_raises_it() {
        use Isa::*;
        for (cpu, cap, want) in [
            (Avx512, Avx2, Avx2),
            (Avx512, Portable, Portable),
            (Avx512, Avx512, Avx512),
            (Avx2, Avx512, Avx2),
            (Avx2, Portable, Portable),
            (Portable, Avx512, Portable),
        ] {
            assert_eq!(capped(cpu, cap), want, "{cpu:?} capped at {cap:?}");
        }
        assert_eq!(parse_level("AVX2"), Some(Avx2));
        assert_eq!(parse_level(" avx512 "), Some(Avx512));
        assert_eq!(parse_level("avx2+fma"), Some(Avx2));
        assert_eq!(parse_level("portable"), Some(Portable));
        assert_eq!(parse_level("sse4"), None);
        assert_eq!(parse_level(""), None);
    }

    #[test]
    fn the_probe_agrees_with_std() {
        #[cfg(target_arch = "x86_64")]
        {
            let fma = is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma");
            let want = match (fma && is_x86_feature_detected!("f16c"), is_x86_feature_detected!("avx512f")) {
                (true, true) => Isa::Avx512,
                (true, false) => Isa::Avx2,
                _ => Isa::Portable,
            };
            assert_eq!(cpu_level(), want);
        }
        let cap = std::env::var(SIMD_CAP_VAR).ok().and_then(|v| parse_level(&v));
        assert_eq!(isa(), cap.map_or(cpu_level(), |c| capped(cpu_level(), c)));
        #[cfg(not(target_arch = "x86_64"))]
        assert_eq!(isa(), Isa::Portable);
        assert!(supports(Isa::Portable) && supports(isa()));
        println!("cpu probe: {} ({})", isa().level(), isa().path());
    }

    #[test]
    fn levels_name_the_widest_path() {
        let x86 = |avx2, fma, f16c, avx512f| [("avx2", avx2), ("fma", fma), ("f16c", f16c), ("avx512f", avx512f)];
        assert_eq!(level_of(&x86(true, true, true, true)), Isa::Avx512);
        assert_eq!(level_of(&x86(true, true, true, false)), Isa::Avx2);
        assert_eq!(level_of(&x86(true, false, true, false)), Isa::Portable);
        assert_eq!(level_of(&x86(true, true, false, true)), Isa::Portable);
        assert_eq!(Isa::Avx512.level(), "AVX-512");
        assert_eq!(Isa::Avx2.level(), "AVX2+FMA");
        assert_eq!(Isa::Avx512.path(), "avx512 (16 lanes)");
        if cfg!(target_arch = "x86_64") {
            assert_eq!(Isa::Portable.level(), "none (portable kernels)");
        }
    }
}
