//! Prompt building with the model's own `tokenizer.json`.

use std::path::Path;

use wasd_onnx::manifest::PromptSpec;

use crate::AdapterError;

/// The tokenizer plus the prompt rules of a manifest.
pub struct Prompter {
    tokenizer: tokenizers::Tokenizer,
    spec: PromptSpec,
    path: std::path::PathBuf,
    max_token_bytes: usize,
}

impl std::fmt::Debug for Prompter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Prompter")
            .field("path", &self.path)
            .finish()
    }
}

impl Prompter {
    /// Loads `tokenizer.json`.
    pub fn load(path: &Path, spec: PromptSpec) -> Result<Prompter, AdapterError> {
        if !path.is_file() {
            return Err(wasd_onnx::OnnxError::FileMissing {
                what: "tokenizer".into(),
                path: path.to_path_buf(),
            }
            .into());
        }
        let tokenizer =
            tokenizers::Tokenizer::from_file(path).map_err(|e| AdapterError::Tokenizer {
                path: path.to_path_buf(),
                reason: e.to_string(),
            })?;
        let max_token_bytes = tokenizer
            .get_vocab(true)
            .keys()
            .map(|k| k.len())
            .max()
            .unwrap_or(1)
            .max(1);
        Ok(Prompter {
            tokenizer,
            spec,
            path: path.to_path_buf(),
            max_token_bytes,
        })
    }

    /// The prompt spec.
    pub fn spec(&self) -> &PromptSpec {
        &self.spec
    }

    /// The longest vocabulary entry in UTF-8 bytes (added tokens included): no token stands for
    /// more text than that (up to normalization), so a text of `n` bytes has at least about
    /// `n / max_token_bytes` tokens. Used to refuse absurdly long instructions before
    /// tokenizing them.
    pub fn max_token_bytes(&self) -> usize {
        self.max_token_bytes
    }

    /// Vocabulary size of the tokenizer (added tokens included).
    pub fn vocab_size(&self) -> usize {
        self.tokenizer.get_vocab_size(true)
    }

    /// Token ids of the prompt for `instruction`: BOS, the templated text (no special tokens
    /// added by the tokenizer), then `append_token_id` unless the text already ends with it.
    pub fn prompt_ids(&self, instruction: &str) -> Result<Vec<u32>, AdapterError> {
        let instr = if self.spec.lowercase {
            instruction.to_lowercase()
        } else {
            instruction.to_string()
        };
        let text = self.spec.template.replace("{instruction}", &instr);
        let enc =
            self.tokenizer
                .encode(text.as_str(), false)
                .map_err(|e| AdapterError::Tokenizer {
                    path: self.path.clone(),
                    reason: e.to_string(),
                })?;
        let mut ids = Vec::with_capacity(enc.len() + 2);
        ids.push(self.spec.bos_token_id);
        ids.extend(
            enc.get_ids()
                .iter()
                .copied()
                .skip_while(|&t| t == self.spec.bos_token_id),
        );
        if let Some(a) = self.spec.append_token_id {
            if ids.last() != Some(&a) {
                ids.push(a);
            }
        }
        Ok(ids)
    }
}
