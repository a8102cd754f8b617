//! What robofft may replace or delete: only what it can prove it wrote. Every directory robofft makes as a
//! whole — a checkpoint, a run directory, a scratch directory — carries a marker file, `.robofft`, naming its
//! kind and, for a checkpoint, every file robofft put in it. `--force` / `--overwrite` replace only a
//! directory whose marker has the expected kind and that holds nothing but the files robofft wrote there;
//! anything else is refused with the foreign files named. Replacing never deletes a file outside that list,
//! and an output written without `--force` never replaces anything, not even a directory that appeared
//! between the check and the rename (`renameat2(RENAME_NOREPLACE)`).

use crate::error::{io_err, Error, Result};
use std::fs::FileType;
use std::path::{Component, Path, PathBuf};

/// The marker file's name.
pub const MARKER: &str = ".robofft";

/// What a marked directory is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Kind {
    /// `config.json` + weights + tokenizer + norm stats, as `write_checkpoint_dir` writes them.
    Checkpoint,
    /// A finetuning run's directory (`runs/<name>-<time>`).
    Run,
    /// A process's temporary directory (`robofft-<what>-<pid>`, a checkpoint being written).
    Scratch,
    /// A directory of figures and tables (`study --out`, `quickstart --policy mlp --out`); its marker lists
    /// the files robofft wrote at its top level.
    Report,
    /// An unusable checkpoint a resume moved aside (`checkpoints/<iteration>.unusable-<time>`); its marker
    /// lists the files robofft had written there.
    SetAside,
}

impl Kind {
    pub fn name(self) -> &'static str {
        match self {
            Kind::Checkpoint => "checkpoint",
            Kind::Run => "run",
            Kind::Scratch => "scratch",
            Kind::Report => "report",
            Kind::SetAside => "set-aside checkpoint",
        }
    }
}

/// The marker's content.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Marker {
    pub kind: Kind,
    /// The files robofft wrote, relative to the directory (checkpoints; a report's top-level files; empty for
    /// the other kinds).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub files: Vec<String>,
}

/// Reads `dir`'s marker: `None` when there is none or it is not a regular file robofft could have written
/// (a link, a FIFO, a directory, an oversized or unparsable file — none of which proves anything).
pub fn read_marker(dir: &Path) -> Option<Marker> {
    let p = dir.join(MARKER);
    let meta = std::fs::symlink_metadata(&p).ok()?;
    if !meta.file_type().is_file() {
        return None;
    }
    serde_json::from_slice(&crate::fsio::read_regular(&p, 16 << 20).ok()?).ok()
}

/// Writes `dir`'s marker (atomically). For a checkpoint, the files are every regular file under `dir` at this
/// moment, for a report every regular file at its top level: call it last, once everything else is written.
pub fn write_marker(dir: &Path, kind: Kind) -> Result<()> {
    let listed = |(rel, t): &(PathBuf, FileType)| match kind {
        Kind::Checkpoint | Kind::SetAside => t.is_file(),
        Kind::Report => t.is_file() && rel.components().count() == 1,
        Kind::Run | Kind::Scratch => false,
    };
    let files: Vec<PathBuf> = walk(dir)?.into_iter().filter(|e| listed(e) && e.0 != Path::new(MARKER)).map(|(rel, _)| rel).collect();
    write_marker_listing(dir, kind, &files)
}

/// Writes `dir`'s marker (atomically) listing exactly `files` (relative to `dir`): for a kind whose files the
/// caller has already sorted into robofft's and a stranger's.
pub fn write_marker_listing(dir: &Path, kind: Kind, files: &[PathBuf]) -> Result<()> {
    let mut files: Vec<String> = files.iter().map(|rel| rel.to_string_lossy().into_owned()).collect();
    files.sort();
    let json = serde_json::to_vec_pretty(&Marker { kind, files }).expect("serialisable");
    crate::fsio::write_atomic(&dir.join(MARKER), &json)
}

/// Every entry under `root`, depth first, as (path relative to `root`, its own type): links are listed, never
/// followed, so nothing outside `root` is ever reached.
pub fn walk(root: &Path) -> Result<Vec<(PathBuf, FileType)>> {
    let mut out = Vec::new();
    let mut stack = vec![PathBuf::new()];
    while let Some(rel) = stack.pop() {
        let d = root.join(&rel);
        for e in std::fs::read_dir(&d).map_err(io_err(&d))? {
            let e = e.map_err(io_err(&d))?;
            let t = e.file_type().map_err(io_err(e.path()))?;
            let r = rel.join(e.file_name());
            if t.is_dir() {
                stack.push(r.clone());
            }
            out.push((r, t));
        }
    }
    Ok(out)
}

