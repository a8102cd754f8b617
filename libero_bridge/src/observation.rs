//! robosuite's raw observation → what π0 sees, exactly as openpi's LIBERO client builds it: both cameras
//! rotated 180° (`img[::-1, ::-1]`: robosuite renders in OpenGL's bottom-up orientation), state =
//! eef position (3) + axis-angle of the eef quaternion (3) + gripper finger positions (2). The resize to the
//! model's resolution (with pad) happens in the policy's pre-processing, as on openpi's policy server.

use anyhow::{ensure, Result};
use robofft_env::EnvObservation;
use robofft_model::preprocess::RgbImage;
use serde::{Deserialize, Serialize};

/// One observation as the LIBERO worker's `reset`/`step` return it: robosuite's raw values; the images are
/// the reply's blob, their shapes in `images`.
#[derive(Debug, Clone, Serialize, Deserialize, Default)]
#[serde(default)]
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

impl FrameMeta {
    /// A worker reply's value and array shapes as a frame.
    pub fn from_reply(value: Option<serde_json::Value>, arrays: &[Vec<usize>]) -> Result<Self> {
        let mut meta: FrameMeta =
            serde_json::from_value(value.unwrap_or_default()).map_err(|e| anyhow::anyhow!("a LIBERO observation that does not read: {e}"))?;
        meta.images = arrays
            .iter()
            .map(|s| <[usize; 3]>::try_from(s.as_slice()).map_err(|_| anyhow::anyhow!("a LIBERO camera image of shape {s:?}, expected [height, width, 3]")))
            .collect::<Result<_>>()?;
        Ok(meta)
    }
}

/// robosuite's `quat2axisangle` (quaternion in x, y, z, w order), which openpi copies.
pub fn quat2axisangle(q: [f64; 4]) -> [f64; 3] {
    let w = q[3].clamp(-1.0, 1.0);
    let den = (1.0 - w * w).sqrt();
    if den == 0.0 {
        return [0.0; 3];
    }
    let s = 2.0 * w.acos() / den;
    [q[0] * s, q[1] * s, q[2] * s]
}

/// The 8-D LIBERO state π0 was trained on.
pub fn libero_state(meta: &FrameMeta) -> Vec<f32> {
    let aa = quat2axisangle(meta.eef_quat);
    meta.eef_pos.iter().chain(aa.iter()).chain(meta.gripper_qpos.iter()).map(|&x| x as f32).collect()
}

/// The raw camera frames of a reply, in robosuite's orientation.
pub fn raw_images(meta: &FrameMeta, blob: &[u8]) -> Result<Vec<RgbImage>> {
    let mut out = Vec::with_capacity(meta.images.len());
    let mut at = 0;
    for &[h, w, c] in &meta.images {
        ensure!(c == 3, "camera image with {c} channels, expected RGB");
        let n = h * w * 3;
        ensure!(at + n <= blob.len(), "worker reply holds {} image bytes, its header describes more", blob.len());
        out.push(RgbImage::new(h, w, blob[at..at + n].to_vec())?);
        at += n;
    }
    ensure!(at == blob.len(), "worker reply holds {} image bytes, its header describes {at}", blob.len());
    Ok(out)
}

/// Camera slots in π0's order: base (agentview), left wrist (eye-in-hand), then masked black images for the
/// remaining slots (openpi's `right_wrist_0_rgb = zeros`, mask False for π0).
pub fn env_observation(meta: &FrameMeta, blob: &[u8], prompt: &str, num_cameras: usize) -> Result<EnvObservation> {
    let raw = raw_images(meta, blob)?;
    ensure!(raw.len() == 2, "LIBERO worker sent {} cameras, expected agentview and wrist", raw.len());
    ensure!(num_cameras >= 2, "the model has {num_cameras} camera slots; LIBERO needs 2 (agentview, wrist)");
    let (h, w) = (raw[0].height, raw[0].width);
    let mut images: Vec<RgbImage> = raw.iter().map(RgbImage::rotate_180).collect();
    let mut image_masks = vec![true, true];
    while images.len() < num_cameras {
        images.push(RgbImage::new(h, w, vec![0; h * w * 3])?);
        image_masks.push(false);
    }
    Ok(EnvObservation { images, image_masks, prompt: prompt.to_string(), state: libero_state(meta) })
}
