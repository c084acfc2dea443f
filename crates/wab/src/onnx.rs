//! The World-Aware Bias through ONNX Runtime.

use std::path::Path;

use ort::value::TensorRef;
use wasd_onnx::image::{preprocess, ImageRef};
use wasd_onnx::manifest::{ImageSpec, Manifest};
use wasd_onnx::{Model, OnnxError, RuntimeOptions};
use wasd_spec_loop::{BoxError, Observation, WorldBias};

use crate::spatial_align;

/// Which WAB graph set to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WabForm {
    /// `world_bias.onnx`: pixels → bias.
    Fused,
    /// `vae_encoder.onnx` → `wab_encoder.onnx` → SpatialAlign (Rust) → `wab_head.onnx`.
    Split,
}

enum Graphs {
    Fused(Model),
    Split {
        vae: Model,
        encoder: Model,
        head: Model,
        from: (usize, usize),
        to: (usize, usize),
    },
}

/// The WAB of a model directory.
pub struct OnnxWorldBias {
    graphs: Graphs,
    image: ImageSpec,
    hidden: usize,
    pixels: Vec<f32>,
    name: String,
}

impl std::fmt::Debug for OnnxWorldBias {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OnnxWorldBias")
            .field("name", &self.name)
            .finish()
    }
}

fn bad(e: impl std::fmt::Display) -> OnnxError {
    OnnxError::Image(e.to_string())
}

fn first_output(
    outputs: &ort::session::SessionOutputs<'_>,
    file: &Path,
    name: &str,
) -> Result<Vec<f32>, OnnxError> {
    let v = outputs.get(name).ok_or_else(|| OnnxError::MissingTensor {
        file: file.to_path_buf(),
        direction: "output",
        tensor: name.to_string(),
        available: String::new(),
    })?;
    let (_, data) = v.try_extract_tensor::<f32>().map_err(|e| OnnxError::Run {
        file: file.to_path_buf(),
        reason: e.to_string(),
    })?;
    Ok(data.to_vec())
}

impl OnnxWorldBias {
    /// Loads the WAB declared by the manifest in `dir` in the given form.
    pub fn load(dir: &Path, form: WabForm, opts: &RuntimeOptions) -> Result<Self, OnnxError> {
        let m = Manifest::load(dir)?;
        let image = m.section(&m.image, "image")?.clone();
        let load = |role: &str| -> Result<Model, OnnxError> {
            Model::load(&m.require_file(role)?, role, m.tensors_of(role), opts)
        };
        let graphs = match form {
            WabForm::Fused => Graphs::Fused(load("world_bias")?),
            WabForm::Split => {
                let wb = m.section(&m.world_bias, "world_bias")?;
                let sa = wb.spatial_align.as_ref().ok_or_else(|| {
                    m.error("world_bias.spatial_align is required for the split WAB")
                })?;
                if sa.mode != "bilinear" || sa.align_corners {
                    return Err(
                        m.error("spatial_align must be bilinear with align_corners = false")
                    );
                }
                Graphs::Split {
                    vae: load("vae_encoder")?,
                    encoder: load("wab_encoder")?,
                    head: load("wab_head")?,
                    from: (sa.from[0], sa.from[1]),
                    to: (sa.to[0], sa.to[1]),
                }
            }
        };
        Ok(OnnxWorldBias {
            graphs,
            image,
            hidden: m.hidden_size,
            pixels: Vec::new(),
            name: format!(
                "{}:{}",
                m.name,
                if form == WabForm::Fused {
                    "wab"
                } else {
                    "wab-split"
                }
            ),
        })
    }

    /// The bias `[N_v, H]` for an image.
    pub fn compute(&mut self, image: &ImageRef<'_>) -> Result<Vec<f32>, OnnxError> {
        preprocess(image, &self.image, &mut self.pixels)?;
        let (h, w) = (self.image.height, self.image.width);
        let px =
            TensorRef::from_array_view(([1usize, 3, h, w], self.pixels.as_slice())).map_err(bad)?;
        match &mut self.graphs {
            Graphs::Fused(m) => {
                let out = m.run(ort::inputs!["pixel_values" => px])?;
                let v = out
                    .get("world_bias")
                    .ok_or_else(|| bad("world_bias.onnx produced no `world_bias`"))?;
                let (_, data) = v.try_extract_tensor::<f32>().map_err(bad)?;
                Ok(data.to_vec())
            }
            Graphs::Split {
                vae,
                encoder,
                head,
                from,
                to,
            } => {
                let latent = {
                    let file = vae.path.clone();
                    let out = vae.run(ort::inputs!["pixel_values" => px])?;
                    (
                        first_output(&out, &file, "latent")?,
                        out["latent"].shape().to_vec(),
                    )
                };
                let lat_t = TensorRef::from_array_view((latent.1.clone(), latent.0.as_slice()))
                    .map_err(bad)?;
                let (tokens, c) = {
                    let file = encoder.path.clone();
                    let out = encoder.run(ort::inputs!["latent" => lat_t])?;
                    let shape = out["world_tokens"].shape().to_vec();
                    (
                        first_output(&out, &file, "world_tokens")?,
                        *shape.last().unwrap_or(&0) as usize,
                    )
                };
                let aligned = spatial_align(&tokens, *from, c, *to).map_err(bad)?;
                let n_v = to.0 * to.1;
                let al_t = TensorRef::from_array_view(([1usize, n_v, c], aligned.as_slice()))
                    .map_err(bad)?;
                let file = head.path.clone();
                let out = head.run(ort::inputs!["aligned_tokens" => al_t])?;
                first_output(&out, &file, "world_bias")
            }
        }
    }
}

impl WorldBias for OnnxWorldBias {
    fn name(&self) -> &str {
        &self.name
    }

    fn bias(
        &mut self,
        obs: &Observation<'_>,
        grid: (usize, usize),
        width: usize,
    ) -> Result<Option<Vec<f32>>, BoxError> {
        if width != self.hidden {
            return Err(format!(
                "world bias width {} but the target's patches are {width} wide",
                self.hidden
            )
            .into());
        }
        let img = ImageRef {
            height: obs.image.height,
            width: obs.image.width,
            channels: obs.image.channels,
            data: obs.image.data,
        };
        let b = self.compute(&img)?;
        if b.len() != grid.0 * grid.1 * width {
            return Err(format!(
                "world bias has {} values, the patch grid {}x{} x {width} needs {}",
                b.len(),
                grid.0,
                grid.1,
                grid.0 * grid.1 * width
            )
            .into());
        }
        Ok(Some(b))
    }
}
