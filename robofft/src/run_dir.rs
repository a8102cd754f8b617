//! The run directory, lerobot-style:
//! ```text
//! runs/<name>-<timestamp>/
//!   config.toml                 resolved config (what --resume reads)
//!   metrics.jsonl               one JSON object per iteration (env/…, train/…, eval/…, time/…)
//!   initial_policy/             the policy RL starts from when the run made it (builtin or BC-pretrained)
//!   checkpoints/<iteration:06>/pretrained_model/   the trained tensors + a reference to the base weights + config + tokenizer + norm stats
//!                              training_state/     optimiser moments, heads, counters
//!   checkpoints/last -> <iteration:06>
//!   eval/iteration_<N>/eval_info.json, videos/iteration_<N>/<suite>_<task>/…, plots/*.png
//! ```
//! Checkpoints are written into a temp directory and renamed into place, then `last` is re-pointed by an
//! atomic symlink rename: a kill at any moment leaves the previous checkpoint intact. Resume does not trust
//! `last`: it scans for the newest checkpoint that verifies. A run holds the directory's lock (`.lock`).

use anyhow::{bail, Context, Result};
use std::io::Write;
use std::path::{Path, PathBuf};

/// A checkpoint directory resume cannot use, and why.
pub type Unusable = (PathBuf, String);
/// A checkpoint's iteration and directory.
pub type Found = (usize, PathBuf);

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

    /// Every iteration checkpoint directory (`checkpoints/<iteration:06>`), newest first, valid or not.
    pub fn checkpoint_dirs(&self) -> Result<Vec<(usize, PathBuf)>> {
        let cks = self.checkpoints();
        let entries = match std::fs::read_dir(&cks) {
            Ok(e) => e,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(vec![]),
            Err(e) => return Err(e).with_context(|| format!("reading {}", cks.display())),
        };
        let mut its: Vec<(usize, PathBuf)> = entries
            .filter_map(|e| e.ok())
            .filter(|e| e.file_type().is_ok_and(|t| t.is_dir()))
            .filter_map(|e| {
                let name = e.file_name().to_str()?.to_string();
                if name.len() == 6 && name.bytes().all(|b| b.is_ascii_digit()) {
                    Some((name.parse().ok()?, e.path()))
                } else {
                    None
                }
            })
            .collect();
        its.sort_by_key(|(it, _)| std::cmp::Reverse(*it));
        Ok(its)
    }

    /// The newest checkpoint that passes [`verify_checkpoint`], found by scanning (the `last` link is a
    /// convenience, not the truth: a kill can leave it behind, a user can delete it). Unusable newer ones are
    /// returned with the reason, newest first.
    pub fn newest_valid_checkpoint(&self) -> Result<(Option<Found>, Vec<Unusable>)> {
        let mut bad = Vec::new();
        for (it, dir) in self.checkpoint_dirs()? {
            match verify_checkpoint(&dir, it) {
                Ok(()) => return Ok((Some((it, dir)), bad)),
                Err(e) => bad.push((dir, format!("{e:#}"))),
            }
        }
        Ok((None, bad))
    }

    /// The newest valid checkpoint, if any.
    pub fn last_checkpoint(&self) -> Result<Option<(usize, PathBuf)>> {
        Ok(self.newest_valid_checkpoint()?.0)
    }

    /// A checkpoint by iteration, or the newest valid one.
    pub fn find_checkpoint(&self, iteration: Option<usize>) -> Result<(usize, PathBuf)> {
        match iteration {
            Some(it) => {
                let d = self.checkpoint(it);
                if !d.is_dir() {
                    bail!("{} has no checkpoint for iteration {it} (looked for {})", self.root.display(), d.display());
                }
                verify_checkpoint(&d, it).with_context(|| format!("checkpoint {} is unusable", d.display()))?;
                Ok((it, d))
            }
            None => {
                let (found, bad) = self.newest_valid_checkpoint()?;
                found.with_context(|| {
                    let why: Vec<String> = bad.iter().map(|(d, e)| format!("{}: {e}", d.display())).collect();
                    if why.is_empty() {
                        format!("{} has no checkpoint yet", self.root.display())
                    } else {
                        format!("{} has no usable checkpoint ({})", self.root.display(), why.join("; "))
                    }
                })
            }
        }
    }

    /// Moves an unusable checkpoint aside (`checkpoints/<iteration>.unusable-<time>`), so that nothing is
    /// deleted and the iteration can be saved again.
    pub fn set_aside(&self, dir: &Path) -> Result<PathBuf> {
        let name = dir.file_name().and_then(|n| n.to_str()).unwrap_or("checkpoint");
        let stamp = utc_timestamp();
        let aside = (0..)
            .map(|k| self.checkpoints().join(if k == 0 { format!("{name}.unusable-{stamp}") } else { format!("{name}.unusable-{stamp}-{k}") }))
            .find(|p| !p.exists())
            .expect("an unused name");
        std::fs::rename(dir, &aside).with_context(|| format!("moving {} aside to {}", dir.display(), aside.display()))?;
        Ok(aside)
    }

    /// Removes what a killed process left half-written: checkpoint temp directories, the `last` link's temp
    /// file, temp files of atomic writes (`*.tmp<pid>`), the initial policy's temp directory.
    pub fn clean_leftovers(&self) -> Result<Vec<PathBuf>> {
        let mut removed = Vec::new();
        for dir in [self.root.clone(), self.checkpoints()] {
            let Ok(entries) = std::fs::read_dir(&dir) else { continue };
            for e in entries.filter_map(|e| e.ok()) {
                let name = e.file_name().to_string_lossy().into_owned();
                let temp = name.starts_with(".tmp-") || name == ".last.tmp" || is_atomic_temp(&name);
                if temp {
                    let p = e.path();
                    let r = if p.is_dir() { std::fs::remove_dir_all(&p) } else { std::fs::remove_file(&p) };
                    r.with_context(|| format!("removing the leftover {}", p.display()))?;
                    removed.push(p);
                }
            }
        }
        Ok(removed)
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
            // Resume continues from the newest valid checkpoint and sets unusable ones aside, so an existing
            // directory here is another run's work or a newer checkpoint: never written over.
            let _ = std::fs::remove_dir_all(&tmp);
            bail!("{} already exists; refusing to write over it (is another run using {}?)", dst.display(), self.root.display());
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
        let text = match robofft_model::fsio::read_text(&p, 1 << 30) {
            Ok(t) => t,
            Err(_) => return Ok(vec![]),
        };
        Ok(text.lines().filter_map(|l| serde_json::from_str(l).ok()).collect())
    }

    /// Keeps one record per iteration (the last one written) for iterations ≤ `iteration`, in order; `None`
    /// keeps none. A resumed run re-does the later iterations, so each iteration is recorded once.
    pub fn truncate_metrics(&self, iteration: Option<usize>) -> Result<()> {
        let mut by_it: std::collections::BTreeMap<u64, serde_json::Value> = Default::default();
        for r in self.read_metrics()? {
            if let Some(i) = r["iteration"].as_u64().filter(|&i| iteration.is_some_and(|last| i as usize <= last)) {
                by_it.insert(i, r);
            }
        }
        let mut text = String::new();
        for r in by_it.values() {
            text.push_str(&serde_json::to_string(r)?);
            text.push('\n');
        }
        robofft_model::checkpoint::write_atomic(&self.metrics_path(), text.as_bytes())?;
        Ok(())
    }

    /// Takes the run directory's exclusive lock for the life of the returned guard. The lock is the kernel's
    /// (`flock`), so a killed process holds none and a stale lock file never blocks a resume.
    pub fn lock(&self) -> Result<RunLock> {
        let p = self.root.join(".lock");
        let f = std::fs::OpenOptions::new().create(true).truncate(false).write(true).open(&p).with_context(|| format!("opening {}", p.display()))?;
        use std::os::fd::AsRawFd;
        // SAFETY: flock on a file descriptor this process owns; no memory is shared.
        if unsafe { libc::flock(f.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } != 0 {
            let holder = std::fs::read_to_string(&p).unwrap_or_default();
            bail!(
                "{} is in use by another robofft process{}; wait for it to finish (or stop it) before resuming or overwriting this run",
                self.root.display(),
                if holder.trim().is_empty() { String::new() } else { format!(" (pid {})", holder.trim()) }
            );
        }
        let mut f = f;
        let _ = f.set_len(0);
        let _ = write!(f, "{}", std::process::id());
        Ok(RunLock { _file: f })
    }
}

