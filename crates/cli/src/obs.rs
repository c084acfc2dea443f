//! Loading observations: PNG images and `observations.json` sets.
//!
//! `observations.json` (`wasd-observations/1`): `{"format", "observations": [{"image": PNG path
//! relative to the file, "instruction", "step" (default 0), "proprio" (optional: the robot state
//! for targets that declare `proprio`, a list of numbers)}]}`.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::Deserialize;

/// An owned RGB image.
pub struct Image {
    pub height: usize,
    pub width: usize,
    pub data: Vec<u8>,
}

/// Decodes an 8-bit RGB or RGBA (alpha dropped) or grayscale PNG into RGB.
pub fn load_png(path: &Path) -> Result<Image> {
    let file = std::fs::File::open(path)
        .with_context(|| format!("cannot open image {}", path.display()))?;
    let mut dec = png::Decoder::new(std::io::BufReader::new(file));
    dec.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
    let mut reader = dec
        .read_info()
        .with_context(|| format!("{} is not a readable PNG", path.display()))?;
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader
        .next_frame(&mut buf)
        .with_context(|| format!("cannot decode {}", path.display()))?;
    let (w, h) = (info.width as usize, info.height as usize);
    let data = match info.color_type {
        png::ColorType::Rgb => buf[..w * h * 3].to_vec(),
        png::ColorType::Rgba => buf[..w * h * 4]
            .chunks_exact(4)
            .flat_map(|p| [p[0], p[1], p[2]])
            .collect(),
        png::ColorType::Grayscale => buf[..w * h].iter().flat_map(|&g| [g, g, g]).collect(),
        png::ColorType::GrayscaleAlpha => buf[..w * h * 2]
            .chunks_exact(2)
            .flat_map(|p| [p[0], p[0], p[0]])
            .collect(),
        other => bail!("{}: unsupported PNG colour type {other:?}", path.display()),
    };
    Ok(Image {
        height: h,
        width: w,
        data,
    })
}

#[derive(Deserialize)]
struct ObsFile {
    format: String,
    observations: Vec<ObsEntry>,
}

#[derive(Deserialize)]
struct ObsEntry {
    image: PathBuf,
    instruction: String,
    #[serde(default)]
    step: usize,
    #[serde(default)]
    proprio: Option<Vec<f32>>,
}

/// One recorded observation.
pub struct Recorded {
    pub image: Image,
    pub instruction: String,
    pub step: usize,
    /// Robot state (empty: the recording has none for this frame).
    pub proprio: Vec<f32>,
    /// The PNG it was read from (for error messages).
    pub path: PathBuf,
}

/// Reads `dir/observations.json` (format `wasd-observations/1`) and its images.
pub fn load_set(dir: &Path) -> Result<Vec<Recorded>> {
    let path = dir.join("observations.json");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("cannot read {}", path.display()))?;
    let f: ObsFile =
        serde_json::from_str(&text).with_context(|| format!("{} is not valid", path.display()))?;
    if f.format != "wasd-observations/1" {
        bail!(
            "{}: format `{}`, expected wasd-observations/1",
            path.display(),
            f.format
        );
    }
    f.observations
        .into_iter()
        .map(|e| {
            let png = dir.join(&e.image);
            let proprio = e.proprio.unwrap_or_default();
            if let Some(v) = proprio.iter().find(|v| !v.is_finite()) {
                bail!(
                    "{}: the proprio of {} holds {v}; every value must be finite",
                    path.display(),
                    e.image.display()
                );
            }
            Ok(Recorded {
                image: load_png(&png)?,
                instruction: e.instruction,
                step: e.step,
                proprio,
                path: png,
            })
        })
        .collect()
}
