//! This process's memory, for the benchmarks' peak figures.

/// Peak resident set size of this process in MiB (Linux `VmHWM`), 0 where unavailable.
pub fn peak_rss_mib() -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
        .map_or(0.0, |kb| kb / 1024.0)
}

/// Requests up to this size come from malloc's heap instead of a fresh `mmap` each: the
/// training step's `[B, ~10^4, C]` tensors (~21 MB) included. 32 MiB is glibc's upper
/// limit for the threshold on 64-bit targets.
pub const MMAP_THRESHOLD_BYTES: i32 = 32 << 20;
/// Free memory at the top of malloc's heap kept for reuse up to this size instead of
/// returned to the system after every step.
pub const TRIM_THRESHOLD_BYTES: i32 = 1 << 30;

/// Tunes glibc's malloc for tensor work: with its defaults every tensor above the dynamic
/// mmap threshold is a fresh mapping whose pages fault in (zeroed by the kernel) on first
/// touch and are unmapped on free, and the heap's top is trimmed after every step, so each
/// training step pays its memory again: the head's step on the demo's shapes went from
/// 103-139 ms to 94 ms with these settings (`cargo bench -p magvlaq-model --bench
/// head_step`, `HEAD_BENCH_MALLOC=default` for the baseline). Call once at the
/// start of a program. Returns whether the settings were applied (false on other C
/// libraries, where nothing changes).
pub fn tune_allocator() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: mallopt only changes malloc's parameters; it is called before the
        // program's threads start allocating (a race would only make a setting late).
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES) == 1
                && libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES) == 1
        }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}
