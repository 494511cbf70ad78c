//! This process's memory and CPU time, for the benchmarks' peak figures and the training
//! steps' cores busy.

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

/// CPU seconds (user + system, every thread) this process has used so far (`getrusage`);
/// NaN where unavailable. Over an interval, the difference divided by the wall time is
/// the number of cores kept busy ([`CoresBusy`]).
pub fn cpu_seconds() -> f64 {
    #[cfg(unix)]
    {
        // SAFETY: getrusage writes one rusage struct into the zeroed value it is given.
        let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
        // SAFETY: as above; RUSAGE_SELF is always valid.
        if unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut usage) } != 0 {
            return f64::NAN;
        }
        let secs = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
        secs(usage.ru_utime) + secs(usage.ru_stime)
    }
    #[cfg(not(unix))]
    {
        f64::NAN
    }
}

/// Cores kept busy over an interval: CPU seconds used / wall seconds elapsed since
/// [`CoresBusy::start`] (2.0: both cores of a 2-core machine all the time).
#[derive(Debug, Clone, Copy)]
pub struct CoresBusy {
    wall: std::time::Instant,
    cpu: f64,
}

impl CoresBusy {
    /// Starts an interval now.
    pub fn start() -> Self {
        Self { wall: std::time::Instant::now(), cpu: cpu_seconds() }
    }

    /// The cores busy since the start (NaN where CPU time is unavailable).
    pub fn cores(&self) -> f64 {
        (cpu_seconds() - self.cpu) / self.wall.elapsed().as_secs_f64().max(1e-9)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A thread spinning for the interval adds at least half its wall time to the
    /// process's CPU time, and no interval shows more cores busy than the machine has
    /// (other tests of this binary run beside it, so only these bounds are firm).
    #[test]
    fn spinning_counts_as_busy_cores() {
        let spin = |ms: u128| {
            let t = std::time::Instant::now();
            let mut x = 0u64;
            while t.elapsed().as_millis() < ms {
                x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
            }
            x
        };
        let cpus = std::thread::available_parallelism().map_or(1, |n| n.get()) as f64;
        let before = cpu_seconds();
        let busy = CoresBusy::start();
        spin(300);
        let cores = busy.cores();
        let used = cpu_seconds() - before;
        assert!(before.is_finite() && before >= 0.0, "cpu seconds {before}");
        assert!(used >= 0.15, "300 ms of spinning added {used} s of CPU time");
        assert!(cores >= 0.5 && cores <= cpus + 0.5, "{cores} cores busy on {cpus} CPUs");
    }
}
