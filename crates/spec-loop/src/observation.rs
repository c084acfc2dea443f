//! What one control query sees: the camera image, the instruction, optional robot state, and
//! patch embeddings.

/// A borrowed RGB image, row-major `[height, width, channels]` `u8`.
#[derive(Debug, Clone, Copy)]
pub struct ImageView<'a> {
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
    /// Channels per pixel (3 for RGB).
    pub channels: usize,
    /// `height * width * channels` bytes.
    pub data: &'a [u8],
}

impl<'a> ImageView<'a> {
    /// Wraps `data` as an image, checking its length.
    pub fn new(
        height: usize,
        width: usize,
        channels: usize,
        data: &'a [u8],
    ) -> Result<Self, ObservationError> {
        let expected = height
            .checked_mul(width)
            .and_then(|v| v.checked_mul(channels))
            .ok_or(ObservationError::ImageTooLarge)?;
        if data.len() != expected {
            return Err(ObservationError::ImageSize {
                height,
                width,
                channels,
                expected,
                got: data.len(),
            });
        }
        Ok(ImageView {
            height,
            width,
            channels,
            data,
        })
    }
}

/// Errors building an observation.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ObservationError {
    /// The pixel buffer does not match the declared shape.
    #[error("image buffer has {got} bytes, but {height}x{width}x{channels} needs {expected}")]
    ImageSize {
        /// Declared rows.
        height: usize,
        /// Declared columns.
        width: usize,
        /// Declared channels.
        channels: usize,
        /// Bytes the shape needs.
        expected: usize,
        /// Bytes given.
        got: usize,
    },
    /// The declared shape overflows.
    #[error("image dimensions overflow")]
    ImageTooLarge,
}

/// One control query's input.
#[derive(Debug, Clone, Copy)]
pub struct Observation<'a> {
    /// The policy camera's frame.
    pub image: ImageView<'a>,
    /// The task instruction, as the user wrote it (targets apply their own prompt template).
    pub instruction: &'a str,
    /// Control step within the episode (0 for the first query after a reset).
    pub step: usize,
    /// Robot state (proprioception) for targets that declare `proprio` in their manifest
    /// (`docs/MODEL_CONTRACT.md`; e.g. the 2 gripper finger joint positions, raw). Empty = none
    /// given; ignored by targets without proprio.
    pub proprio: &'a [f32],
}

/// Visual patch embeddings `[N_v, H]`, row-major, with their patch grid.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PatchEmbeddings {
    /// Patch grid `(rows, cols)`; `rows * cols == N_v`.
    pub grid: (usize, usize),
    /// Embedding width `H`.
    pub width: usize,
    /// `N_v * H` values.
    pub data: Vec<f32>,
}

impl PatchEmbeddings {
    /// Number of patches `N_v`.
    pub fn num_patches(&self) -> usize {
        self.grid.0 * self.grid.1
    }

    /// Adds a world bias of the same shape in place (`V_t + w_t`).
    pub fn add_bias(&mut self, bias: &[f32]) -> Result<(), String> {
        if bias.len() != self.data.len() {
            return Err(format!(
                "world bias has {} values, patch embeddings {} ({} patches x {})",
                bias.len(),
                self.data.len(),
                self.num_patches(),
                self.width
            ));
        }
        for (v, b) in self.data.iter_mut().zip(bias) {
            *v += *b;
        }
        Ok(())
    }
}
