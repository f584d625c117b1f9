//! A thin wrapper over the `tokenizers` crate: load a local Hugging Face
//! `tokenizer.json` and encode text to ids, padded or cut to a fixed
//! length with a validity mask. Model-agnostic (PaliGemma's tokenizer for
//! pi0.5, Gemma3's for the value net).

use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};

/// Tokenizer errors, naming the file.
#[derive(Debug, thiserror::Error)]
pub enum TokenizerError {
    /// The file could not be read or parsed.
    #[error("{}: cannot load the tokenizer: {msg}", path.display())]
    Load {
        /// The `tokenizer.json`.
        path: PathBuf,
        /// What went wrong.
        msg: String,
    },
    /// Encoding failed.
    #[error("{}: cannot encode {text:?}: {msg}", path.display())]
    Encode {
        /// The `tokenizer.json`.
        path: PathBuf,
        /// The text.
        text: String,
        /// What went wrong.
        msg: String,
    },
    /// Building the id tensors failed.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

/// A loaded `tokenizer.json`.
pub struct HfTokenizer {
    inner: tokenizers::Tokenizer,
    path: PathBuf,
}

impl std::fmt::Debug for HfTokenizer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("HfTokenizer")
            .field("path", &self.path)
            .field("vocab_size", &self.vocab_size())
            .finish()
    }
}

/// Ids cut or right-padded to a fixed length, with their mask.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Padded {
    /// `max_len` ids (padding with the pad id).
    pub ids: Vec<u32>,
    /// `max_len` flags: 1 for a token, 0 for padding.
    pub mask: Vec<u8>,
}

/// Cuts `ids` to `max_len` (keeping the start) or pads them on the right
/// with `pad_id`.
pub fn pad_ids(mut ids: Vec<u32>, max_len: usize, pad_id: u32) -> Padded {
    ids.truncate(max_len);
    let n = ids.len();
    let mut mask = vec![1u8; n];
    ids.resize(max_len, pad_id);
    mask.resize(max_len, 0);
    Padded { ids, mask }
}

/// Stacks padded prompts into `(B, L)` id (u32) and mask (u8) tensors.
pub fn to_tensors(rows: &[Padded], device: &Device) -> candle_core::Result<(Tensor, Tensor)> {
    let l = rows.first().map_or(0, |r| r.ids.len());
    if rows.iter().any(|r| r.ids.len() != l || r.mask.len() != l) {
        candle_core::bail!("padded prompts differ in length");
    }
    let ids: Vec<u32> = rows.iter().flat_map(|r| r.ids.iter().copied()).collect();
    let mask: Vec<u8> = rows.iter().flat_map(|r| r.mask.iter().copied()).collect();
    Ok((
        Tensor::from_vec(ids, (rows.len(), l), device)?,
        Tensor::from_vec(mask, (rows.len(), l), device)?,
    ))
}

impl HfTokenizer {
    /// Loads a `tokenizer.json`.
    pub fn from_file(path: &Path) -> Result<Self, TokenizerError> {
        if !path.is_file() {
            return Err(TokenizerError::Load {
                path: path.to_path_buf(),
                msg: "file not found".into(),
            });
        }
        let inner = tokenizers::Tokenizer::from_file(path).map_err(|e| TokenizerError::Load {
            path: path.to_path_buf(),
            msg: e.to_string(),
        })?;
        Ok(Self {
            inner,
            path: path.to_path_buf(),
        })
    }

    /// The file it was loaded from.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Vocabulary size, added tokens included.
    pub fn vocab_size(&self) -> usize {
        self.inner.get_vocab_size(true)
    }

    /// The id of a token, if in the vocabulary.
    pub fn token_to_id(&self, token: &str) -> Option<u32> {
        self.inner.token_to_id(token)
    }

    /// The padding id: the file's padding setting, else `<pad>`, else 0.
    pub fn pad_id(&self) -> u32 {
        self.inner
            .get_padding()
            .map(|p| p.pad_id)
            .or_else(|| self.token_to_id("<pad>"))
            .unwrap_or(0)
    }

    /// Ids of `text`; with `add_special_tokens` the file's post-processor
    /// adds its special tokens (Gemma: `<bos>` first).
    pub fn encode(&self, text: &str, add_special_tokens: bool) -> Result<Vec<u32>, TokenizerError> {
        self.inner
            .encode(text, add_special_tokens)
            .map(|e| e.get_ids().to_vec())
            .map_err(|e| TokenizerError::Encode {
                path: self.path.clone(),
                text: text.to_string(),
                msg: e.to_string(),
            })
    }

    /// [`Self::encode`] then cut or right-padded to `max_len` with the pad
    /// id (Hugging Face's `padding="max_length", truncation=True` for
    /// post-processors that only prepend).
    pub fn encode_padded(
        &self,
        text: &str,
        max_len: usize,
        add_special_tokens: bool,
    ) -> Result<Padded, TokenizerError> {
        Ok(pad_ids(
            self.encode(text, add_special_tokens)?,
            max_len,
            self.pad_id(),
        ))
    }
}
