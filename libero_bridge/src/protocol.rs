//! The pipe protocol between the robofft process and its Python-simulator workers, simulator-neutral. A
//! frame is `[u32 LE header length][JSON header][u32 LE blob length][blob]`: small structured fields travel
//! as JSON, bulk arrays (camera images) as one raw blob, so a step costs one copy per image.
//!
//! A worker first gets [`Request::Hello`], which names the Python module it serves; after that every
//! request is a [`Request::Call`] of one of the module's functions with JSON arguments. A reply's `value` is
//! the function's result as JSON; the byte arrays it returned under the key `_blob` are the blob, back to
//! back, their shapes in `arrays`.

use anyhow::{bail, Context, Result};
use serde::{de::DeserializeOwned, Deserialize, Serialize};
use std::io::{Read, Write};

/// Largest frame accepted (a corrupt length must not allocate gigabytes): 64 cameras of 1024² RGB.
const MAX_FRAME: usize = 64 * 1024 * 1024 * 3;

/// The key of a result dict whose list of byte arrays travels as the blob.
pub const BLOB_KEY: &str = "_blob";

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(tag = "op", rename_all = "snake_case")]
pub enum Request {
    /// Handshake: loads `module` (from `source` when given, else imported by name with `sys_path` first on the
    /// path) after adding `site` (a venv's site-packages) as a site dir. The reply holds the module's
    /// `versions()` (when it has one) and the embedded interpreter's version.
    Hello {
        module: String,
        source: Option<String>,
        sys_path: Vec<String>,
        site: Option<String>,
    },
    /// `module.method(*args)`.
    Call {
        method: String,
        args: Vec<serde_json::Value>,
    },
    Exit,
}

impl Request {
    pub fn call(method: &str, args: Vec<serde_json::Value>) -> Self {
        Request::Call { method: method.into(), args }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, Default)]
pub struct Reply {
    pub ok: bool,
    pub error: Option<String>,
    /// The function's result (its `_blob` entry taken out).
    pub value: Option<serde_json::Value>,
    /// Shapes of the blob's arrays, in blob order.
    #[serde(default)]
    pub arrays: Vec<Vec<usize>>,
}

impl Reply {
    pub fn error(msg: String) -> Self {
        Reply { ok: false, error: Some(msg), ..Default::default() }
    }
}

pub fn write_frame<W: Write, T: Serialize>(w: &mut W, header: &T, blob: &[u8]) -> Result<()> {
    let h = serde_json::to_vec(header)?;
    w.write_all(&(h.len() as u32).to_le_bytes())?;
    w.write_all(&h)?;
    w.write_all(&(blob.len() as u32).to_le_bytes())?;
    w.write_all(blob)?;
    w.flush()?;
    Ok(())
}

fn read_len<R: Read>(r: &mut R, what: &str) -> Result<usize> {
    let mut b = [0u8; 4];
    r.read_exact(&mut b).with_context(|| format!("reading the {what} length"))?;
    let n = u32::from_le_bytes(b) as usize;
    if n > MAX_FRAME {
        bail!("corrupt frame: {what} of {n} bytes");
    }
    Ok(n)
}

/// Reads one frame; `Ok(None)` on a clean end of stream before a frame starts.
pub fn read_frame<R: Read, T: DeserializeOwned>(r: &mut R) -> Result<Option<(T, Vec<u8>)>> {
    let mut b = [0u8; 4];
    match r.read(&mut b[..1]) {
        Ok(0) => return Ok(None),
        Ok(_) => {}
        Err(e) => return Err(e.into()),
    }
    r.read_exact(&mut b[1..]).context("reading the header length")?;
    let n = u32::from_le_bytes(b) as usize;
    if n > MAX_FRAME {
        bail!("corrupt frame: header of {n} bytes");
    }
    let mut h = vec![0u8; n];
    r.read_exact(&mut h).context("reading the header")?;
    let header = serde_json::from_slice(&h).with_context(|| format!("bad frame header: {}", String::from_utf8_lossy(&h[..h.len().min(200)])))?;
    let m = read_len(r, "blob")?;
    let mut blob = vec![0u8; m];
    r.read_exact(&mut blob).context("reading the blob")?;
    Ok(Some((header, blob)))
}
