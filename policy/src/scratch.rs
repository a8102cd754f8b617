//! Temporary directories named after the process that owns them (`robofft-<what>-<pid>`) and marked as
//! robofft's (`.robofft`), so that a later process removes what a killed one left behind — and never a live
//! one's, nor anything of that name that robofft did not make.

use anyhow::{Context, Result};
use std::path::PathBuf;

/// Makes `$TMPDIR/robofft-<what>-<pid>` (emptied if this pid left one), after removing the ones of dead
/// processes.
pub fn temp_dir(what: &str) -> Result<PathBuf> {
    let prefix = format!("robofft-{what}-");
    let tmp = std::env::temp_dir();
    robofft_model::owned::remove_dead_temps(&tmp, &prefix);
    let dir = tmp.join(format!("{prefix}{}", std::process::id()));
    if robofft_model::owned::read_marker(&dir).is_some() {
        std::fs::remove_dir_all(&dir).with_context(|| format!("emptying {}", dir.display()))?;
    }
    robofft_model::owned::make_scratch(&dir).with_context(|| format!("making the scratch directory {}", dir.display()))?;
    Ok(dir)
}
