//! Reading the files of a checkpoint or run directory as what they claim to be, and writing files whole. A planted or careless
//! directory may hold a FIFO (`open` blocks until a writer comes), a device (`/dev/zero` reads forever), a
//! directory or a huge file in a file's place, directly or through a symlink: every read here checks the
//! metadata first (a FIFO is never opened), again on the open handle, and reads at most a stated size.

use crate::error::{Error, Result};
use std::io::Read;
use std::path::Path;

/// Ceiling for the JSON and text files robofft reads (configs, norm stats, state counters): far above any real
/// one (PaliGemma's `tokenizer.json` is 17 MB), far below what would exhaust memory.
pub const MAX_TEXT_BYTES: u64 = 256 << 20;

/// What a path is, for messages: "a directory", "a FIFO", ….
fn kind(meta: &std::fs::Metadata) -> &'static str {
    use std::os::unix::fs::FileTypeExt;
    let t = meta.file_type();
    if t.is_dir() {
        "a directory"
    } else if t.is_fifo() {
        "a FIFO"
    } else if t.is_char_device() || t.is_block_device() {
        "a device"
    } else if t.is_socket() {
        "a socket"
    } else {
        "not a regular file"
    }
}

fn not_regular(path: &Path, meta: &std::fs::Metadata) -> Error {
    Error::Io { path: path.into(), io: std::io::Error::new(std::io::ErrorKind::InvalidInput, format!("{}, not a regular file", kind(meta))) }
}

/// The metadata of `path` (through symlinks) when it is a regular file; otherwise an error saying what it is.
/// Call before opening or mapping a file robofft did not just write.
pub fn check_regular(path: &Path) -> Result<std::fs::Metadata> {
    let meta = std::fs::metadata(path).map_err(crate::error::io_err(path))?;
    if !meta.is_file() {
        return Err(not_regular(path, &meta));
    }
    Ok(meta)
}

/// Opens a regular file for reading: checked before the open (a FIFO would block it) and on the handle (the
/// path may have been swapped in between). Returns the file and its length.
pub fn open_regular(path: &Path) -> Result<(std::fs::File, u64)> {
    check_regular(path)?;
    // The one open of a file robofft did not write: checked before, and again on the handle below.
    #[allow(clippy::disallowed_methods)]
    let f = std::fs::File::open(path).map_err(crate::error::io_err(path))?;
    let meta = f.metadata().map_err(crate::error::io_err(path))?;
    if !meta.is_file() {
        return Err(not_regular(path, &meta));
    }
    Ok((f, meta.len()))
}

/// The whole of the regular file `path`, refused (before reading) when longer than `max_bytes`.
pub fn read_regular(path: &Path, max_bytes: u64) -> Result<Vec<u8>> {
    let (f, len) = open_regular(path)?;
    let too_big = |len: u64| Error::Io {
        path: path.into(),
        io: std::io::Error::new(std::io::ErrorKind::InvalidData, format!("{len} bytes, more than the {max_bytes} a file of this kind may hold")),
    };
    if len > max_bytes {
        return Err(too_big(len));
    }
    // Bounded again while reading: a file that grows after the check still cannot exhaust memory.
    let mut out = Vec::with_capacity(len as usize);
    f.take(max_bytes + 1).read_to_end(&mut out).map_err(crate::error::io_err(path))?;
    if out.len() as u64 > max_bytes {
        return Err(too_big(out.len() as u64));
    }
    Ok(out)
}

/// [`read_regular`] as UTF-8 text.
pub fn read_text(path: &Path, max_bytes: u64) -> Result<String> {
    String::from_utf8(read_regular(path, max_bytes)?)
        .map_err(|e| Error::Io { path: path.into(), io: std::io::Error::new(std::io::ErrorKind::InvalidData, format!("not UTF-8 text ({e})")) })
}

/// A new temp file beside `path` (`<name>.tmp<pid>`, or `<name>.tmp<pid>-<k>` when that name is taken), made
/// with exclusive create: a file or link already there — a user's, a planted one, a killed process's — is never
/// opened, replaced or deleted; the next name is taken instead. Returns its path and the open file.
pub fn create_temp_beside(path: &Path) -> Result<(std::path::PathBuf, std::fs::File)> {
    let name = path.file_name().map(|n| n.to_os_string()).unwrap_or_default();
    let mut last = None;
    for k in 0..64u32 {
        let mut n = name.clone();
        n.push(if k == 0 { format!(".tmp{}", std::process::id()) } else { format!(".tmp{}-{k}", std::process::id()) });
        let tmp = path.with_file_name(n);
        // O_CREAT|O_EXCL: fails on any existing entry, a dangling link included (never followed).
        match std::fs::OpenOptions::new().write(true).create_new(true).open(&tmp) {
            Ok(f) => return Ok((tmp, f)),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => last = Some(tmp),
            Err(e) => return Err(Error::Io { path: tmp, io: e }),
        }
    }
    let tmp = last.unwrap_or_else(|| path.to_path_buf());
    Err(Error::Io { path: tmp, io: std::io::Error::new(std::io::ErrorKind::AlreadyExists, "64 temp names beside it are taken; remove them") })
}

