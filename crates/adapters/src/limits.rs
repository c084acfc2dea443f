//! The prompt's budget: an instruction against the decoder's `max_positions`, checked before
//! anything whose size grows with the instruction (the prompt's embeddings, the `l x l`
//! prefill attention bias) is allocated, and, for absurd lengths, before tokenizing at all.
//!
//! [`OnnxTarget::prefill`](crate::OnnxTarget) runs these checks on every new instruction; a
//! server runs the same ones at its edge through [`PromptLimit`] (its own tokenizer, no model).

use std::path::Path;

use wasd_onnx::manifest::Manifest;

use crate::prompt::Prompter;
use crate::AdapterError;

/// Normalization (lower-casing, NFKC) can shrink text; a token then stands for more input bytes
/// than its vocabulary entry has. The byte pre-check allows this factor on top of the longest
/// entry, so it only refuses instructions that cannot fit whatever the tokenizer does.
const NORMALIZATION_SLACK: usize = 4;

/// Why an instruction cannot be prompted. Every variant is the caller's input (HTTP 4xx,
/// Python `ValueError`), never an internal error.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum InstructionError {
    /// Longer in bytes than any prompt the model's positions can hold (refused before
    /// tokenizing).
    #[error(
        "instruction of {bytes} bytes is too long: the model takes at most {max_positions} \
         positions, which no instruction over {max_bytes} bytes fits in"
    )]
    Bytes {
        /// The instruction's length in bytes.
        bytes: usize,
        /// The byte bound.
        max_bytes: usize,
        /// The decoder's positions.
        max_positions: usize,
    },
    /// Tokenized, the prompt does not leave room for the action.
    #[error(
        "instruction too long: its prompt takes {positions} positions ({tokens} text tokens, \
         {image} image) and the action needs {reserve} more, but the model takes at most \
         {max_positions} positions (at most {max_tokens} text tokens)"
    )]
    Tokens {
        /// Prefill positions of the prompt.
        positions: usize,
        /// Prompt tokens (BOS, template and instruction).
        tokens: usize,
        /// Image positions.
        image: usize,
        /// Positions kept free for decoding the action.
        reserve: usize,
        /// The decoder's positions.
        max_positions: usize,
        /// Most prompt tokens that fit.
        max_tokens: usize,
    },
}

/// How a prompt uses the decoder's positions (from the manifest's `prompt.layout`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PromptBudget {
    /// The decoder's positions (`decoder.max_positions`; `None`: unbounded).
    pub max_positions: Option<usize>,
    /// Positions of the image segment (0 when the layout has none).
    pub image_positions: usize,
    /// The layout has a `bos` segment (the prompt's first id).
    pub bos: bool,
    /// The layout has a `text` segment (the prompt's other ids).
    pub text: bool,
    /// [`Prompter::max_token_bytes`].
    pub max_token_bytes: usize,
}

impl PromptBudget {
    /// The budget of a target's manifest and its prompter.
    pub fn new(manifest: &Manifest, prompter: &Prompter) -> Result<Self, AdapterError> {
        let decoder = manifest.section(&manifest.decoder, "decoder")?;
        let grid = manifest.section(&manifest.patch_grid, "patch_grid")?;
        let layout = &prompter.spec().layout;
        let has = |s: &str| layout.iter().any(|x| x == s);
        Ok(PromptBudget {
            max_positions: decoder.max_positions,
            image_positions: if has("image") { grid[0] * grid[1] } else { 0 },
            bos: has("bos"),
            text: has("text"),
            max_token_bytes: prompter.max_token_bytes(),
        })
    }

    /// Prefill positions of a prompt of `ids` ids (BOS first).
    pub fn positions(&self, ids: usize) -> usize {
        let bos = usize::from(self.bos && ids > 0);
        let text = if self.text { ids.saturating_sub(1) } else { 0 };
        bos + self.image_positions + text
    }

    /// Most prompt ids that fit with `reserve` positions to spare (`None`: unbounded).
    pub fn max_ids(&self, reserve: usize) -> Option<usize> {
        let max = self.max_positions?;
        let fixed = self.image_positions + reserve;
        // positions = [bos] + image + (ids - 1): ids <= max - fixed (+ 1 without a BOS row).
        Some(if self.text {
            (max + usize::from(!self.bos)).saturating_sub(fixed)
        } else {
            usize::MAX
        })
    }

    /// The cheap check, before tokenizing: is `instruction` so long in bytes that no
    /// tokenization of it fits?
    pub fn check_bytes(&self, instruction: &str, reserve: usize) -> Result<(), InstructionError> {
        let (Some(max_positions), Some(max_ids)) = (self.max_positions, self.max_ids(reserve))
        else {
            return Ok(());
        };
        let max_bytes = max_ids
            .saturating_mul(self.max_token_bytes)
            .saturating_mul(NORMALIZATION_SLACK);
        if instruction.len() > max_bytes {
            return Err(InstructionError::Bytes {
                bytes: instruction.len(),
                max_bytes,
                max_positions,
            });
        }
        Ok(())
    }

    /// The exact check, after tokenizing: do `ids` prompt ids leave `reserve` positions?
    /// Returns the prefill positions.
    pub fn check_ids(&self, ids: usize, reserve: usize) -> Result<usize, InstructionError> {
        let positions = self.positions(ids);
        match self.max_positions {
            Some(max) if positions.saturating_add(reserve) > max => Err(InstructionError::Tokens {
                positions,
                tokens: ids,
                image: self.image_positions,
                reserve,
                max_positions: max,
                max_tokens: self.max_ids(reserve).unwrap_or(0),
            }),
            _ => Ok(positions),
        }
    }
}

/// A target's tokenizer and prompt budget without its models: checks instructions where no
/// policy is at hand (a server's request handler), with the same rules as the target.
#[derive(Debug)]
pub struct PromptLimit {
    prompter: Prompter,
    budget: PromptBudget,
    reserve: usize,
}

impl PromptLimit {
    /// Loads the tokenizer of the target directory `dir`; `reserve` positions are kept free
    /// for decoding (the codec's tokens per action).
    pub fn load(dir: &Path, reserve: usize) -> Result<Self, AdapterError> {
        let manifest = Manifest::load(dir)?;
        let prompt = manifest.section(&manifest.prompt, "prompt")?.clone();
        let prompter = Prompter::load(&manifest.require_file("tokenizer")?, prompt)?;
        let budget = PromptBudget::new(&manifest, &prompter)?;
        Ok(PromptLimit {
            prompter,
            budget,
            reserve,
        })
    }

    /// The budget.
    pub fn budget(&self) -> &PromptBudget {
        &self.budget
    }

    /// Positions kept free for decoding.
    pub fn reserve(&self) -> usize {
        self.reserve
    }

    /// Checks `instruction`: the byte bound first (no tokenizing), then its prompt's exact
    /// length. Returns the prefill positions.
    pub fn check(&self, instruction: &str) -> Result<usize, AdapterError> {
        self.budget.check_bytes(instruction, self.reserve)?;
        let ids = self.prompter.prompt_ids(instruction)?;
        Ok(self.budget.check_ids(ids.len(), self.reserve)?)
    }
}
