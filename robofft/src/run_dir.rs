//! The run directory, lerobot-style:
//! ```text
//! runs/<name>-<timestamp>/
//!   config.toml                 resolved config (what --resume reads)
//!   metrics.jsonl               one JSON object per iteration (env/…, train/…, eval/…, time/…)
//!   initial_policy/             the policy RL starts from when the run made it (builtin or BC-pretrained)
//!   checkpoints/<iteration:06>/pretrained_model/   inference weights + config + tokenizer + norm stats
//!                              training_state/     optimiser moments, heads, counters
//!   checkpoints/last -> <iteration:06>
//!   eval/iteration_<N>/eval_info.json, videos/iteration_<N>/<suite>_<task>/…, plots/*.png
//! ```
//! Checkpoints are written into a temp directory and renamed into place, then `last` is re-pointed by an
//! atomic symlink rename: a kill at any moment leaves the previous checkpoint intact and `last` valid.

use anyhow::{bail, Context, Result};
use std::io::Write;
use std::path::{Path, PathBuf};

pub struct RunDir {
    pub root: PathBuf,
}

impl RunDir {
    pub fn checkpoints(&self) -> PathBuf {
        self.root.join("checkpoints")
    }

    pub fn checkpoint(&self, iteration: usize) -> PathBuf {
        self.checkpoints().join(format!("{iteration:06}"))
    }

    pub fn metrics_path(&self) -> PathBuf {
        self.root.join("metrics.jsonl")
    }

    /// The checkpoint `last` points at, if any.
    pub fn last_checkpoint(&self) -> Result<Option<(usize, PathBuf)>> {
        let link = self.checkpoints().join("last");
        let target = match std::fs::read_link(&link) {
            Ok(t) => t,
            Err(_) => return Ok(None),
        };
        let name = target.file_name().and_then(|n| n.to_str()).with_context(|| format!("{} points at {}", link.display(), target.display()))?.to_string();
        let it: usize = name.parse().with_context(|| format!("{} points at `{name}`, not an iteration directory", link.display()))?;
        let dir = self.checkpoints().join(&name);
        if !dir.join("training_state").join("state.json").is_file() {
            bail!("{} points at {}, which has no training_state/state.json", link.display(), dir.display());
        }
        Ok(Some((it, dir)))
    }

    /// A checkpoint by iteration, or the last one.
    pub fn find_checkpoint(&self, iteration: Option<usize>) -> Result<(usize, PathBuf)> {
        match iteration {
            Some(it) => {
                let d = self.checkpoint(it);
                if !d.join("pretrained_model").is_dir() {
                    bail!("{} has no checkpoint for iteration {it} (looked for {})", self.root.display(), d.display());
                }
                Ok((it, d))
            }
            None => self.last_checkpoint()?.with_context(|| format!("{} has no checkpoint yet (no checkpoints/last)", self.root.display())),
        }
    }

    /// Writes a checkpoint through `fill(tmp_dir)`, renames it into place and re-points `last`.
    pub fn save_checkpoint(&self, iteration: usize, fill: impl FnOnce(&Path) -> Result<()>) -> Result<PathBuf> {
        let cks = self.checkpoints();
        std::fs::create_dir_all(&cks)?;
        let tmp = cks.join(format!(".tmp-{iteration:06}"));
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp)?;
        }
        std::fs::create_dir_all(&tmp)?;
        fill(&tmp)?;
        let dst = self.checkpoint(iteration);
        if dst.exists() {
            std::fs::remove_dir_all(&dst)?;
        }
        std::fs::rename(&tmp, &dst).with_context(|| format!("moving the checkpoint into {}", dst.display()))?;
        let link_tmp = cks.join(".last.tmp");
        let _ = std::fs::remove_file(&link_tmp);
        std::os::unix::fs::symlink(format!("{iteration:06}"), &link_tmp)?;
        std::fs::rename(&link_tmp, cks.join("last"))?;
        sync_dir(&cks);
        Ok(dst)
    }

    /// Deletes the oldest iteration checkpoints beyond `keep` (0 = keep all); `last` is never deleted.
    pub fn prune(&self, keep: usize) -> Result<()> {
        if keep == 0 {
            return Ok(());
        }
        let mut its: Vec<usize> =
            std::fs::read_dir(self.checkpoints())?.filter_map(|e| e.ok()).filter_map(|e| e.file_name().to_str().and_then(|n| n.parse().ok())).collect();
        its.sort();
        let last = self.last_checkpoint()?.map(|(i, _)| i);
        let n = its.len();
        for &it in its.iter().take(n.saturating_sub(keep)) {
            if Some(it) != last {
                std::fs::remove_dir_all(self.checkpoint(it))?;
            }
        }
        Ok(())
    }

    /// Appends one metrics record and flushes it to disk.
    pub fn append_metrics(&self, record: &serde_json::Value) -> Result<()> {
        let p = self.metrics_path();
        let mut f = std::fs::OpenOptions::new().create(true).append(true).open(&p).with_context(|| format!("opening {}", p.display()))?;
        let mut line = serde_json::to_vec(record)?;
        line.push(b'\n');
        f.write_all(&line)?;
        f.sync_data()?;
        Ok(())
    }

    /// All metrics records (a torn last line from a kill is dropped).
    pub fn read_metrics(&self) -> Result<Vec<serde_json::Value>> {
        let p = self.metrics_path();
        let text = match std::fs::read_to_string(&p) {
            Ok(t) => t,
            Err(_) => return Ok(vec![]),
        };
        Ok(text.lines().filter_map(|l| serde_json::from_str(l).ok()).collect())
    }

    /// Keeps the records of iterations ≤ `iteration` (a resumed run re-does the later ones).
    pub fn truncate_metrics(&self, iteration: usize) -> Result<()> {
        let keep: Vec<serde_json::Value> =
            self.read_metrics()?.into_iter().filter(|r| r["iteration"].as_u64().is_some_and(|i| i as usize <= iteration)).collect();
        let mut text = String::new();
        for r in keep {
            text.push_str(&serde_json::to_string(&r)?);
            text.push('\n');
        }
        robofft_model::checkpoint::write_atomic(&self.metrics_path(), text.as_bytes())?;
        Ok(())
    }
}

fn sync_dir(d: &Path) {
    if let Ok(f) = std::fs::File::open(d) {
        let _ = f.sync_all();
    }
}

/// UTC timestamp `YYYY-MM-DD_HH-MM-SS` for run names (no time-zone database needed).
pub fn utc_timestamp() -> String {
    let secs = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
    let (days, rem) = (secs / 86_400, secs % 86_400);
    // Civil-from-days (Howard Hinnant's algorithm).
    let z = days as i64 + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!("{y:04}-{m:02}-{d:02}_{:02}-{:02}-{:02}", rem / 3600, (rem % 3600) / 60, rem % 60)
}
