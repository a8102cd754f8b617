//! Progress of the long phases (behaviour cloning, rollouts, updates, evaluations), on stderr. On a terminal:
//! redrawn bars. Without one (nohup, CI, a log file): a plain line per phase at a steady interval — phase,
//! done/total, rate, elapsed and ETA — as lerobot's and RLinf's loggers print, so a long real-size run is
//! never silent. The interval is 10 s, `ROBOFFT_PROGRESS_SECS=N` changes it (0 = no plain lines).

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use std::io::IsTerminal;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

#[derive(Clone)]
pub struct Progress(Arc<Inner>);

enum Inner {
    Bar(ProgressBar),
    Plain(Mutex<Plain>),
}

struct Plain {
    what: String,
    unit: &'static str,
    len: u64,
    pos: u64,
    msg: String,
    start: Instant,
    last_line: Instant,
    interval: Option<Duration>,
}

fn plain_interval() -> Option<Duration> {
    let secs = std::env::var("ROBOFFT_PROGRESS_SECS").ok().and_then(|v| v.trim().parse::<f64>().ok()).unwrap_or(10.0);
    (secs > 0.0 && secs.is_finite()).then(|| Duration::from_secs_f64(secs))
}

pub fn hms(d: Duration) -> String {
    let s = d.as_secs();
    if s >= 3600 {
        format!("{}h{:02}m{:02}s", s / 3600, s / 60 % 60, s % 60)
    } else if s >= 60 {
        format!("{}m{:02}s", s / 60, s % 60)
    } else {
        format!("{s}s")
    }
}

impl Plain {
    /// The line for the current state: `[rollout] 12/64 episodes (19 %)  0.42 episodes/s  elapsed 28s  eta 2m04s  msg`.
    fn line(&self) -> String {
        let elapsed = self.start.elapsed();
        let rate = self.pos as f64 / elapsed.as_secs_f64().max(1e-9);
        let total =
            if self.len > 0 { format!("/{} {} ({:.0} %)", self.len, self.unit, 100.0 * self.pos as f64 / self.len as f64) } else { format!(" {}", self.unit) };
        let eta = if self.len > self.pos && rate > 0.0 {
            format!("  eta {}", hms(Duration::from_secs_f64((self.len - self.pos) as f64 / rate)))
        } else {
            String::new()
        };
        let msg = if self.msg.is_empty() { String::new() } else { format!("  {}", self.msg) };
        format!("[{}] {}{total}  {rate:.2} {}/s  elapsed {}{eta}{msg}", self.what, self.pos, self.unit, hms(elapsed))
    }

    /// Prints when the interval has passed, and once when a phase that lasted an interval completes (a phase
    /// shorter than that prints nothing: the per-iteration line says enough).
    fn maybe_print(&mut self, completed: bool) {
        let Some(interval) = self.interval else { return };
        let due = if completed { self.start.elapsed() >= interval } else { self.last_line.elapsed() >= interval };
        if self.pos > 0 && due {
            crate::say_err!("{}", self.line());
            self.last_line = Instant::now();
        }
    }
}

impl Progress {
    fn new(len: u64, what: &str, unit: &'static str) -> Self {
        if std::io::stderr().is_terminal() {
            let pb = ProgressBar::with_draw_target(Some(len), ProgressDrawTarget::stderr());
            let template = format!("{{prefix:>10}} [{{bar:30}}] {{pos}}/{{len}} {unit}  {{elapsed_precise}} (eta {{eta}})  {{msg}}");
            pb.set_style(ProgressStyle::with_template(&template).expect("valid template").progress_chars("=> "));
            pb.set_prefix(what.to_string());
            return Self(Arc::new(Inner::Bar(pb)));
        }
        let now = Instant::now();
        Self(Arc::new(Inner::Plain(Mutex::new(Plain {
            what: what.to_string(),
            unit,
            len,
            pos: 0,
            msg: String::new(),
            start: now,
            last_line: now,
            interval: plain_interval(),
        }))))
    }

    fn plain(&self, f: impl FnOnce(&mut Plain)) {
        if let Inner::Plain(p) = &*self.0 {
            // A poisoned lock only means a panic elsewhere: progress keeps going with what it has.
            f(&mut p.lock().unwrap_or_else(|e| e.into_inner()));
        }
    }

    pub fn set_length(&self, len: u64) {
        match &*self.0 {
            Inner::Bar(b) => b.set_length(len),
            Inner::Plain(_) => self.plain(|p| p.len = len),
        }
    }

    pub fn set_position(&self, pos: u64) {
        match &*self.0 {
            Inner::Bar(b) => b.set_position(pos),
            Inner::Plain(_) => self.plain(|p| {
                p.pos = pos;
                let done = p.len > 0 && pos >= p.len;
                p.maybe_print(done);
            }),
        }
    }

    pub fn inc(&self, n: u64) {
        match &*self.0 {
            Inner::Bar(b) => b.inc(n),
            Inner::Plain(_) => self.plain(|p| {
                p.pos += n;
                let done = p.len > 0 && p.pos >= p.len;
                p.maybe_print(done);
            }),
        }
    }

    pub fn set_message(&self, msg: String) {
        match &*self.0 {
            Inner::Bar(b) => b.set_message(msg),
            Inner::Plain(_) => self.plain(|p| p.msg = msg),
        }
    }

    /// A new round of the same phase (the next iteration's rollout or update): position 0, clock restarted.
    pub fn reset(&self) {
        match &*self.0 {
            Inner::Bar(b) => b.reset(),
            Inner::Plain(_) => self.plain(|p| {
                p.pos = 0;
                p.msg.clear();
                p.start = Instant::now();
                p.last_line = p.start;
            }),
        }
    }

    pub fn finish_and_clear(&self) {
        if let Inner::Bar(b) = &*self.0 {
            b.finish_and_clear();
        }
    }
}

/// Episodes of a rollout or an evaluation.
pub fn bar(len: u64, what: &str) -> Progress {
    Progress::new(len, what, "episodes")
}

/// Optimiser steps (behaviour cloning, PPO update epochs).
pub fn steps_bar(len: u64, what: &str) -> Progress {
    Progress::new(len, what, "steps")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_plain_line_names_phase_count_rate_and_eta() {
        let start = Instant::now() - Duration::from_secs(20);
        let p = Plain {
            what: "rollout".into(),
            unit: "episodes",
            len: 64,
            pos: 16,
            msg: "3 successes".into(),
            start,
            last_line: start,
            interval: Some(Duration::from_secs(10)),
        };
        let line = p.line();
        assert!(line.starts_with("[rollout] 16/64 episodes (25 %)  0.80 episodes/s  elapsed 20s  eta 1m00s  3 successes"), "{line}");
        assert_eq!(hms(Duration::from_secs(3725)), "1h02m05s");
    }
}
