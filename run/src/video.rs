//! Rollout videos: H.264 in MP4, encoded in-process (OpenH264, built from source by the `openh264` crate) and
//! muxed by the `mp4` crate — no `ffmpeg` binary needed. 10 fps, as openpi's LIBERO client writes them.
//!
//! OpenH264 emits Annex-B NAL units (start-code prefixed) with the parameter sets in the first access unit; MP4
//! wants them apart: SPS and PPS go into the track's `avcC` box, and every sample is its access unit's other NAL
//! units, each prefixed by its 4-byte big-endian length (ISO/IEC 14496-15).

use anyhow::{bail, Context, Result};
use openh264::encoder::{Encoder, EncoderConfig, FrameRate, QpRange, RateControlMode};
use openh264::formats::{RgbSliceU8, YUVBuffer};
use openh264::OpenH264API;
use robofft_model::preprocess::RgbImage;
use std::path::{Path, PathBuf};

pub const FPS: u32 = 10;
/// Track timescale (ticks per second); one frame lasts `TIMESCALE / FPS` ticks.
const TIMESCALE: u32 = 1000;

/// Splits an Annex-B byte stream into its NAL units (start codes removed).
fn nal_units(stream: &[u8]) -> Vec<&[u8]> {
    let mut starts = Vec::new(); // (index of the start code, index of the NAL's first byte)
    let mut i = 0;
    while i + 3 <= stream.len() {
        if stream[i] == 0 && stream[i + 1] == 0 && stream[i + 2] == 1 {
            let code_at = if i > 0 && stream[i - 1] == 0 { i - 1 } else { i };
            starts.push((code_at, i + 3));
            i += 3;
        } else {
            i += 1;
        }
    }
    let mut out = Vec::with_capacity(starts.len());
    for (k, &(_, begin)) in starts.iter().enumerate() {
        let end = starts.get(k + 1).map_or(stream.len(), |&(code_at, _)| code_at);
        if end > begin {
            out.push(&stream[begin..end]);
        }
    }
    out
}

/// OpenH264 refuses pictures smaller than one macroblock.
const MIN_SIDE: usize = 16;

/// The size the encoder takes: even (4:2:0 chroma) and at least one macroblock a side.
fn encoded_size(width: usize, height: usize) -> (usize, usize) {
    ((width + width % 2).max(MIN_SIDE), (height + height % 2).max(MIN_SIDE))
}

/// The frame as the encoder takes it: padded to `encoded_size` by repeating the last row and column, so the
/// source's pixels are the picture's top-left (borrowed when no padding is needed).
fn padded_rgb(f: &RgbImage) -> std::borrow::Cow<'_, [u8]> {
    let (w, h) = encoded_size(f.width, f.height);
    if (w, h) == (f.width, f.height) {
        return std::borrow::Cow::Borrowed(&f.data);
    }
    let mut out = Vec::with_capacity(w * h * 3);
    for y in 0..h {
        let row = &f.data[y.min(f.height - 1) * f.width * 3..][..f.width * 3];
        out.extend_from_slice(row);
        for _ in f.width..w {
            out.extend_from_slice(&row[row.len() - 3..]);
        }
    }
    std::borrow::Cow::Owned(out)
}

/// An encoded video: its parameter sets and one AVCC sample per frame with whether it is a key frame.
struct H264 {
    sps: Vec<u8>,
    pps: Vec<u8>,
    samples: Vec<(Vec<u8>, bool)>,
}

/// Encodes `frames` (all of one size) as H.264 access units of `encoded_size`.
fn encode_h264(frames: &[RgbImage]) -> Result<H264> {
    let (w0, h0) = (frames[0].width, frames[0].height);
    // Rate control off, the quantiser held in a high-quality band: eval videos are short and small, and no frame
    // may be skipped (the file holds exactly one sample per rollout frame; a rate-controlled mode would drop
    // frames to meet its bitrate, and OpenH264 warns when asked not to).
    let config =
        EncoderConfig::new().max_frame_rate(FrameRate::from_hz(FPS as f32)).rate_control_mode(RateControlMode::Off).qp(QpRange::new(18, 24)).skip_frames(false);
    let mut encoder = Encoder::with_api_config(OpenH264API::from_source(), config).context("starting the H.264 encoder")?;
    let (mut sps, mut pps) = (None, None);
    let mut samples = Vec::with_capacity(frames.len());
    let (w, h) = encoded_size(w0, h0);
    for (i, f) in frames.iter().enumerate() {
        if (f.width, f.height) != (w0, h0) || f.data.len() != f.width * f.height * 3 {
            bail!("video frame {i} is {}x{} with {} bytes; frame 0 is {w0}x{h0} (RGB, 3 bytes a pixel)", f.width, f.height, f.data.len());
        }
        let yuv = YUVBuffer::from_rgb8_source(RgbSliceU8::new(&padded_rgb(f), (w, h)));
        let stream = encoder.encode(&yuv).with_context(|| format!("encoding video frame {i}"))?.to_vec();
        let mut sample = Vec::with_capacity(stream.len() + 16);
        let mut key = false;
        for nal in nal_units(&stream) {
            match nal[0] & 0x1f {
                7 => sps = sps.or_else(|| Some(nal.to_vec())),
                8 => pps = pps.or_else(|| Some(nal.to_vec())),
                9 => {} // access unit delimiters are not carried in MP4 samples
                t => {
                    key |= t == 5;
                    sample.extend_from_slice(&(nal.len() as u32).to_be_bytes());
                    sample.extend_from_slice(nal);
                }
            }
        }
        if sample.is_empty() {
            bail!("the H.264 encoder returned no picture for video frame {i}");
        }
        samples.push((sample, key));
    }
    let sps = sps.context("the H.264 encoder wrote no sequence parameter set")?;
    let pps = pps.context("the H.264 encoder wrote no picture parameter set")?;
    Ok(H264 { sps, pps, samples })
}

