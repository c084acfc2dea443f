//! # wasd-wab
//!
//! World-Aware Bias (WAB) pieces that do not need a model runtime:
//!
//! * [`spatial_align`]: bilinear resampling of a latent-grid feature map `[H_z, W_z, C]` to the
//!   VLA patch grid `[H_p, W_p, C]`, matching PyTorch's
//!   `F.interpolate(x, size, mode="bilinear", align_corners=False)` (half-pixel centres, source
//!   coordinates clamped at 0, no antialiasing).
//! * [`OnnxWorldBias`]: the WAB through ONNX Runtime, fused (`world_bias.onnx`: pixels →
//!   `[N_v, H]`) or split (`vae_encoder.onnx` → `wab_encoder.onnx` → [`spatial_align`] here →
//!   `wab_head.onnx`), as the model directory's manifest declares.
//! * [`NoWorldBias`](wasd_spec_loop::NoWorldBias) is re-exported for configs naming `none`.

mod onnx;

pub use onnx::{OnnxWorldBias, WabForm};
pub use wasd_spec_loop::NoWorldBias;

/// Shape errors of [`spatial_align`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum AlignError {
    /// The input buffer does not match `[h, w, c]`.
    #[error("feature map has {got} values, expected {h}x{w}x{c} = {expected}")]
    Shape {
        /// Rows.
        h: usize,
        /// Columns.
        w: usize,
        /// Channels.
        c: usize,
        /// Values expected.
        expected: usize,
        /// Values given.
        got: usize,
    },
    /// A zero-sized grid.
    #[error("grids must be non-empty")]
    Empty,
}

fn source_index(dst: usize, scale: f64, in_size: usize) -> (usize, usize, f32) {
    // PyTorch area_pixel_compute_source_index with align_corners=False, then clamp at 0.
    let src = ((dst as f64 + 0.5) * scale - 0.5).max(0.0);
    let i0 = (src.floor() as usize).min(in_size - 1);
    let i1 = (i0 + 1).min(in_size - 1);
    let lambda = (src - i0 as f64) as f32;
    (i0, i1, lambda)
}

/// Bilinear resampling `[in_h, in_w, c]` → `[out_h, out_w, c]` (row-major, channels last),
/// as `F.interpolate(..., mode="bilinear", align_corners=False)` on the NCHW permutation.
pub fn spatial_align(
    input: &[f32],
    (in_h, in_w): (usize, usize),
    c: usize,
    (out_h, out_w): (usize, usize),
) -> Result<Vec<f32>, AlignError> {
    if in_h == 0 || in_w == 0 || out_h == 0 || out_w == 0 || c == 0 {
        return Err(AlignError::Empty);
    }
    let expected = in_h * in_w * c;
    if input.len() != expected {
        return Err(AlignError::Shape {
            h: in_h,
            w: in_w,
            c,
            expected,
            got: input.len(),
        });
    }
    let sh = in_h as f64 / out_h as f64;
    let sw = in_w as f64 / out_w as f64;
    let mut out = vec![0.0f32; out_h * out_w * c];
    for y in 0..out_h {
        let (y0, y1, ly) = source_index(y, sh, in_h);
        for x in 0..out_w {
            let (x0, x1, lx) = source_index(x, sw, in_w);
            let o = &mut out[(y * out_w + x) * c..(y * out_w + x + 1) * c];
            let p00 = &input[(y0 * in_w + x0) * c..][..c];
            let p01 = &input[(y0 * in_w + x1) * c..][..c];
            let p10 = &input[(y1 * in_w + x0) * c..][..c];
            let p11 = &input[(y1 * in_w + x1) * c..][..c];
            for k in 0..c {
                let top = (1.0 - lx) * p00[k] + lx * p01[k];
                let bot = (1.0 - lx) * p10[k] + lx * p11[k];
                o[k] = (1.0 - ly) * top + ly * bot;
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identity_when_sizes_match() {
        let x: Vec<f32> = (0..2 * 3 * 2).map(|i| i as f32).collect();
        assert_eq!(spatial_align(&x, (2, 3), 2, (2, 3)).unwrap(), x);
    }

    #[test]
    fn upsampling_2x2_to_4x4_matches_pytorch() {
        // torch.nn.functional.interpolate(torch.tensor([[[[0.,1.],[2.,3.]]]]), size=(4,4),
        // mode="bilinear", align_corners=False)
        let x = [0.0, 1.0, 2.0, 3.0];
        let y = spatial_align(&x, (2, 2), 1, (4, 4)).unwrap();
        #[rustfmt::skip]
        let want = [
            0.0, 0.25, 0.75, 1.0,
            0.5, 0.75, 1.25, 1.5,
            1.5, 1.75, 2.25, 2.5,
            2.0, 2.25, 2.75, 3.0,
        ];
        for (a, b) in y.iter().zip(want) {
            assert!((a - b).abs() < 1e-6, "{y:?}");
        }
    }

    #[test]
    fn shape_errors_are_reported() {
        assert!(matches!(
            spatial_align(&[0.0; 5], (2, 2), 1, (4, 4)),
            Err(AlignError::Shape { .. })
        ));
        assert_eq!(
            spatial_align(&[], (0, 2), 1, (4, 4)),
            Err(AlignError::Empty)
        );
    }
}
