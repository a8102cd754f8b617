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
        // What robofft wrote there, sorted from anything a stranger put in it before the move: the marker
        // written after the move lists only the former, so `--overwrite` can later prove what it may delete.
        let rel = dir.strip_prefix(&self.root).unwrap_or(dir).to_path_buf();
        let strangers: Vec<PathBuf> = Self::foreign(&self.root)?.into_iter().filter_map(|f| f.strip_prefix(&rel).ok().map(Path::to_path_buf)).collect();
        robofft_model::owned::rename_noreplace(dir, &aside).with_context(|| format!("moving {} aside to {}", dir.display(), aside.display()))?;
        let ours: Vec<PathBuf> = robofft_model::owned::walk(&aside)?
            .into_iter()
            .filter(|(r, t)| t.is_file() && !strangers.iter().any(|s| r.starts_with(s)))
            .map(|(r, _)| r)
            .collect();
        robofft_model::owned::write_marker_listing(&aside, robofft_model::owned::Kind::SetAside, &ours)?;
        Ok(aside)
    }

    /// Removes what a killed process of this run left half-written and can be proved robofft's: checkpoint
    /// temp directories that carry their scratch marker (made exclusively by the lock holder, marked at once).
    /// Anything else with a temp-like name — an atomic write's `*.tmp<pid>`, a `.last.tmp*` link, an unmarked
    /// `.tmp-*` directory — is not robofft's by proof, only by name: it is left where it is and returned as
    /// the second list, for the caller to name. Links are never followed.
    pub fn clean_leftovers(&self) -> Result<(Vec<PathBuf>, Vec<PathBuf>)> {
        let (mut removed, mut left) = (Vec::new(), Vec::new());
        for dir in [self.root.clone(), self.checkpoints()] {
            if dir != self.root && !std::fs::symlink_metadata(&dir).is_ok_and(|m| m.is_dir()) {
                continue;
            }
            let Ok(entries) = std::fs::read_dir(&dir) else { continue };
            for e in entries.filter_map(|e| e.ok()) {
                let name = e.file_name().to_string_lossy().into_owned();
                let Ok(t) = e.file_type() else { continue };
                let p = e.path();
                if name.starts_with(".tmp-") && t.is_dir() && is_scratch(&p) {
                    std::fs::remove_dir_all(&p).with_context(|| format!("removing the leftover {}", p.display()))?;
                    removed.push(p);
                } else if name.starts_with(".tmp-") || name.starts_with(".last.tmp") || atomic_temp_pid(&name).is_some() {
                    left.push(p);
                }
            }
        }
        Ok((removed, left))
    }

    /// `root/rel`, made if missing, as a real directory: a link (or a file) planted anywhere on the way is
    /// refused, so nothing the run writes lands outside it.
    pub fn subdir(&self, rel: &str) -> Result<PathBuf> {
        Ok(robofft_model::fsio::create_dirs_below(&self.root, Path::new(rel))?)
    }

    /// Refuses a run directory whose own sub-directories (checkpoints, the initial policy, evaluations, videos,
    /// plots) are links: what the run reads from or writes to them would be somewhere else.
    pub fn check_no_links(&self) -> Result<()> {
        for name in ["checkpoints", "initial_policy", "eval", "videos", "plots", crate::tensorboard::DIR] {
            let p = self.root.join(name);
            if std::fs::symlink_metadata(&p).is_ok_and(|m| m.file_type().is_symlink()) {
                bail!("{} is a symbolic link; robofft never reads a run's state through, or writes through, a link in a run directory — replace it with the directory itself", p.display());
            }
        }
        Ok(())
    }

    /// Writes a checkpoint through `fill(tmp_dir)`, renames it into place and re-points `last`.
    pub fn save_checkpoint(&self, iteration: usize, fill: impl FnOnce(&Path) -> Result<()>) -> Result<PathBuf> {
        let cks = self.subdir("checkpoints")?;
        // A new name, made exclusively and marked at once: whatever is already in checkpoints/ is never reused
        // or deleted, and a kill leaves a directory the next resume can prove is its own (`clean_leftovers`).
        let tmp = robofft_model::owned::make_fresh_scratch(&cks, &format!(".tmp-{iteration:06}-"), false)?;
        if let Err(e) = fill(&tmp).and_then(|_| Ok(std::fs::remove_file(tmp.join(robofft_model::owned::MARKER))?)) {
            let _ = std::fs::remove_dir_all(&tmp);
            return Err(e);
        }
        let dst = self.checkpoint(iteration);
        // Resume continues from the newest valid checkpoint and sets unusable ones aside, so an existing
        // directory here is another run's work or a newer checkpoint: never written over (no-clobber rename).
        if let Err(e) = robofft_model::owned::rename_noreplace(&tmp, &dst) {
            let _ = std::fs::remove_dir_all(&tmp);
            if e.kind() == std::io::ErrorKind::AlreadyExists || e.raw_os_error() == Some(libc::ENOTEMPTY) || std::fs::symlink_metadata(&dst).is_ok() {
                bail!("{} already exists; refusing to write over it (is another run using {}?)", dst.display(), self.root.display());
            }
            return Err(e).with_context(|| format!("moving the checkpoint into {}", dst.display()));
        }
        self.point_last(&cks, iteration)?;
        sync_dir(&cks);
        Ok(dst)
    }

    /// Re-points `checkpoints/last` at `iteration` with an atomic rename of a new link (made under a fresh
    /// name: `symlink` never replaces). A `last` that is not a link is a stranger's file: it is left as it is.
    fn point_last(&self, cks: &Path, iteration: usize) -> Result<()> {
        let last = cks.join("last");
        if std::fs::symlink_metadata(&last).is_ok_and(|m| !m.file_type().is_symlink()) {
            crate::say_err!("warning: {} is not a link robofft made; left as it is (resume finds checkpoints by scanning)", last.display());
            return Ok(());
        }
        for k in 0..64 {
            let tmp = cks.join(format!(".last.tmp{}-{k}", std::process::id()));
            match std::os::unix::fs::symlink(format!("{iteration:06}"), &tmp) {
                Ok(()) => {
                    return std::fs::rename(&tmp, &last).map_err(|e| {
                        let _ = std::fs::remove_file(&tmp);
                        anyhow::anyhow!("re-pointing {}: {e}", last.display())
                    })
                }
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
                Err(e) => return Err(e).with_context(|| format!("making {}", tmp.display())),
            }
        }
        bail!("could not re-point {}: 64 temp link names are taken in {}", last.display(), cks.display())
    }

    /// Deletes the oldest iteration checkpoints beyond `keep` (0 = keep all); the newest valid one is never
    /// deleted. Only real `<iteration:06>` directories of this run are counted and removed.
    pub fn prune(&self, keep: usize) -> Result<()> {
        if keep == 0 {
            return Ok(());
        }
        let mut its: Vec<usize> = self.checkpoint_dirs()?.into_iter().map(|(i, _)| i).collect();
        its.sort();
        let last = self.last_checkpoint()?.map(|(i, _)| i);
        let n = its.len();
        for &it in its.iter().take(n.saturating_sub(keep)) {
            if Some(it) != last {
                self.remove_iteration(it)?;
            }
        }
        Ok(())
    }

    /// Deletes what robofft wrote of one iteration checkpoint, and nothing else: its policy directory by the
    /// policy's marker, the training state's own files, then the directories left empty. A stranger's file
    /// found there stays (with the directories above it), named in a warning.
    fn remove_iteration(&self, it: usize) -> Result<()> {
        let dir = self.checkpoint(it);
        robofft_model::owned::remove_checkpoint(&dir.join("pretrained_model"))?;
        for f in ["state.json", "state.safetensors"] {
            let p = dir.join("training_state").join(f);
            if std::fs::symlink_metadata(&p).is_ok_and(|m| m.is_file()) {
                std::fs::remove_file(&p).with_context(|| format!("removing {}", p.display()))?;
            }
        }
        robofft_model::owned::remove_empty_dirs(&dir)?;
        if std::fs::remove_dir(&dir).is_err() {
            let strangers: Vec<PathBuf> = robofft_model::owned::walk(&dir)?.into_iter().filter(|(_, t)| !t.is_dir()).map(|(p, _)| p).collect();
            crate::say_err!(
                "warning: pruned checkpoint {} holds files robofft did not write ({}); they are kept",
                dir.display(),
                robofft_model::owned::describe(&strangers)
            );
        }
        Ok(())
    }

    /// Marks a new (or empty) run directory as robofft's, so that `--overwrite` can later prove it is.
    pub fn mark(&self) -> Result<()> {
        if robofft_model::owned::read_marker(&self.root).is_none() {
            robofft_model::owned::write_marker(&self.root, robofft_model::owned::Kind::Run)?;
        }
        Ok(())
    }

    /// The entries of a run directory that robofft did not write there (for `--overwrite`): anything but the
    /// files and directories a run makes, by name and place.
    pub fn foreign(root: &Path) -> robofft_model::Result<Vec<PathBuf>> {
        let mut foreign = Vec::new();
        let entries = robofft_model::owned::walk(root)?;
        // Checkpoint directories (the initial policy, each iteration's pretrained_model) speak for themselves.
        let mut checkpoint_dirs: Vec<PathBuf> = Vec::new();
        for (rel, t) in &entries {
            let parts: Vec<&std::ffi::OsStr> = rel.iter().collect();
            let iteration_policy = parts.len() == 3
                && parts[0] == "checkpoints"
                && parts[2] == "pretrained_model"
                && parts[1].len() == 6
                && parts[1].to_string_lossy().bytes().all(|b| b.is_ascii_digit());
            let (temp, aside) = match parts.as_slice() {
                [c, n] if *c == "checkpoints" => {
                    let n = n.to_string_lossy();
                    (n.starts_with(".tmp-"), n.contains(".unusable-"))
                }
                _ => (false, false),
            };
            if t.is_dir() && (rel == Path::new("initial_policy") || iteration_policy) {
                checkpoint_dirs.push(rel.clone());
                match robofft_model::owned::foreign_in_checkpoint(&root.join(rel))? {
                    Some(f) => foreign.extend(f.into_iter().map(|f| rel.join(f))),
                    None => foreign.push(rel.clone()),
                }
            } else if t.is_dir() && (temp || aside) {
                // Robofft's by its marker only, never by the name: a checkpoint being written (scratch: all of
                // it), or one set aside (the files its marker lists).
                checkpoint_dirs.push(rel.clone());
                let d = root.join(rel);
                match robofft_model::owned::read_marker(&d) {
                    Some(m) if temp && m.kind == robofft_model::owned::Kind::Scratch => {}
                    Some(m) if aside && m.kind == robofft_model::owned::Kind::SetAside => {
                        let listed: std::collections::HashSet<&str> = m.files.iter().map(String::as_str).collect();
                        foreign.extend(
                            robofft_model::owned::walk(&d)?
                                .into_iter()
                                .filter(|(r, t)| {
                                    !t.is_dir()
                                        && r != Path::new(robofft_model::owned::MARKER)
                                        && !(t.is_file() && listed.contains(r.to_string_lossy().as_ref()))
                                })
                                .map(|(r, _)| rel.join(r)),
                        );
                    }
                    _ => foreign.push(rel.clone()),
                }
            }
        }
        for (rel, t) in entries {
            if checkpoint_dirs.iter().any(|c| rel.starts_with(c)) {
                continue;
            }
            if !run_owns(&rel, &t) {
                foreign.push(rel);
            }
        }
        Ok(foreign)
    }

    /// Empties a run directory robofft wrote (`--overwrite`), after [`RunDir::foreign`] found nothing foreign:
    /// every entry but its marker and lock.
    pub fn clear(&self) -> Result<()> {
        for e in std::fs::read_dir(&self.root).with_context(|| format!("reading {}", self.root.display()))?.filter_map(|e| e.ok()) {
            let name = e.file_name();
            if name == ".lock" || name == robofft_model::owned::MARKER {
                continue;
            }
            let p = e.path();
            let r = if e.file_type().is_ok_and(|t| t.is_dir()) { std::fs::remove_dir_all(&p) } else { std::fs::remove_file(&p) };
            r.with_context(|| format!("removing {} (--overwrite)", p.display()))?;
        }
        Ok(())
    }

    /// Appends one metrics record and flushes it to disk.
    pub fn append_metrics(&self, record: &serde_json::Value) -> Result<()> {
        let p = self.metrics_path();
        let mut f = open_append(&p)?;
        let mut line = serde_json::to_vec(record)?;
        line.push(b'\n');
        f.write_all(&line)?;
        f.sync_data()?;
        Ok(())
    }

    /// All metrics records that parse (a torn last line from a kill, or a damaged line, is passed over here;
    /// [`RunDir::truncate_metrics`] sets such lines aside on resume).
    pub fn read_metrics(&self) -> Result<Vec<serde_json::Value>> {
        Ok(self.metrics_lines()?.into_iter().filter_map(|l| l.record).collect())
    }

    /// metrics.jsonl as lines of raw bytes, each with its record when it parses as one.
    fn metrics_lines(&self) -> Result<Vec<MetricsLine>> {
        let p = self.metrics_path();
        let bytes = match std::fs::symlink_metadata(&p) {
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(vec![]),
            Err(e) => return Err(e).with_context(|| format!("reading {}", p.display())),
            Ok(m) if !m.file_type().is_file() => bail!("{} is not a regular file (a link, a directory or a FIFO?); move it away", p.display()),
            Ok(_) => robofft_model::fsio::read_regular(&p, 1 << 30)?,
        };
        let mut lines: Vec<MetricsLine> = Vec::new();
        let mut rest = bytes.as_slice();
        while !rest.is_empty() {
            let (line, next, complete) = match rest.iter().position(|&b| b == b'\n') {
                Some(i) => (&rest[..i], &rest[i + 1..], true),
                None => (rest, &[][..], false),
            };
            let record = serde_json::from_slice::<serde_json::Value>(line).ok().filter(|r| r[key_iteration()].as_u64().is_some());
            lines.push(MetricsLine { raw: line.to_vec(), record, complete });
            rest = next;
        }
        Ok(lines)
    }

    /// Keeps one record per iteration (the last one written) for iterations ≤ `iteration`, in order, each
    /// line byte for byte as it was; `None` keeps none. A resumed run re-does the later iterations, so each
    /// iteration is recorded once. Nothing is lost: every line not kept — later iterations, superseded
    /// duplicates, lines that do not parse (with a warning naming them) — is appended to
    /// `metrics.set-aside.jsonl` as it was. An unchanged file is not rewritten.
    pub fn truncate_metrics(&self, iteration: Option<usize>) -> Result<()> {
        let lines = self.metrics_lines()?;
        let mut last_of: std::collections::BTreeMap<u64, usize> = Default::default();
        for (k, l) in lines.iter().enumerate() {
            if let Some(i) = l.record.as_ref().and_then(|r| r[key_iteration()].as_u64()).filter(|&i| iteration.is_some_and(|last| i as usize <= last)) {
                last_of.insert(i, k);
            }
        }
        let kept: Vec<usize> = last_of.values().copied().collect();
        let unchanged = kept.len() == lines.len() && kept.windows(2).all(|w| w[0] < w[1]) && lines.iter().all(|l| l.complete);
        if unchanged {
            return Ok(());
        }
        let keep: std::collections::HashSet<usize> = kept.iter().copied().collect();
        let (mut aside, mut unreadable, mut later) = (Vec::new(), Vec::new(), 0usize);
        for (k, l) in lines.iter().enumerate().filter(|(k, l)| !keep.contains(k) && !l.raw.is_empty()) {
            if l.record.is_none() {
                unreadable.push(k + 1);
            } else {
                later += 1;
            }
            aside.extend_from_slice(&l.raw);
            aside.push(b'\n');
        }
        let side = self.root.join(METRICS_SET_ASIDE);
        if !aside.is_empty() {
            use std::io::Write;
            let mut f = open_append(&side)?;
            f.write_all(&aside)?;
            f.sync_data()?;
        }
        if !unreadable.is_empty() {
            let lines: Vec<String> = unreadable.iter().take(10).map(|n| n.to_string()).collect();
            crate::say_err!(
                "warning: {}: line(s) {}{} do not parse as metrics records (damaged, or torn by a kill); set aside unchanged in {}",
                self.metrics_path().display(),
                lines.join(", "),
                if unreadable.len() > 10 { format!(" and {} more", unreadable.len() - 10) } else { String::new() },
                side.display()
            );
        }
        if later > 0 {
            crate::say!("[finetune] {later} metrics record(s) of iterations to be re-done (or recorded twice) moved to {}", side.display());
        }
        let mut text = Vec::new();
        for &k in &kept {
            text.extend_from_slice(&lines[k].raw);
            text.push(b'\n');
        }
        robofft_model::fsio::write_atomic(&self.metrics_path(), &text)?;
        Ok(())
    }

    /// Takes the run directory's exclusive lock for the life of the returned guard. The lock is the kernel's
    /// (`flock`), so a killed process holds none and a stale lock file never blocks a resume.
    pub fn lock(&self) -> Result<RunLock> {
        let p = self.root.join(".lock");
        use std::os::unix::fs::OpenOptionsExt;
        // O_NOFOLLOW: a link planted as `.lock` must not have its target truncated and overwritten with a pid.
        let f = std::fs::OpenOptions::new().create(true).truncate(false).write(true).custom_flags(libc::O_NOFOLLOW).open(&p).map_err(|e| {
            if e.raw_os_error() == Some(libc::ELOOP) {
                anyhow::anyhow!("{} is a symbolic link; robofft never writes through a link in a run directory — remove it", p.display())
            } else {
                anyhow::anyhow!("opening {}: {e}", p.display())
            }
        })?;
        if !f.metadata().is_ok_and(|m| m.is_file()) {
            bail!("{} is not a regular file; remove it", p.display());
        }
        // std's lock is flock(2) on Unix: held until the file closes, released by the kernel if the process dies.
        if f.try_lock().is_err() {
            let holder = robofft_model::fsio::read_text(&p, 64).unwrap_or_default();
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

/// The pid in `root/.lock` when another process holds that lock now (a run racing for the same new
/// directory, or one still going): for saying "in use" instead of describing the directory's contents. Opened
/// read-only and never through a link; a shared lock attempt fails only while an exclusive one is held.
pub fn lock_holder(root: &Path) -> Option<String> {
    use std::os::unix::fs::OpenOptionsExt;
    let p = root.join(".lock");
    let f = std::fs::OpenOptions::new().read(true).custom_flags(libc::O_NOFOLLOW | libc::O_NONBLOCK).open(&p).ok()?;
    if !f.metadata().is_ok_and(|m| m.is_file()) {
        return None;
    }
    // Released when `f` closes.
    if f.try_lock_shared().is_ok() {
        return None;
    }
    Some(robofft_model::fsio::read_text(&p, 64).unwrap_or_default().trim().to_string())
}

/// Holds a run directory's lock until dropped.
pub struct RunLock {
    _file: std::fs::File,
}

/// Where resume puts the metrics lines it does not keep (see [`RunDir::truncate_metrics`]).
pub const METRICS_SET_ASIDE: &str = "metrics.set-aside.jsonl";

/// One line of metrics.jsonl.
struct MetricsLine {
    raw: Vec<u8>,
    /// The record, when the line parses as a JSON object with an iteration.
    record: Option<serde_json::Value>,
    /// Ended by a newline (a torn last line is not).
    complete: bool,
}

fn key_iteration() -> &'static str {
    robofft_rl::metrics::ITERATION
}

/// Opens a file of the run directory for appending, never through a link (`O_NOFOLLOW`).
pub(crate) fn open_append(p: &Path) -> Result<std::fs::File> {
    use std::os::unix::fs::{FileTypeExt, OpenOptionsExt};
    // O_NOFOLLOW: never through a link; O_NONBLOCK: a FIFO planted at the name fails to open (ENXIO, no reader)
    // or opens without waiting, and is then refused below — it must not hang the run.
    let f = std::fs::OpenOptions::new().create(true).append(true).custom_flags(libc::O_NOFOLLOW | libc::O_NONBLOCK).open(p).map_err(|e| {
        if e.raw_os_error() == Some(libc::ELOOP) {
            anyhow::anyhow!("{} is a symbolic link; robofft never writes through a link in a run directory — remove it", p.display())
        } else if e.raw_os_error() == Some(libc::ENXIO) {
            anyhow::anyhow!("{} is a FIFO, not a file robofft wrote; remove it", p.display())
        } else {
            anyhow::anyhow!("opening {}: {e}", p.display())
        }
    })?;
    let t = f.metadata().with_context(|| format!("reading {}", p.display()))?.file_type();
    if !t.is_file() {
        let what = if t.is_fifo() {
            "a FIFO"
        } else if t.is_char_device() || t.is_block_device() {
            "a device"
        } else {
            "not a regular file"
        };
        bail!("{} is {what}, not a file robofft wrote; remove it", p.display());
    }
    Ok(f)
}

/// Whether `dir` carries robofft's scratch marker.
fn is_scratch(dir: &Path) -> bool {
    robofft_model::owned::read_marker(dir).is_some_and(|m| m.kind == robofft_model::owned::Kind::Scratch)
}

/// The pid of `name.tmp<pid>` or `name.tmp<pid>-<k>`, as `write_atomic` and the weight writer leave behind when killed.
fn atomic_temp_pid(name: &str) -> Option<u32> {
    let (_, tail) = name.rsplit_once(".tmp")?;
    let pid = tail.split_once('-').map_or(tail, |(pid, k)| if !k.is_empty() && k.bytes().all(|b| b.is_ascii_digit()) { pid } else { "" });
    (!pid.is_empty() && pid.bytes().all(|b| b.is_ascii_digit())).then(|| pid.parse().ok()).flatten()
}

/// Whether a run writes an entry of this name at this place (relative to the run directory).
fn run_owns(rel: &Path, t: &std::fs::FileType) -> bool {
    let parts: Vec<String> = rel.components().map(|c| c.as_os_str().to_string_lossy().into_owned()).collect();
    let p: Vec<&str> = parts.iter().map(String::as_str).collect();
    let digits = |s: &str, n: usize| s.len() == n && s.bytes().all(|b| b.is_ascii_digit());
    let iteration_dir = |s: &str| s.strip_prefix("iteration_").is_some_and(|d| !d.is_empty() && d.bytes().all(|b| b.is_ascii_digit()));
    let (dir, file) = (t.is_dir(), t.is_file());
    match p.as_slice() {
        [".lock" | ".robofft" | "config.toml" | "metrics.jsonl" | METRICS_SET_ASIDE | crate::log::FILE | crate::provenance::FILE] => file,
        ["checkpoints" | "eval" | "videos" | "plots" | crate::tensorboard::DIR] => dir,
        [crate::tensorboard::DIR, crate::tensorboard::BY_ENV_STEPS] => dir,
        [crate::tensorboard::DIR, f] | [crate::tensorboard::DIR, crate::tensorboard::BY_ENV_STEPS, f] => file && crate::tensorboard::is_own_file(f),
        ["checkpoints", "last"] => t.is_symlink(),
        ["checkpoints", n] => dir && digits(n, 6),
        ["checkpoints", n, "training_state"] => dir && digits(n, 6),
        ["checkpoints", n, "training_state", f] => file && digits(n, 6) && matches!(*f, "state.json" | "state.safetensors"),
        ["eval", it] | ["videos", it] => dir && iteration_dir(it),
        ["eval", it, f] => file && iteration_dir(it) && *f == "eval_info.json",
        ["videos", it, _task] => dir && iteration_dir(it),
        ["videos", it, _task, f] => file && iteration_dir(it) && [".mp4", ".gif"].iter().any(|e| f.ends_with(e)),
        ["plots", f] => file && f.ends_with(".png"),
        _ => false,
    }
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
    } else if robofft_model::flow_mlp::non_pi0_family(&pm)?.is_some() {
        let b = robofft_model::flow_mlp::FlowMlpBundle::open(&pm)?;
        check_safetensors_size(&b.weights_path)?;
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
    // A directory this run made (checked real by `subdir`), opened only to fsync it.
    #[allow(clippy::disallowed_methods)]
    if let Ok(f) = std::fs::File::open(d) {
        let _ = f.sync_all();
    }
}

/// UTC timestamp `YYYY-MM-DD_HH-MM-SS` for run names (no time-zone database needed).
pub fn utc_timestamp() -> String {
    let f = time::macros::format_description!("[year]-[month]-[day]_[hour]-[minute]-[second]");
    time::OffsetDateTime::now_utc().format(&f).unwrap_or_default()
}