/// Writes `frames` to `stem.mp4` (H.264, `FPS` frames a second); returns the path written. The directory of
/// `stem` must exist (the caller makes it below its output directory, refusing links:
/// `fsio::create_dirs_below`). The video is written to a new temp file (exclusive create) and renamed into
/// place, so a link planted at the video's name is replaced, never written through.
pub fn write_video(stem: &Path, frames: &[RgbImage]) -> Result<PathBuf> {
    if frames.is_empty() {
        bail!("no frames to write for {}", stem.display());
    }
    if frames[0].width == 0 || frames[0].height == 0 || frames[0].width > u16::MAX as usize || frames[0].height > u16::MAX as usize {
        bail!("video frames of {}x{} cannot be encoded for {}", frames[0].width, frames[0].height, stem.display());
    }
    let H264 { sps, pps, samples } = encode_h264(frames)?;
    let (w, h) = encoded_size(frames[0].width, frames[0].height);
    let out = stem.with_extension("mp4");
    let (tmp, file) = robofft_model::fsio::create_temp_beside(&out)?;
    let written = (|| -> Result<()> {
        let brands = ["isom", "iso2", "avc1", "mp41"].iter().map(|b| b.parse()).collect::<Result<Vec<mp4::FourCC>, _>>()?;
        let config = mp4::Mp4Config { major_brand: "isom".parse()?, minor_version: 512, compatible_brands: brands, timescale: TIMESCALE };
        let mut mux = mp4::Mp4Writer::write_start(std::io::BufWriter::new(file), &config)?;
        let avc = mp4::AvcConfig { width: w as u16, height: h as u16, seq_param_set: sps, pic_param_set: pps };
        mux.add_track(&mp4::TrackConfig {
            track_type: mp4::TrackType::Video,
            timescale: TIMESCALE,
            language: "und".into(),
            media_conf: mp4::MediaConfig::AvcConfig(avc),
        })?;
        let tick = TIMESCALE / FPS;
        for (i, (bytes, key)) in samples.into_iter().enumerate() {
            let sample = mp4::Mp4Sample { start_time: i as u64 * tick as u64, duration: tick, rendering_offset: 0, is_sync: key, bytes: bytes.into() };
            mux.write_sample(1, &sample)?;
        }
        mux.write_end()?;
        use std::io::Write;
        let mut file = mux.into_writer().into_inner().map_err(|e| e.into_error())?;
        file.flush()?;
        file.sync_all()?;
        Ok(())
    })();
    if let Err(e) = written {
        let _ = std::fs::remove_file(&tmp);
        return Err(e.context(format!("writing the video {}", out.display())));
    }
    std::fs::rename(&tmp, &out).with_context(|| format!("moving the video into {}", out.display()))?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn annex_b_splits_on_three_and_four_byte_start_codes() {
        let s = [0, 0, 0, 1, 0x67, 1, 2, 0, 0, 1, 0x68, 3, 0, 0, 0, 1, 0x65, 4, 5, 0];
        let n = nal_units(&s);
        assert_eq!(n, vec![&[0x67, 1, 2][..], &[0x68, 3][..], &[0x65, 4, 5, 0][..]]);
    }

    #[test]
    fn small_and_odd_frames_are_padded_by_repeating_the_edge() {
        assert_eq!(encoded_size(64, 48), (64, 48));
        assert_eq!(encoded_size(63, 47), (64, 48));
        assert_eq!(encoded_size(4, 33), (16, 34));
        let f = RgbImage { width: 3, height: 1, data: (0..9).collect() };
        let d = padded_rgb(&f);
        assert_eq!(d.len(), 16 * 16 * 3);
        let mut row = (0..9).collect::<Vec<u8>>();
        (3..16).for_each(|_| row.extend_from_slice(&[6, 7, 8]));
        assert!(d.chunks(48).all(|r| r == row.as_slice()));
    }
}