/// Holds a run directory's lock until dropped.
pub struct RunLock {
    _file: std::fs::File,
}

/// `name.tmp<pid>` as `write_atomic` and the weight writer leave behind when killed.
fn is_atomic_temp(name: &str) -> bool {
    name.rsplit_once(".tmp").is_some_and(|(_, pid)| !pid.is_empty() && pid.bytes().all(|b| b.is_ascii_digit()))
}

/// What resume relies on, checked without loading the weights: the inference weights' header and size, the
/// training state's tensors and counters, and that the counters are this iteration's.
pub fn verify_checkpoint(dir: &Path, iteration: usize) -> Result<()> {
    let pm = dir.join("pretrained_model");
    if pm.join(robofft_model::delta::BASE_FILE).is_file() {
        // What the run trained; the base is the run's to check (a missing or changed base is the start
        // policy's problem, not this checkpoint's, and must not get it set aside).
        robofft_model::delta::BaseRef::read(&pm)?;
        check_safetensors_size(&pm.join(robofft_model::delta::TRAINED_FILE))?;
    } else {
        let ck = robofft_model::checkpoint::Checkpoint::open(&pm)?;
        ck.inspect_weights()?;
    }
    let ts = dir.join("training_state");
    let jp = ts.join("state.json");
    let c: robofft_rl::training_state::TrainingCounters =
        serde_json::from_slice(&robofft_model::fsio::read_regular(&jp, 1 << 20)?).with_context(|| format!("parsing {}", jp.display()))?;
    if c.iteration != iteration {
        bail!("{} says iteration {}, its directory says {iteration}", jp.display(), c.iteration);
    }
    check_safetensors_size(&ts.join("state.safetensors"))
}

/// A safetensors file's header parses and its data section is exactly as long as the header says (a
/// truncated or padded file fails), without reading the tensors.
fn check_safetensors_size(path: &Path) -> Result<()> {
    use std::io::Read;
    let (mut f, _) = robofft_model::fsio::open_regular(path)?;
    let len = f.metadata()?.len();
    let mut n = [0u8; 8];
    f.read_exact(&mut n).with_context(|| format!("{}: shorter than a safetensors header", path.display()))?;
    let n = u64::from_le_bytes(n);
    if n > len.saturating_sub(8) || n > 100 << 20 {
        bail!("{}: header length {n} does not fit the file ({len} bytes)", path.display());
    }
    let mut header = vec![0u8; n as usize];
    f.read_exact(&mut header)?;
    let header: serde_json::Map<String, serde_json::Value> =
        serde_json::from_slice(&header).with_context(|| format!("{}: unreadable header", path.display()))?;
    let end = header.iter().filter(|(k, _)| *k != "__metadata__").filter_map(|(_, v)| v["data_offsets"][1].as_u64()).max().unwrap_or(0);
    if 8 + n + end != len {
        bail!("{}: the header describes {} bytes of data, the file holds {} (truncated?)", path.display(), end, len - 8 - n);
    }
    Ok(())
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