/// "a, b, c and 4 more" for a message.
pub fn describe(paths: &[PathBuf]) -> String {
    let mut names: Vec<String> = paths.iter().take(5).map(|p| p.display().to_string()).collect();
    if paths.len() > 5 {
        names.push(format!("and {} more", paths.len() - 5));
    }
    names.join(", ")
}

/// What the user's directory `dir` is to a command that would write a `kind` there.
#[derive(Debug, PartialEq, Eq)]
pub enum Existing {
    /// Nothing at that path.
    Absent,
    /// An empty directory (taken over).
    Empty,
    /// A directory robofft wrote as a `kind`, holding only what robofft wrote there.
    Owned,
}

/// Whether a checkpoint directory is robofft's and whole: its marker says `checkpoint` and every entry under
/// it is a directory or one of the files the marker lists (or the marker itself). Returns the foreign
/// entries (empty when it is robofft's), or `None` when it has no checkpoint marker.
pub fn foreign_in_checkpoint(dir: &Path) -> Result<Option<Vec<PathBuf>>> {
    let Some(m) = read_marker(dir).filter(|m| m.kind == Kind::Checkpoint) else { return Ok(None) };
    let listed: std::collections::HashSet<&str> = m.files.iter().map(String::as_str).collect();
    let foreign = walk(dir)?
        .into_iter()
        .filter(|(rel, t)| !t.is_dir() && rel != Path::new(MARKER) && !(t.is_file() && listed.contains(rel.to_string_lossy().as_ref())))
        .map(|(rel, _)| rel)
        .collect();
    Ok(Some(foreign))
}

/// Checks that a `kind` may be written at `dir`: absent, an empty directory, or — only with `replace` — a
/// directory robofft wrote as that kind with nothing foreign in it (`foreign` decides for a run; a checkpoint
/// uses its marker's list). `flag` is the option that allows replacing (`--force`), for the message.
pub fn check_writable(dir: &Path, kind: Kind, replace: bool, flag: &str, foreign: &dyn Fn(&Path) -> Result<Vec<PathBuf>>) -> Result<Existing> {
    let meta = match std::fs::symlink_metadata(dir) {
        Ok(m) => m,
        // ENOTDIR: a file on the way; absent for this check, and the creatability check says what is wrong.
        Err(e) if e.kind() == std::io::ErrorKind::NotFound || e.raw_os_error() == Some(libc::ENOTDIR) => return Ok(Existing::Absent),
        Err(e) => return Err(Error::Io { path: dir.into(), io: e }),
    };
    if meta.file_type().is_symlink() {
        return Err(Error::Input(format!(
            "{} is a symbolic link; robofft writes a {} only into a real directory it can check (give the link's target, or another path)",
            dir.display(),
            kind.name()
        )));
    }
    if !meta.is_dir() {
        return Err(Error::Input(format!("{} is a file, not a directory; robofft never replaces it — give a directory path", dir.display())));
    }
    let entries = walk(dir)?;
    if entries.is_empty() {
        return Ok(Existing::Empty);
    }
    let marker = read_marker(dir);
    let ours = marker.as_ref().is_some_and(|m| m.kind == kind);
    if !ours {
        let mut top: Vec<PathBuf> = entries.into_iter().map(|(p, _)| p).filter(|p| p.components().count() == 1).collect();
        top.sort();
        let why = match marker {
            Some(m) => format!("its {MARKER} marker says it is a robofft {}, not a {}", m.kind.name(), kind.name()),
            None => format!("it has no {MARKER} marker, so robofft did not write it"),
        };
        return Err(Error::Input(format!(
            "{} is not empty and {why} (it holds {}); robofft replaces only a {} directory it wrote itself — choose another path, or move those files away yourself",
            dir.display(),
            describe(&top),
            kind.name()
        )));
    }
    let mut strangers = foreign(dir)?;
    if !strangers.is_empty() {
        strangers.sort();
        return Err(Error::Input(format!(
            "{} is a robofft {} but also holds files robofft did not write there ({}); nothing was replaced — move them away first",
            dir.display(),
            kind.name(),
            describe(&strangers)
        )));
    }
    if !replace {
        return Err(Error::Input(format!("{} already holds a robofft {}; pass {flag} to replace it", dir.display(), kind.name())));
    }
    Ok(Existing::Owned)
}

/// The foreign entries of a checkpoint directory (for [`check_writable`]).
pub fn checkpoint_foreign(dir: &Path) -> Result<Vec<PathBuf>> {
    Ok(foreign_in_checkpoint(dir)?.unwrap_or_default())
}

