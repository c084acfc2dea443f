//! Validation at the edge: every decoded request is checked here before it is queued, and
//! before anything whose size grows with its content is allocated (the instruction's bytes are
//! bounded before it is tokenized; the tokenized prompt is checked against the model's
//! positions before any worker builds it).

use axum::http::StatusCode;
use wasd_adapters::{PromptLimit, ProprioSpec};

use crate::codec::ActRequest;
use crate::config::ServerConfig;

/// What the edge knows about the model.
#[derive(Debug, Default)]
pub struct EdgeChecks {
    /// (model name, its `proprio`) for a target that takes a robot state.
    pub proprio: Option<(String, ProprioSpec)>,
    /// The target's tokenizer and positions, to refuse instructions that do not fit.
    pub prompt: Option<PromptLimit>,
    /// The model's input image (height, width): the default image floor is a quarter of it.
    pub input_side: Option<(usize, usize)>,
}

/// A refused request: (error kind for `/metrics`, status, message).
pub type Refusal = (&'static str, StatusCode, String);

impl EdgeChecks {
    /// The image floor in force: `min_image_side`, or a quarter of the model's input side.
    pub fn min_side(&self, settings: &ServerConfig) -> usize {
        if settings.min_image_side > 0 {
            return settings.min_image_side;
        }
        self.input_side.map_or(1, |(h, w)| (h.min(w) / 4).max(1))
    }

    /// Checks the instruction, the image and the robot state of `req`, in that order.
    pub fn check(&self, settings: &ServerConfig, req: &ActRequest) -> Result<(), Refusal> {
        self.check_instruction(settings, &req.instruction)?;
        self.check_image(settings, req.height, req.width)?;
        if let Some((model, p)) = &self.proprio {
            if let Err(e) = p.check(model, &req.proprio) {
                return Err((
                    "bad_proprio",
                    StatusCode::BAD_REQUEST,
                    format!(
                        "{e} (send \"proprio\": [{} numbers] with the request)",
                        p.dim
                    ),
                ));
            }
        }
        Ok(())
    }

    /// Empty or whitespace: 400. Over `max_instruction_bytes` (before tokenizing) or longer
    /// than the model's positions allow: 413, with the limit.
    pub fn check_instruction(
        &self,
        settings: &ServerConfig,
        instruction: &str,
    ) -> Result<(), Refusal> {
        if instruction.trim().is_empty() {
            return Err((
                "empty_instruction",
                StatusCode::BAD_REQUEST,
                "`instruction` is empty: send the task in words (e.g. \"pick up the black bowl \
                 and place it on the plate\")"
                    .into(),
            ));
        }
        let too_long = |msg: String| ("instruction_too_long", StatusCode::PAYLOAD_TOO_LARGE, msg);
        let max = settings.max_instruction_bytes;
        if instruction.len() > max {
            return Err(too_long(format!(
                "instruction of {} bytes exceeds the server's limit of {max} bytes \
                 (max_instruction_bytes)",
                instruction.len()
            )));
        }
        if let Some(limit) = &self.prompt {
            match limit.check(instruction) {
                Ok(_) => {}
                Err(wasd_adapters::AdapterError::Instruction(e)) => {
                    return Err(too_long(e.to_string()))
                }
                Err(e) => {
                    return Err((
                        "bad_request",
                        StatusCode::BAD_REQUEST,
                        format!("the instruction cannot be tokenized: {e}"),
                    ))
                }
            }
        }
        Ok(())
    }

    /// Smaller than the floor or more elongated than `max_aspect_ratio`: 400.
    pub fn check_image(
        &self,
        settings: &ServerConfig,
        height: usize,
        width: usize,
    ) -> Result<(), Refusal> {
        let floor = self.min_side(settings);
        let model = self
            .input_side
            .map(|(h, w)| format!("; the model's input is {h}x{w}"))
            .unwrap_or_default();
        if height.min(width) < floor {
            return Err((
                "bad_image",
                StatusCode::BAD_REQUEST,
                format!(
                    "image of {height}x{width} is smaller than {floor} pixels on a side \
                     (min_image_side{model})"
                ),
            ));
        }
        let ratio = height.max(width) as f64 / height.min(width).max(1) as f64;
        if ratio > settings.max_aspect_ratio {
            return Err((
                "bad_image",
                StatusCode::BAD_REQUEST,
                format!(
                    "image of {height}x{width} has an aspect ratio of {ratio:.1}:1, above the \
                     {}:1 allowed (max_aspect_ratio{model})",
                    settings.max_aspect_ratio
                ),
            ));
        }
        Ok(())
    }
}
