//! What long commands say while they work: progress bars on a terminal, plain timed lines
//! when stderr is not a terminal (a log file, CI), nothing with `--quiet`. Everything goes
//! to stderr; stdout keeps the result (a table, JSON).

use std::io::{IsTerminal, Write};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};

/// The shortest time between two plain progress lines of one phase.
pub const PLAIN_INTERVAL: Duration = Duration::from_secs(30);
const BAR_TEMPLATE: &str = "{msg} [{bar:30}] {pos}/{len} {elapsed} elapsed, eta {eta}";
const SPINNER_TEMPLATE: &str = "{spinner} {msg} {elapsed}";

/// How progress is shown.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// indicatif bars (stderr is a terminal).
    Bars,
    /// One line per phase start and end, and a progress line at most every interval.
    Lines,
    /// Nothing.
    Quiet,
}

/// The progress reporter of one command.
pub struct Ui {
    mode: Mode,
    multi: MultiProgress,
    out: Mutex<Box<dyn Write + Send>>,
    interval: Duration,
}

impl Ui {
    /// Bars on a terminal, lines otherwise, nothing when `quiet`.
    pub fn detect(quiet: bool) -> Self {
        let mode = if quiet {
            Mode::Quiet
        } else if std::io::stderr().is_terminal() {
            Mode::Bars
        } else {
            Mode::Lines
        };
        Self::new(mode, Box::new(std::io::stderr()), PLAIN_INTERVAL)
    }

    /// A reporter writing its lines to `out` (bars always draw to stderr).
    pub fn new(mode: Mode, out: Box<dyn Write + Send>, interval: Duration) -> Self {
        let multi = MultiProgress::new();
        if mode != Mode::Bars {
            multi.set_draw_target(ProgressDrawTarget::hidden());
        }
        Self { mode, multi, out: Mutex::new(out), interval }
    }

    /// One line (above the bars on a terminal).
    pub fn say(&self, line: &str) {
        match self.mode {
            Mode::Quiet => {}
            Mode::Bars => {
                if self.multi.println(line).is_err() {
                    eprintln!("{line}");
                }
            }
            Mode::Lines => {
                if let Ok(mut out) = self.out.lock() {
                    // A closed stderr is no reason to stop the work.
                    let _ = writeln!(out, "{line}");
                    let _ = out.flush();
                }
            }
        }
    }

    /// A phase with `total` units of work (0: unknown, a spinner); says that it starts.
    pub fn phase(&self, name: &str, total: u64) -> Phase<'_> {
        let bar = (self.mode == Mode::Bars).then(|| {
            let b = self.multi.add(if total == 0 { ProgressBar::new_spinner() } else { ProgressBar::new(total) });
            let template = if total == 0 { SPINNER_TEMPLATE } else { BAR_TEMPLATE };
            if let Ok(style) = ProgressStyle::with_template(template) {
                b.set_style(style.progress_chars("=> "));
            }
            b.set_message(name.to_string());
            b.enable_steady_tick(Duration::from_millis(250));
            b
        });
        if self.mode == Mode::Lines {
            self.say(&format!("{name}: started"));
        }
        let now = Instant::now();
        Phase {
            ui: self,
            name: name.to_string(),
            started: now,
            bar,
            state: Mutex::new(LineState { last: now, done: 0, total, note: String::new() }),
        }
    }
}

struct LineState {
    last: Instant,
    done: u64,
    total: u64,
    note: String,
}

/// One phase of a command (see [`Ui::phase`]).
pub struct Phase<'a> {
    ui: &'a Ui,
    name: String,
    started: Instant,
    bar: Option<ProgressBar>,
    state: Mutex<LineState>,
}

impl Phase<'_> {
    /// `done` of `total` units are finished.
    pub fn set(&self, done: u64, total: u64) {
        if let Some(b) = &self.bar {
            b.set_length(total);
            b.set_position(done);
            return;
        }
        let line = {
            let Ok(mut s) = self.state.lock() else { return };
            s.done = done;
            s.total = total;
            let now = Instant::now();
            if now.duration_since(s.last) < self.ui.interval || done >= total {
                return;
            }
            s.last = now;
            progress_line(&self.name, done, total, self.started.elapsed(), &s.note)
        };
        self.ui.say(&line);
    }

    /// What the phase is doing now (shown beside the bar, or in the next progress line).
    pub fn note(&self, note: &str) {
        match &self.bar {
            Some(b) => b.set_message(format!("{}: {note}", self.name)),
            None => {
                if let Ok(mut s) = self.state.lock() {
                    s.note = note.to_string();
                }
            }
        }
    }

    /// Ends the phase with one line, `"<name>: <summary> (<time>)"`; returns its seconds.
    pub fn finish(self, summary: &str) -> f64 {
        let seconds = self.started.elapsed().as_secs_f64();
        if let Some(b) = &self.bar {
            b.finish_and_clear();
            self.ui.multi.remove(b);
        }
        self.ui.say(&format!("{}: {summary} ({})", self.name, duration(seconds)));
        seconds
    }
}

