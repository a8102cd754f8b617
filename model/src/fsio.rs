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

/// Writes `bytes` to `path` through a temp file in the same directory and a rename, so a crash leaves either
/// the old file or the new one, never half of one. The temp file is created new (`O_EXCL`: a link planted
/// under its name is never written through) and the rename replaces a link at `path` itself, not its target.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    use std::io::Write;
    let tmp = crate::weights::tmp_path(path);
    // A leftover of a process that had this pid: removing a link removes the link, not what it points to.
    if std::fs::symlink_metadata(&tmp).is_ok_and(|m| !m.is_dir()) {
        let _ = std::fs::remove_file(&tmp);
    }
    let write = || -> std::io::Result<()> {
        let mut f = std::fs::OpenOptions::new().write(true).create_new(true).open(&tmp)?;
        f.write_all(bytes)?;
        f.sync_data()
    };
    if let Err(e) = write() {
        let _ = std::fs::remove_file(&tmp);
        return Err(Error::Io { path: tmp, io: e });
    }
    std::fs::rename(&tmp, path).map_err(crate::error::io_err(path))
}
