//! Rollout videos: MP4 through an `ffmpeg` binary when one is on PATH (raw RGB piped in), GIF otherwise
//! (pure Rust). 10 fps, as openpi's LIBERO client writes them.

use anyhow::{bail, Context, Result};
use robofft_model::preprocess::RgbImage;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

pub const FPS: u32 = 10;

fn ffmpeg() -> Option<PathBuf> {
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path).map(|d| d.join("ffmpeg")).find(|p| p.is_file())
}

/// Writes `frames` to `stem.mp4` or `stem.gif`; returns the path written. The directory of `stem` must exist
/// (the caller makes it below its output directory, refusing links: `fsio::create_dirs_below`). The video is
/// written to a new temp file (exclusive create) and renamed into place, so a link planted at the video's
/// name is replaced, never written through.
pub fn write_video(stem: &Path, frames: &[RgbImage]) -> Result<PathBuf> {
    if frames.is_empty() {
        bail!("no frames to write for {}", stem.display());
    }
    let (h, w) = (frames[0].height, frames[0].width);
    if let Some(ff) = ffmpeg() {
        let out = stem.with_extension("mp4");
        let (tmp, file) = robofft_model::fsio::create_temp_beside(&out)?;
        drop(file);
        let mut child = Command::new(ff)
            .args(["-loglevel", "error", "-y", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", &format!("{w}x{h}"), "-r", &FPS.to_string(), "-i", "-"])
            .args(["-pix_fmt", "yuv420p", "-vcodec", "libx264", "-f", "mp4"])
            .arg(&tmp)
            .stdin(Stdio::piped())
            .spawn()
            .context("starting ffmpeg")?;
        {
            let stdin = child.stdin.as_mut().expect("piped");
            for f in frames {
                stdin.write_all(&f.data)?;
            }
        }
        if child.wait()?.success() {
            std::fs::rename(&tmp, &out).with_context(|| format!("moving the video into {}", out.display()))?;
            return Ok(out);
        }
        let _ = std::fs::remove_file(&tmp);
        tracing::warn!("ffmpeg failed for {}; writing a GIF instead", out.display());
    }
    let out = stem.with_extension("gif");
    let (tmp, file) = robofft_model::fsio::create_temp_beside(&out)?;
    {
        let mut enc = gif::Encoder::new(std::io::BufWriter::new(file), w as u16, h as u16, &[])?;
        enc.set_repeat(gif::Repeat::Infinite)?;
        for f in frames {
            let mut frame = gif::Frame::from_rgb_speed(w as u16, h as u16, &f.data, 10);
            frame.delay = (100 / FPS) as u16;
            enc.write_frame(&frame)?;
        }
    }
    std::fs::rename(&tmp, &out)?;
    Ok(out)
}
