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

/// The counters (position, length, message, the phase's clock) are indicatif's own in both modes; without a
/// terminal the bar draws nowhere and `Plain` only decides when a line is due.
struct Inner {
    bar: ProgressBar,
    plain: Option<Mutex<Plain>>,
}

struct Plain {
    what: String,
    unit: &'static str,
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
    /// The line for the bar's state: `[rollout] 12/64 episodes (19 %)  0.42 episodes/s  elapsed 28s  eta 2m04s  msg`.
    /// Rate and ETA from the phase's mean rate (indicatif's own estimate weighs recent steps, which jumps
    /// when a batch of episodes lands at once).
    fn line(&self, bar: &ProgressBar) -> String {
        let (pos, len, elapsed) = (bar.position(), bar.length().unwrap_or(0), bar.elapsed());
        let rate = pos as f64 / elapsed.as_secs_f64().max(1e-9);
        let total = if len > 0 { format!("/{len} {} ({:.0} %)", self.unit, 100.0 * pos as f64 / len as f64) } else { format!(" {}", self.unit) };
        let eta = if len > pos && rate > 0.0 { format!("  eta {}", hms(Duration::from_secs_f64((len - pos) as f64 / rate))) } else { String::new() };
        let msg = bar.message();
        let msg = if msg.is_empty() { String::new() } else { format!("  {msg}") };
        format!("[{}] {pos}{total}  {rate:.2} {}/s  elapsed {}{eta}{msg}", self.what, self.unit, hms(elapsed))
    }

    /// Prints when the interval has passed, and once when a phase that lasted an interval completes (a phase
    /// shorter than that prints nothing: the per-iteration line says enough).
    fn maybe_print(&mut self, bar: &ProgressBar) {
        let Some(interval) = self.interval else { return };
        let completed = bar.length().is_some_and(|len| len > 0 && bar.position() >= len);
        let due = if completed { bar.elapsed() >= interval } else { self.last_line.elapsed() >= interval };
        if bar.position() > 0 && due {
            crate::say_err!("{}", self.line(bar));
            self.last_line = Instant::now();
        }
    }
}

impl Progress {
    fn new(len: u64, what: &str, unit: &'static str) -> Self {
        if std::io::stderr().is_terminal() {
            let bar = ProgressBar::with_draw_target(Some(len), ProgressDrawTarget::stderr());
            let template = format!("{{prefix:>10}} [{{bar:30}}] {{pos}}/{{len}} {unit}  {{elapsed_precise}} (eta {{eta}})  {{msg}}");
            bar.set_style(ProgressStyle::with_template(&template).expect("valid template").progress_chars("=> "));
            bar.set_prefix(what.to_string());
            return Self(Arc::new(Inner { bar, plain: None }));
        }
        let bar = ProgressBar::with_draw_target(Some(len), ProgressDrawTarget::hidden());
        let plain = Plain { what: what.to_string(), unit, last_line: Instant::now(), interval: plain_interval() };
        Self(Arc::new(Inner { bar, plain: Some(Mutex::new(plain)) }))
    }

    /// After a change of the counters: a plain line if one is due.
    fn changed(&self) {
        if let Some(p) = &self.0.plain {
            // A poisoned lock only means a panic elsewhere: progress keeps going with what it has.
            p.lock().unwrap_or_else(|e| e.into_inner()).maybe_print(&self.0.bar);
        }
    }

    pub fn set_length(&self, len: u64) {
        self.0.bar.set_length(len);
    }

    pub fn set_position(&self, pos: u64) {
        self.0.bar.set_position(pos);
        self.changed();
    }

    pub fn inc(&self, n: u64) {
        self.0.bar.inc(n);
        self.changed();
    }

    pub fn set_message(&self, msg: String) {
        self.0.bar.set_message(msg);
    }

    /// A new round of the same phase (the next iteration's rollout or update): position 0, clock restarted.
    pub fn reset(&self) {
        self.0.bar.reset();
        if let Some(p) = &self.0.plain {
            self.0.bar.set_message("");
            p.lock().unwrap_or_else(|e| e.into_inner()).last_line = Instant::now();
        }
    }

    pub fn finish_and_clear(&self) {
        if self.0.plain.is_none() {
            self.0.bar.finish_and_clear();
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
        let bar = ProgressBar::with_draw_target(Some(64), ProgressDrawTarget::hidden()).with_elapsed(Duration::from_secs(20));
        bar.set_position(16);
        bar.set_message("3 successes");
        let p = Plain { what: "rollout".into(), unit: "episodes", last_line: Instant::now(), interval: Some(Duration::from_secs(10)) };
        let line = p.line(&bar);
        assert!(line.starts_with("[rollout] 16/64 episodes (25 %)  0.80 episodes/s  elapsed 20s  eta 1m00s  3 successes"), "{line}");
        assert_eq!(hms(Duration::from_secs(3725)), "1h02m05s");
    }
}