/// Writes `bytes` to `path` through a temp file in the same directory and a rename, so a crash leaves either
/// the old file or the new one, never half of one. The temp file is created new ([`create_temp_beside`]: a link
/// planted under its name is never written through) and the rename replaces a link at `path` itself, not its
/// target.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    use std::io::Write;
    let (tmp, mut f) = create_temp_beside(path)?;
    if let Err(e) = f.write_all(bytes).and_then(|_| f.sync_data()) {
        drop(f);
        let _ = std::fs::remove_file(&tmp);
        return Err(Error::Io { path: tmp, io: e });
    }
    drop(f);
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        Error::Io { path: path.into(), io: e }
    })
}

/// `root/rel`, made where missing, each level a real directory: a link or a file met at any level below `root`
/// is refused, so nothing written there lands outside `root`. `root` itself must already be a real directory
/// (the caller checked or made it).
pub fn create_dirs_below(root: &Path, rel: &Path) -> Result<std::path::PathBuf> {
    let mut p = root.to_path_buf();
    let refuse = |p: &Path, what: &str| {
        Error::Input(format!("{} is {what}; robofft never writes through a link or over a file below its own output directory — remove it", p.display()))
    };
    match std::fs::symlink_metadata(root) {
        Ok(m) if m.is_dir() => {}
        Ok(m) if m.file_type().is_symlink() => return Err(refuse(root, "a symbolic link")),
        Ok(_) => return Err(refuse(root, "not a directory")),
        Err(e) => return Err(Error::Io { path: root.into(), io: e }),
    }
    for part in rel.components() {
        if !matches!(part, std::path::Component::Normal(_)) {
            return Err(Error::Input(format!("{} climbs out of {} (`{}`)", rel.display(), root.display(), part.as_os_str().to_string_lossy())));
        }
        p.push(part);
        match std::fs::symlink_metadata(&p) {
            Ok(m) if m.is_dir() => {}
            Ok(m) if m.file_type().is_symlink() => return Err(refuse(&p, "a symbolic link")),
            Ok(_) => return Err(refuse(&p, "not a directory")),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => match std::fs::create_dir(&p) {
                Ok(()) => {}
                // Made meanwhile by another writer: accepted only if it is a real directory.
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists && std::fs::symlink_metadata(&p).is_ok_and(|m| m.is_dir()) => {}
                Err(e) => return Err(Error::Io { path: p, io: e }),
            },
            Err(e) => return Err(Error::Io { path: p, io: e }),
        }
    }
    Ok(p)
}

/// Whether a directory could be made at `dir` (it need not exist): its nearest existing ancestor is a
/// directory this process may create entries in. Checked before a command's work, so that an output that
/// cannot be made is reported before hours of evaluation, not after.
pub fn check_creatable(dir: &Path) -> Result<()> {
    let abs = if dir.is_absolute() { dir.to_path_buf() } else { std::env::current_dir().map_err(crate::error::io_err("."))?.join(dir) };
    let mut cur = abs.as_path();
    loop {
        match std::fs::metadata(cur) {
            Ok(m) if m.is_dir() => break,
            Ok(_) => {
                return Err(Error::Input(format!("{} cannot be made: {} is a file, not a directory", dir.display(), cur.display())));
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound || e.raw_os_error() == Some(libc::ENOTDIR) => {
                cur = cur.parent().ok_or_else(|| Error::Input(format!("{} cannot be made: no existing directory above it", dir.display())))?;
            }
            Err(e) => return Err(Error::Io { path: cur.into(), io: e }),
        }
    }
    // access() answers for this process's real ids and says EROFS for a read-only file system, which a metadata
    // check would not.
    if let Err(e) = rustix::fs::access(cur, rustix::fs::Access::WRITE_OK | rustix::fs::Access::EXEC_OK) {
        let e = std::io::Error::from(e);
        return Err(Error::Input(format!("{} cannot be made: {} does not let this process create entries ({e})", dir.display(), cur.display())));
    }
    Ok(())
}

/// Writes `bytes` to a file that must not exist yet (exclusive create: an entry already there, a link
/// included, is an error, never written through).
pub fn write_new(path: &Path, bytes: &[u8]) -> Result<()> {
    use std::io::Write;
    let mut f = std::fs::OpenOptions::new().write(true).create_new(true).open(path).map_err(crate::error::io_err(path))?;
    f.write_all(bytes).map_err(crate::error::io_err(path))
}
