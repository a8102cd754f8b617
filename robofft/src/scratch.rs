//! Temporary directories named after the process that owns them (`robofft-<what>-<pid>`), so that a later
//! process removes what a killed one left behind, and never what a live one is using.

use std::path::PathBuf;

/// `$TMPDIR/robofft-<what>-<pid>`, after removing the ones of dead processes.
pub fn temp_dir(what: &str) -> PathBuf {
    let prefix = format!("robofft-{what}-");
    let tmp = std::env::temp_dir();
    robofft_model::checkpoint::remove_dead_temps(&tmp, &prefix);
    tmp.join(format!("{prefix}{}", std::process::id()))
}
