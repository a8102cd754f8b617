//! Camera images as openpi feeds them to π0: u8 HWC → resize-with-pad (PIL bilinear, zero padding) →
//! f32 CHW in [−1, 1] (`x/255·2 − 1`).

use crate::error::{Error, Result};

/// An 8-bit RGB image, row-major HWC.
#[derive(Debug, Clone, PartialEq)]
pub struct RgbImage {
    pub height: usize,
    pub width: usize,
    pub data: Vec<u8>,
}

impl RgbImage {
    pub fn new(height: usize, width: usize, data: Vec<u8>) -> Result<Self> {
        if data.len() != height * width * 3 {
            return Err(Error::Input(format!("image buffer has {} bytes, expected {height}×{width}×3", data.len())));
        }
        Ok(Self { height, width, data })
    }

    /// `img[::-1, ::-1]`: LIBERO renders upside down relative to what π0 was trained on.
    pub fn rotate_180(&self) -> Self {
        let mut data = Vec::with_capacity(self.data.len());
        for px in self.data.chunks_exact(3).rev() {
            data.extend_from_slice(px);
        }
        Self { height: self.height, width: self.width, data }
    }
}

/// Separable resampling weights of PIL's bilinear (triangle) filter, whose support widens with the
/// downscale factor (PIL antialiases when shrinking). Returns, per output pixel, (first input index, weights).
fn filter_weights(in_size: usize, out_size: usize) -> Vec<(usize, Vec<f64>)> {
    let scale = in_size as f64 / out_size as f64;
    let filter_scale = scale.max(1.0);
    let support = filter_scale; // triangle support 1.0 × scale
    (0..out_size)
        .map(|i| {
            let center = (i as f64 + 0.5) * scale;
            let lo = ((center - support + 0.5).floor().max(0.0)) as usize;
            let hi = ((center + support + 0.5).floor() as usize).min(in_size);
            let mut w: Vec<f64> = (lo..hi)
                .map(|j| {
                    let x = (j as f64 - center + 0.5) / filter_scale;
                    (1.0 - x.abs()).max(0.0)
                })
                .collect();
            let total: f64 = w.iter().sum();
            if total > 0.0 {
                w.iter_mut().for_each(|x| *x /= total);
            }
            (lo, w)
        })
        .collect()
}

/// Bilinear resize with PIL's filter; each pass rounds to u8 as PIL does for 8-bit images.
pub fn resize_bilinear(img: &RgbImage, out_h: usize, out_w: usize) -> RgbImage {
    if img.height == out_h && img.width == out_w {
        return img.clone();
    }
    let wx = filter_weights(img.width, out_w);
    let mut horiz = vec![0u8; img.height * out_w * 3];
    for y in 0..img.height {
        for (x, (lo, w)) in wx.iter().enumerate() {
            for c in 0..3 {
                let s: f64 = w.iter().enumerate().map(|(k, wk)| wk * img.data[(y * img.width + lo + k) * 3 + c] as f64).sum();
                horiz[(y * out_w + x) * 3 + c] = s.round().clamp(0.0, 255.0) as u8;
            }
        }
    }
    let wy = filter_weights(img.height, out_h);
    let mut out = vec![0u8; out_h * out_w * 3];
    for (y, (lo, w)) in wy.iter().enumerate() {
        for x in 0..out_w {
            for c in 0..3 {
                let s: f64 = w.iter().enumerate().map(|(k, wk)| wk * horiz[((lo + k) * out_w + x) * 3 + c] as f64).sum();
                out[(y * out_w + x) * 3 + c] = s.round().clamp(0.0, 255.0) as u8;
            }
        }
    }
    RgbImage { height: out_h, width: out_w, data: out }
}

/// openpi `image_tools.resize_with_pad`: keep the aspect ratio, resize so the image fits, pad with zeros
/// (black) evenly on both sides.
pub fn resize_with_pad(img: &RgbImage, height: usize, width: usize) -> RgbImage {
    if img.height == height && img.width == width {
        return img.clone();
    }
    let ratio = (img.width as f64 / width as f64).max(img.height as f64 / height as f64);
    let rh = ((img.height as f64 / ratio) as usize).clamp(1, height);
    let rw = ((img.width as f64 / ratio) as usize).clamp(1, width);
    let resized = resize_bilinear(img, rh, rw);
    let (top, left) = ((height - rh) / 2, (width - rw) / 2);
    let mut data = vec![0u8; height * width * 3];
    for y in 0..rh {
        let src = &resized.data[y * rw * 3..(y + 1) * rw * 3];
        let dst = ((top + y) * width + left) * 3;
        data[dst..dst + rw * 3].copy_from_slice(src);
    }
    RgbImage { height, width, data }
}

/// u8 HWC → f32 CHW in [−1, 1], at the model's resolution.
pub fn to_model_input(img: &RgbImage, size: usize) -> Vec<f32> {
    let img = resize_with_pad(img, size, size);
    let plane = size * size;
    let mut out = vec![0f32; 3 * plane];
    for (i, px) in img.data.chunks_exact(3).enumerate() {
        for c in 0..3 {
            out[c * plane + i] = px[c] as f32 / 255.0 * 2.0 - 1.0;
        }
    }
    out
}
