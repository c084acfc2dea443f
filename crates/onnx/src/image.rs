//! Image preprocessing: HWC `u8` RGB → normalized NCHW `f32`.

/// A borrowed HWC `u8` image.
#[derive(Debug, Clone, Copy)]
pub struct ImageRef<'a> {
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
    /// Channels.
    pub channels: usize,
    /// `height * width * channels` bytes.
    pub data: &'a [u8],
}

use crate::manifest::ImageSpec;
use crate::OnnxError;

/// Resizes (bilinear, half-pixel centres, when the size differs from the model's), rescales and
/// normalizes an image into `out` as `[3, H, W]`. Images that are not 3-channel, or empty, are
/// errors.
pub fn preprocess(
    img: &ImageRef<'_>,
    spec: &ImageSpec,
    out: &mut Vec<f32>,
) -> Result<(), OnnxError> {
    if img.channels != 3 || spec.channels != 3 {
        return Err(OnnxError::Image(format!(
            "expected an RGB image with 3 channels, got {} (model expects {})",
            img.channels, spec.channels
        )));
    }
    if img.height == 0 || img.width == 0 {
        return Err(OnnxError::Image(format!(
            "image is {}x{}; it must be non-empty",
            img.height, img.width
        )));
    }
    if img.data.len() != img.height * img.width * 3 {
        return Err(OnnxError::Image(format!(
            "image buffer has {} bytes, {}x{}x3 needs {}",
            img.data.len(),
            img.height,
            img.width,
            img.height * img.width * 3
        )));
    }
    if spec.mean.len() != 3 || spec.std.len() != 3 || spec.std.contains(&0.0) {
        return Err(OnnxError::Image(
            "manifest image mean/std must have 3 non-zero entries".into(),
        ));
    }
    let (h, w) = (spec.height, spec.width);
    out.clear();
    out.resize(3 * h * w, 0.0);
    let same = img.height == h && img.width == w;
    let sy = img.height as f32 / h as f32;
    let sx = img.width as f32 / w as f32;
    for y in 0..h {
        for x in 0..w {
            let px = |c: usize| -> f32 {
                if same {
                    return img.data[(y * w + x) * 3 + c] as f32;
                }
                let fy = ((y as f32 + 0.5) * sy - 0.5).max(0.0);
                let fx = ((x as f32 + 0.5) * sx - 0.5).max(0.0);
                let y0 = (fy as usize).min(img.height - 1);
                let x0 = (fx as usize).min(img.width - 1);
                let y1 = (y0 + 1).min(img.height - 1);
                let x1 = (x0 + 1).min(img.width - 1);
                let (ly, lx) = (fy - y0 as f32, fx - x0 as f32);
                let at = |yy: usize, xx: usize| img.data[(yy * img.width + xx) * 3 + c] as f32;
                let top = at(y0, x0) * (1.0 - lx) + at(y0, x1) * lx;
                let bot = at(y1, x0) * (1.0 - lx) + at(y1, x1) * lx;
                top * (1.0 - ly) + bot * ly
            };
            for c in 0..3 {
                let v = px(c) * spec.rescale;
                out[c * h * w + y * w + x] = (v - spec.mean[c]) / spec.std[c];
            }
        }
    }
    Ok(())
}
