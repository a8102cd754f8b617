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
    /// file, temp files of atomic writes (`*.tmp<pid>` of a process that is gone), the initial policy's temp
    /// directory. Only real files and directories of those names in the run's own (real) directories: a link
    /// is never followed, a live process's temp file never touched.
    pub fn clean_leftovers(&self) -> Result<Vec<PathBuf>> {
        let mut removed = Vec::new();
        for dir in [self.root.clone(), self.checkpoints()] {
            if dir != self.root && !std::fs::symlink_metadata(&dir).is_ok_and(|m| m.is_dir()) {
                continue;
            }
            let Ok(entries) = std::fs::read_dir(&dir) else { continue };
            for e in entries.filter_map(|e| e.ok()) {
                let name = e.file_name().to_string_lossy().into_owned();
                let Ok(t) = e.file_type() else { continue };
                let p = e.path();
                let ours = if name.starts_with(".tmp-") {
                    // A checkpoint being written: only this run's lock holder writes one, and the lock is held.
                    t.is_dir()
                } else if name == ".last.tmp" {
                    t.is_symlink()
                } else if let Some(pid) = atomic_temp_pid(&name) {
                    let dead = pid != std::process::id() && !robofft_model::owned::process_alive(pid);
                    dead && (t.is_file() || (t.is_dir() && robofft_model::owned::read_marker(&p).is_some()))
                } else {
                    false
                };
                if ours {
                    let r = if t.is_dir() { std::fs::remove_dir_all(&p) } else { std::fs::remove_file(&p) };
                    r.with_context(|| format!("removing the leftover {}", p.display()))?;
                    removed.push(p);
                }
            }
        }
        Ok(removed)
    }

    /// `root/rel`, made if missing, as a real directory: a link (or a file) planted anywhere on the way is
    /// refused, so nothing the run writes lands outside it.
    pub fn subdir(&self, rel: &str) -> Result<PathBuf> {
        let mut p = self.root.clone();
        for part in Path::new(rel).components() {
            p.push(part);
            match std::fs::symlink_metadata(&p) {
                Ok(m) if m.is_dir() => {}
                Ok(m) if m.file_type().is_symlink() => {
                    bail!("{} is a symbolic link; robofft never writes through a link in a run directory — remove it", p.display())
                }
                Ok(_) => bail!("{} is not a directory; robofft writes a directory there — move it away", p.display()),
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => std::fs::create_dir(&p).with_context(|| format!("creating {}", p.display()))?,
                Err(e) => return Err(e).with_context(|| format!("reading {}", p.display())),
            }
        }
        Ok(p)
    }

    /// Refuses a run directory whose own sub-directories (checkpoints, the initial policy, evaluations, videos,
    /// plots) are links: what the run reads from or writes to them would be somewhere else.
    pub fn check_no_links(&self) -> Result<()> {
        for name in ["checkpoints", "initial_policy", "eval", "videos", "plots"] {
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
        let tmp = cks.join(format!(".tmp-{iteration:06}"));
        if let Ok(m) = std::fs::symlink_metadata(&tmp) {
            // remove_dir_all removes a link itself, never what it points to.
            if m.is_dir() { std::fs::remove_dir_all(&tmp) } else { std::fs::remove_file(&tmp) }.with_context(|| format!("removing {}", tmp.display()))?;
        }
        std::fs::create_dir(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
        fill(&tmp)?;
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
        let link_tmp = cks.join(".last.tmp");
        let _ = std::fs::remove_file(&link_tmp);
        std::os::unix::fs::symlink(format!("{iteration:06}"), &link_tmp)?;
        std::fs::rename(&link_tmp, cks.join("last"))?;
        sync_dir(&cks);
        Ok(dst)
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
                std::fs::remove_dir_all(self.checkpoint(it))?;
            }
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
            if t.is_dir() && (rel == Path::new("initial_policy") || iteration_policy) {
                checkpoint_dirs.push(rel.clone());
                match robofft_model::owned::foreign_in_checkpoint(&root.join(rel))? {
                    Some(f) => foreign.extend(f.into_iter().map(|f| rel.join(f))),
                    None => foreign.push(rel.clone()),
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
            eprintln!(
                "warning: {}: line(s) {}{} do not parse as metrics records (damaged, or torn by a kill); set aside unchanged in {}",
                self.metrics_path().display(),
                lines.join(", "),
                if unreadable.len() > 10 { format!(" and {} more", unreadable.len() - 10) } else { String::new() },
                side.display()
            );
        }
        if later > 0 {
            println!("[finetune] {later} metrics record(s) of iterations to be re-done (or recorded twice) moved to {}", side.display());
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
fn open_append(p: &Path) -> Result<std::fs::File> {
    use std::os::unix::fs::OpenOptionsExt;
    std::fs::OpenOptions::new().create(true).append(true).custom_flags(libc::O_NOFOLLOW).open(p).map_err(|e| {
        if e.raw_os_error() == Some(libc::ELOOP) {
            anyhow::anyhow!("{} is a symbolic link; robofft never writes through a link in a run directory — remove it", p.display())
        } else {
            anyhow::anyhow!("opening {}: {e}", p.display())
        }
    })
}

/// The pid of `name.tmp<pid>`, as `write_atomic` and the weight writer leave behind when killed.
fn atomic_temp_pid(name: &str) -> Option<u32> {
    name.rsplit_once(".tmp").filter(|(_, pid)| !pid.is_empty() && pid.bytes().all(|b| b.is_ascii_digit())).and_then(|(_, pid)| pid.parse().ok())
}

/// Whether a run writes an entry of this name at this place (relative to the run directory).
fn run_owns(rel: &Path, t: &std::fs::FileType) -> bool {
    let parts: Vec<String> = rel.components().map(|c| c.as_os_str().to_string_lossy().into_owned()).collect();
    let p: Vec<&str> = parts.iter().map(String::as_str).collect();
    let digits = |s: &str, n: usize| s.len() == n && s.bytes().all(|b| b.is_ascii_digit());
    let iteration_dir = |s: &str| s.strip_prefix("iteration_").is_some_and(|d| !d.is_empty() && d.bytes().all(|b| b.is_ascii_digit()));
    let temp = |s: &str| atomic_temp_pid(s).is_some();
    let (dir, file) = (t.is_dir(), t.is_file());
    match p.as_slice() {
        [".lock" | ".robofft" | "config.toml" | "metrics.jsonl" | METRICS_SET_ASIDE] => file,
        [n] if temp(n) => file,
        ["checkpoints" | "eval" | "videos" | "plots"] => dir,
        ["checkpoints", "last" | ".last.tmp"] => t.is_symlink(),
        ["checkpoints", n] => dir && (digits(n, 6) || n.starts_with(".tmp-") || n.contains(".unusable-")),
        ["checkpoints", n, ..] if n.starts_with(".tmp-") || n.contains(".unusable-") => true,
        ["checkpoints", n, "training_state"] => dir && digits(n, 6),
        ["checkpoints", n, "training_state", f] => file && digits(n, 6) && (matches!(*f, "state.json" | "state.safetensors") || temp(f)),
        ["eval", it] | ["videos", it] => dir && iteration_dir(it),
        ["eval", it, f] => file && iteration_dir(it) && (*f == "eval_info.json" || temp(f)),
        ["videos", it, _task] => dir && iteration_dir(it),
        ["videos", it, _task, f] => file && iteration_dir(it) && [".mp4", ".gif", ".tmp"].iter().any(|e| f.ends_with(e)),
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