/// Deletes a checkpoint directory robofft wrote: the files its marker lists, then the directories left
/// empty, then the marker. Anything else found there stays, and is returned (the directory then stays too).
pub fn remove_checkpoint(dir: &Path) -> Result<Vec<PathBuf>> {
    let Some(m) = read_marker(dir).filter(|m| m.kind == Kind::Checkpoint) else {
        return Ok(walk(dir)?.into_iter().map(|(p, _)| p).collect());
    };
    for f in &m.files {
        let rel = Path::new(f);
        // A listed name that climbs out (`../x`) or is absolute is no name robofft writes.
        if !rel.components().all(|c| matches!(c, Component::Normal(_))) {
            continue;
        }
        let p = dir.join(rel);
        if std::fs::symlink_metadata(&p).is_ok_and(|t| t.file_type().is_file()) {
            std::fs::remove_file(&p).map_err(io_err(&p))?;
        }
    }
    remove_empty_dirs(dir)?;
    let left: Vec<PathBuf> = walk(dir)?.into_iter().map(|(p, _)| p).filter(|p| p != Path::new(MARKER)).collect();
    if left.is_empty() {
        let _ = std::fs::remove_file(dir.join(MARKER));
        std::fs::remove_dir(dir).map_err(io_err(dir))?;
    }
    Ok(left)
}

/// Removes the empty (real) directories under `dir`, deepest first; `remove_dir` refuses a non-empty one.
pub fn remove_empty_dirs(dir: &Path) -> Result<()> {
    let mut dirs: Vec<PathBuf> = walk(dir)?.into_iter().filter(|(_, t)| t.is_dir()).map(|(p, _)| p).collect();
    dirs.sort_by_key(|p| std::cmp::Reverse(p.components().count()));
    for d in dirs {
        let _ = std::fs::remove_dir(dir.join(d));
    }
    Ok(())
}

/// The entries at a report directory's top level that robofft did not write there: everything but the marker,
/// the regular files its marker lists, and the real directories named in `own_dirs` (a study's `runs/`, whose
/// runs carry their own markers).
pub fn report_foreign(dir: &Path, own_dirs: &[&str]) -> Result<Vec<PathBuf>> {
    let listed = read_marker(dir).filter(|m| m.kind == Kind::Report).map(|m| m.files).unwrap_or_default();
    Ok(walk(dir)?
        .into_iter()
        .filter(|(rel, t)| {
            rel.components().count() == 1
                && rel != Path::new(MARKER)
                && !(t.is_file() && listed.iter().any(|f| Path::new(f) == rel))
                && !(t.is_dir() && own_dirs.iter().any(|d| Path::new(d) == rel))
        })
        .map(|(rel, _)| rel)
        .collect())
}

/// Whether robofft may write a report at `dir` (see [`prepare_report_dir`]), without making anything: for a
/// command's first check, before its work, so that a run that fails leaves no directory behind.
pub fn check_report_dir(dir: &Path, own_dirs: &[&str]) -> Result<Existing> {
    let existing = check_writable(dir, Kind::Report, true, "", &|d| report_foreign(d, own_dirs))?;
    if existing == Existing::Absent {
        crate::fsio::check_creatable(dir)?;
    }
    Ok(existing)
}

/// Makes `dir` a report directory robofft may write its figures and tables into: creates it (with its
/// parents) when absent, takes over an empty one, and accepts one that is already a robofft report holding
/// nothing foreign ([`report_foreign`]); refuses anything else, naming what is there. Its files are replaced
/// on the next run (temp + rename); call [`write_marker`]`(dir, Kind::Report)` once they are written.
pub fn prepare_report_dir(dir: &Path, own_dirs: &[&str]) -> Result<()> {
    match check_report_dir(dir, own_dirs)? {
        Existing::Owned => Ok(()),
        Existing::Absent | Existing::Empty => {
            std::fs::create_dir_all(dir).map_err(io_err(dir))?;
            write_marker(dir, Kind::Report)
        }
    }
}

/// Makes a new marked scratch directory in `parent`, `<prefix><pid>-<random>`, with exclusive create: never a
/// name that exists (a user's directory, a planted link, a killed process's leftover), so nobody can choose in
/// advance where robofft's files land. `private`: readable by this user only (for a shared `$TMPDIR`).
pub fn make_fresh_scratch(parent: &Path, prefix: &str, private: bool) -> Result<PathBuf> {
    use std::os::unix::fs::DirBuilderExt;
    for _ in 0..16 {
        let dir = parent.join(format!("{prefix}{}-{:016x}", std::process::id(), rand::random::<u64>()));
        match std::fs::DirBuilder::new().mode(if private { 0o700 } else { 0o777 }).create(&dir) {
            Ok(()) => {
                write_marker(&dir, Kind::Scratch)?;
                return Ok(dir);
            }
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(Error::Io { path: dir, io: e }),
        }
    }
    Err(Error::Input(format!("could not make a new scratch directory in {} (16 random names taken)", parent.display())))
}

