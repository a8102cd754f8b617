//! Private temporary directories, `$TMPDIR/robofft-<what>-<pid>-<random>`: made new with exclusive create
//! (mode 0700), never a name that already exists, so whoever shares `$TMPDIR` cannot choose in advance where
//! robofft's files land or what it then reads back. Each carries a marker (`.robofft`), so that a later process
//! removes what a killed one left behind — and never a live one's, another user's, or anything robofft did not
//! make.

use anyhow::{Context, Result};
use std::path::PathBuf;

/// Makes a new private scratch directory for `what`, after removing the ones of dead processes.
pub fn temp_dir(what: &str) -> Result<PathBuf> {
    let prefix = format!("robofft-{what}-");
    let tmp = std::env::temp_dir();
    robofft_model::owned::remove_dead_temps(&tmp, &prefix);
    robofft_model::owned::make_fresh_scratch(&tmp, &prefix, true).with_context(|| format!("making a scratch directory in {}", tmp.display()))
}
