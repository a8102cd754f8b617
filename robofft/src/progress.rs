//! Progress bars for the long phases (rollouts, evaluations on LIBERO), on stderr and only on a terminal so
//! that logs and CI output stay clean.

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use std::io::IsTerminal;

pub fn bar(len: u64, what: &str) -> ProgressBar {
    let pb = ProgressBar::with_draw_target(Some(len), if std::io::stderr().is_terminal() { ProgressDrawTarget::stderr() } else { ProgressDrawTarget::hidden() });
    pb.set_style(ProgressStyle::with_template("{prefix:>10} [{bar:30}] {pos}/{len} episodes  {elapsed_precise} (eta {eta})  {msg}").expect("valid template").progress_chars("=> "));
    pb.set_prefix(what.to_string());
    pb
}
