//! The CLIP tokenizer over the `tokenizers` crate: `tokenizer.json` (OpenAI's BPE), 77 ids per
//! text, `[BOS] bpe… [EOS]`, padded with the pad id (49407, as transformers pads), truncated
//! keeping EOS in the last position (as both transformers and open_clip do).

use std::path::{Path, PathBuf};

use super::LoadError;

pub const CONTEXT_LENGTH: usize = 77;

#[derive(Debug, Clone)]
pub struct ClipTokenizer {
    inner: tokenizers::Tokenizer,
    pub bos_id: u32,
    pub eos_id: u32,
    pub pad_id: u32,
    pub context_length: usize,
    pub path: PathBuf,
}

impl ClipTokenizer {
    /// Load `tokenizer.json` from a file or a directory (a checkpoint or a tokenizer folder).
    pub fn load(path: &Path) -> Result<Self, LoadError> {
        let file = if path.is_dir() {
            path.join("tokenizer.json")
        } else {
            path.to_path_buf()
        };
        if !file.is_file() {
            return Err(LoadError::File {
                path: file,
                message:
                    "missing tokenizer.json (pass --tokenizer DIR holding the CLIP tokenizer.json)"
                        .into(),
            });
        }
        let mut inner = tokenizers::Tokenizer::from_file(&file).map_err(|e| LoadError::File {
            path: file.clone(),
            message: format!("invalid tokenizer.json: {e}"),
        })?;
        // We pad and truncate ourselves, so that EOS survives truncation.
        inner.with_padding(None);
        inner.with_truncation(None).map_err(|e| LoadError::File {
            path: file.clone(),
            message: e.to_string(),
        })?;
        let id = |tok: &str| {
            inner.token_to_id(tok).ok_or_else(|| LoadError::File {
                path: file.clone(),
                message: format!("the vocabulary has no `{tok}` token: not a CLIP tokenizer"),
            })
        };
        let bos_id = id("<|startoftext|>")?;
        let eos_id = id("<|endoftext|>")?;
        Ok(Self {
            inner,
            bos_id,
            eos_id,
            pad_id: eos_id,
            context_length: CONTEXT_LENGTH,
            path: file,
        })
    }

    /// Token ids of one text, exactly `context_length` long.
    pub fn encode(&self, text: &str) -> Result<Vec<u32>, LoadError> {
        // Encode without the post-processor and add BOS/EOS here, so the layout does not depend
        // on how the tokenizer.json was converted.
        let enc = self
            .inner
            .encode(text, false)
            .map_err(|e| LoadError::Other(format!("tokenizing {text:?}: {e}")))?;
        let body = enc.get_ids();
        let n = self.context_length;
        let mut ids = Vec::with_capacity(n);
        ids.push(self.bos_id);
        ids.extend(body.iter().take(n - 2));
        ids.push(self.eos_id);
        ids.resize(n, self.pad_id);
        Ok(ids)
    }

    pub fn encode_batch(&self, texts: &[&str]) -> Result<Vec<Vec<u32>>, LoadError> {
        texts.iter().map(|t| self.encode(t)).collect()
    }
}
