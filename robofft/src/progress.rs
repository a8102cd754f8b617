//! Progress bars for the long phases (rollouts, evaluations on LIBERO), on stderr and only on a terminal so
//! that logs and CI output stay clean.

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use std::io::IsTerminal;

fn styled(len: u64, what: &str, unit: &str) -> ProgressBar {
    let pb =
        ProgressBar::with_draw_target(Some(len), if std::io::stderr().is_terminal() { ProgressDrawTarget::stderr() } else { ProgressDrawTarget::hidden() });
    let template = format!("{{prefix:>10}} [{{bar:30}}] {{pos}}/{{len}} {unit}  {{elapsed_precise}} (eta {{eta}})  {{msg}}");
    pb.set_style(ProgressStyle::with_template(&template).expect("valid template").progress_chars("=> "));
    pb.set_prefix(what.to_string());
    pb
}

/// Episodes of a rollout or an evaluation.
pub fn bar(len: u64, what: &str) -> ProgressBar {
    styled(len, what, "episodes")
}

/// Optimiser steps (behaviour cloning, PPO update epochs).
pub fn steps_bar(len: u64, what: &str) -> ProgressBar {
    styled(len, what, "steps")
}