/// `"name: 120/536 (22%), 1 min 5 s elapsed, about 3 min 50 s left; note"`.
pub fn progress_line(name: &str, done: u64, total: u64, elapsed: Duration, note: &str) -> String {
    let pct = if total == 0 { 0.0 } else { 100.0 * done as f64 / total as f64 };
    let mut line = format!("{name}: {done}/{total} ({pct:.0}%), {} elapsed", duration(elapsed.as_secs_f64()));
    if let Some(left) = eta(done, total, elapsed) {
        line.push_str(&format!(", about {} left", duration(left.as_secs_f64())));
    }
    if !note.is_empty() {
        line.push_str("; ");
        line.push_str(note);
    }
    line
}

/// The time left at a constant rate (None before the first unit or past the end).
pub fn eta(done: u64, total: u64, elapsed: Duration) -> Option<Duration> {
    if done == 0 || done > total {
        return None;
    }
    Some(elapsed.mul_f64((total - done) as f64 / done as f64))
}

/// `"42 s"`, `"3 min 5 s"`, `"1 h 2 min"`.
pub fn duration(seconds: f64) -> String {
    let s = seconds.max(0.0).round() as u64;
    match s {
        0..=59 => format!("{s} s"),
        60..=3599 => format!("{} min {} s", s / 60, s % 60),
        _ => format!("{} h {} min", s / 3600, (s % 3600) / 60),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    /// A writer the test can read back.
    #[derive(Clone, Default)]
    struct Shared(Arc<Mutex<Vec<u8>>>);
    impl Write for Shared {
        fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
            self.0.lock().map_err(|_| std::io::Error::other("poisoned"))?.extend_from_slice(buf);
            Ok(buf.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }
    impl Shared {
        fn lines(&self) -> Vec<String> {
            let bytes = self.0.lock().map(|b| b.clone()).unwrap_or_default();
            String::from_utf8_lossy(&bytes).lines().map(str::to_string).collect()
        }
    }

    #[test]
    fn durations_read_as_people_write_them() {
        assert_eq!(duration(0.4), "0 s");
        assert_eq!(duration(59.4), "59 s");
        assert_eq!(duration(185.0), "3 min 5 s");
        assert_eq!(duration(3720.0), "1 h 2 min");
    }

    #[test]
    fn eta_is_linear_and_absent_without_progress() {
        assert_eq!(eta(0, 10, Duration::from_secs(5)), None);
        assert_eq!(eta(11, 10, Duration::from_secs(5)), None);
        // 1 of 4 done in 10 s: 30 s left.
        assert_eq!(eta(1, 4, Duration::from_secs(10)), Some(Duration::from_secs(30)));
        assert_eq!(eta(4, 4, Duration::from_secs(10)), Some(Duration::ZERO));
    }

    #[test]
    fn progress_line_has_counts_time_and_note() {
        let line = progress_line("training", 134, 536, Duration::from_secs(60), "epoch 1");
        assert_eq!(line, "training: 134/536 (25%), 1 min 0 s elapsed, about 3 min 0 s left; epoch 1");
    }

    #[test]
    fn plain_lines_are_throttled_and_end_with_the_summary() {
        let sink = Shared::default();
        // An interval of zero: every unfinished update prints.
        let ui = Ui::new(Mode::Lines, Box::new(sink.clone()), Duration::ZERO);
        let p = ui.phase("world", 4);
        p.note("sequence 1");
        p.set(1, 4);
        p.set(4, 4); // the end prints nothing: finish says it
        p.finish("2 sequences");
        let lines = sink.lines();
        assert_eq!(lines.len(), 3, "{lines:?}");
        assert_eq!(lines[0], "world: started");
        assert!(lines[1].starts_with("world: 1/4 (25%)") && lines[1].ends_with("; sequence 1"), "{lines:?}");
        assert!(lines[2].starts_with("world: 2 sequences ("), "{lines:?}");

        // A long interval: only the start and the end.
        let sink = Shared::default();
        let ui = Ui::new(Mode::Lines, Box::new(sink.clone()), Duration::from_secs(3600));
        let p = ui.phase("training", 100);
        for i in 0..100 {
            p.set(i, 100);
        }
        p.finish("done");
        assert_eq!(sink.lines().len(), 2, "{:?}", sink.lines());
    }

    #[test]
    fn quiet_says_nothing() {
        let sink = Shared::default();
        let ui = Ui::new(Mode::Quiet, Box::new(sink.clone()), Duration::ZERO);
        ui.say("hello");
        let p = ui.phase("x", 2);
        p.set(1, 2);
        p.finish("done");
        assert!(sink.lines().is_empty());
    }
}
