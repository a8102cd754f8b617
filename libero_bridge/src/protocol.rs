//! The pipe protocol between the robofft process and its LIBERO workers. A frame is
//! `[u32 LE header length][JSON header][u32 LE blob length][blob]`: small structured fields travel as JSON,
//! the camera images as one raw blob (HWC uint8, cameras back to back), so a step costs one copy per image.

use anyhow::{bail, Context, Result};
use serde::{de::DeserializeOwned, Deserialize, Serialize};
use std::io::{Read, Write};

/// Largest frame accepted (a corrupt length must not allocate gigabytes): 64 cameras of 1024² RGB.
const MAX_FRAME: usize = 64 * 1024 * 1024 * 3;

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(tag = "op", rename_all = "snake_case")]
pub enum Request {
    /// Handshake: versions of the embedded interpreter and of the simulator stack.
    Hello,
    DescribeSuite {
        suite: String,
    },
    /// (Re)builds the slot's env when the task or render settings changed, resets it to an init state and
    /// runs the no-op warm-up.
    Reset {
        slot: usize,
        suite: String,
        task: usize,
        init_state: usize,
        num_steps_wait: usize,
        resolution: usize,
        seed: u64,
        fast_render: bool,
    },
    Step {
        slot: usize,
        action: Vec<f64>,
    },
    /// Drops a slot's env (after a Python error leaves it in an unknown state).
    Close {
        slot: usize,
    },
    /// Test hooks: robosuite's raw values, moving an object, the BDDL goal.
    RawState {
        slot: usize,
    },
    PlaceObject {
        slot: usize,
        object: String,
        target: String,
        dz: f64,
    },
    GoalState {
        slot: usize,
    },
    Exit,
}

/// One observation as the worker sends it: robosuite's raw values; images are in the blob.
#[derive(Debug, Clone, Serialize, Deserialize, Default)]
pub struct FrameMeta {
    /// [height, width, 3] per camera, in blob order (agentview, wrist).
    pub images: Vec<[usize; 3]>,
    pub eef_pos: [f64; 3],
    /// robosuite order (x, y, z, w).
    pub eef_quat: [f64; 4],
    pub gripper_qpos: [f64; 2],
    pub reward: f64,
    pub done: bool,
    pub success: bool,
    /// Time spent inside `env.step` in Python, for the bridge-overhead benchmark.
    pub python_seconds: f64,
    pub language: Option<String>,
}

#[derive(Debug, Clone, Serialize, Deserialize, Default)]
pub struct Reply {
    pub ok: bool,
    pub error: Option<String>,
    pub frame: Option<FrameMeta>,
    /// Any other result, as JSON.
    pub value: Option<serde_json::Value>,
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