/// Removes the entries of `dir` named `<prefix><pid>-…` whose process is gone — only real directories of this
/// user that carry a robofft marker (what a killed robofft left), never a user's file, a link, another user's
/// directory, or a live process's.
pub fn remove_dead_temps(dir: &Path, prefix: &str) {
    use std::os::unix::fs::MetadataExt;
    let Ok(entries) = std::fs::read_dir(dir) else { return };
    let me = rustix::process::geteuid().as_raw();
    for e in entries.filter_map(|e| e.ok()) {
        let name = e.file_name().to_string_lossy().into_owned();
        let Some(pid) = name.strip_prefix(prefix).and_then(|p| p.split('-').next()).and_then(|p| p.parse::<u32>().ok()) else { continue };
        let p = e.path();
        let mine = std::fs::symlink_metadata(&p).is_ok_and(|m| m.is_dir() && m.uid() == me);
        if !mine || pid == std::process::id() || process_alive(pid) {
            continue;
        }
        if read_marker(&p).is_some_and(|m| matches!(m.kind, Kind::Scratch | Kind::Checkpoint)) {
            let _ = std::fs::remove_dir_all(&p);
        }
    }
}

/// Whether a process with this pid exists (its `/proc` entry).
pub fn process_alive(pid: u32) -> bool {
    Path::new("/proc").join(pid.to_string()).exists()
}

/// `rename(from, to)` that fails with `AlreadyExists` instead of replacing `to` (Linux `renameat2` with
/// `RENAME_NOREPLACE`): two writers of the same new path cannot both succeed. Where the file system does not
/// support the flag, a check-then-rename (racy, but never replaces what the check saw).
pub fn rename_noreplace(from: &Path, to: &Path) -> std::io::Result<()> {
    #[cfg(target_os = "linux")]
    {
        use rustix::fs::{renameat_with, RenameFlags, CWD};
        match renameat_with(CWD, from, CWD, to, RenameFlags::NOREPLACE) {
            Ok(()) => return Ok(()),
            Err(e) if e == rustix::io::Errno::INVAL || e == rustix::io::Errno::NOSYS => {}
            Err(e) => return Err(e.into()),
        }
    }
    if std::fs::symlink_metadata(to).is_ok() {
        return Err(std::io::Error::new(std::io::ErrorKind::AlreadyExists, format!("{} exists", to.display())));
    }
    std::fs::rename(from, to)
}

/// Refuses an output that is, holds, or lies inside one of the command's inputs (`(how the command names it,
/// path)`): replacing or filling it would delete or alter what the command reads — a run's checkpoint exported
/// over itself (and its trained tensors rounded in place), weights replaced by their own conversion. Every
/// writer calls this before its work, with all of its inputs.
pub fn refuse_overlap(out: &Path, out_name: &str, inputs: &[(&str, &Path)]) -> Result<()> {
    for (name, input) in inputs {
        let how = if contains(out, input) {
            "is or holds"
        } else if contains(input, out) {
            "lies inside"
        } else {
            continue;
        };
        return Err(Error::Input(format!(
            "{out_name} {} {how} {name} {}, which this command reads; robofft never writes an output over or into its own input — write it elsewhere",
            out.display(),
            input.display()
        )));
    }
    Ok(())
}

/// Whether `inner` is `outer` or lies inside it, after resolving both (a path that does not exist yet is
/// resolved through its nearest existing ancestor).
pub fn contains(outer: &Path, inner: &Path) -> bool {
    match (resolve(outer), resolve(inner)) {
        (Some(o), Some(i)) => i.starts_with(o),
        _ => false,
    }
}

/// `p` made absolute with its links resolved, as far as it exists; the rest appended as written.
fn resolve(p: &Path) -> Option<PathBuf> {
    let abs = if p.is_absolute() { p.to_path_buf() } else { std::env::current_dir().ok()?.join(p) };
    let mut rest = Vec::new();
    let mut cur = abs.as_path();
    loop {
        if let Ok(c) = std::fs::canonicalize(cur) {
            let mut out = c;
            for r in rest.iter().rev() {
                out.push(r);
            }
            return Some(out);
        }
        rest.push(cur.file_name()?.to_os_string());
        cur = cur.parent()?;
    }
}
