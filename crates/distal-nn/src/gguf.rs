//! Gemma3 weights from GGUF files (llama.cpp's format), through candle's
//! `candle_core::quantized::gguf_file`: the config from the metadata, every
//! tensor dequantised to `f32` under its Hugging Face `Gemma3TextModel`
//! name, and the SentencePiece vocabulary the file carries.
//!
//! llama.cpp's conversion changes two things, undone here:
//! * **Names.** `token_embd` → `embed_tokens`, `output_norm` → `norm`,
//!   `blk.N.attn_norm` → `layers.N.input_layernorm`, `post_attention_norm`
//!   → `post_attention_layernorm`, `ffn_norm` → `pre_feedforward_layernorm`,
//!   `post_ffw_norm` → `post_feedforward_layernorm`, `attn_{q,k}_norm` →
//!   `self_attn.{q,k}_norm`, `attn_{q,k,v,output}` →
//!   `self_attn.{q,k,v,o}_proj`, `ffn_{gate,up,down}` → `mlp.*_proj`.
//! * **Norm weights.** Gemma's RMSNorm scales by `1 + w`; llama.cpp stores
//!   `1 + w` (its norm multiplies by the stored weight), so 1 is subtracted
//!   from every `*_norm` tensor.
//!
//! The metadata gives the sizes (`gemma3.embedding_length`, `block_count`,
//! `feed_forward_length`, `attention.head_count[_kv]`,
//! `attention.key_length`, `attention.layer_norm_rms_epsilon`,
//! `attention.sliding_window`, `rope.freq_base`). What it does not carry
//! follows llama.cpp's Gemma3: every 6th layer global, the local rope base
//! 10 000, and `query_pre_attn_scalar = head_dim`.
//!
//! [`SpmTokenizer`] is the file's SentencePiece-BPE vocabulary
//! (`tokenizer.ggml.{tokens,scores,token_type}`) with llama.cpp's greedy
//! merge by score and byte fallback: enough to encode plain text prompts
//! (it does not split out user-defined or control tokens written in the
//! text).

use std::collections::HashMap;
use std::fs::File;
use std::io::BufReader;
use std::path::{Path, PathBuf};

use candle_core::quantized::gguf_file::{Content, Value};
use candle_core::{DType, Device, Result, Tensor};

use crate::gemma3::{Gemma3, Gemma3Config};

/// An open GGUF file: its metadata and tensor directory.
pub struct GgufFile {
    path: PathBuf,
    content: Content,
}

fn err_at(path: &Path, what: impl std::fmt::Display) -> candle_core::Error {
    candle_core::Error::Msg(format!("{}: {what}", path.display()))
}

impl GgufFile {
    /// Reads the header of `path` (the tensors stay on disk).
    pub fn open(path: &Path) -> Result<Self> {
        let f = File::open(path).map_err(|e| err_at(path, e))?;
        let content = Content::read(&mut BufReader::new(f))
            .map_err(|e| err_at(path, format!("not a readable GGUF file: {e}")))?;
        Ok(Self {
            path: path.to_path_buf(),
            content,
        })
    }

    /// The file's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// All metadata.
    pub fn metadata(&self) -> &HashMap<String, Value> {
        &self.content.metadata
    }

    /// Names of all tensors, sorted.
    pub fn tensor_names(&self) -> Vec<&str> {
        let mut n: Vec<&str> = self
            .content
            .tensor_infos
            .keys()
            .map(String::as_str)
            .collect();
        n.sort();
        n
    }

    fn meta(&self, key: &str) -> Result<&Value> {
        self.content
            .metadata
            .get(key)
            .ok_or_else(|| err_at(&self.path, format!("metadata `{key}` is missing")))
    }

    fn meta_u32(&self, key: &str) -> Result<usize> {
        let v = self.meta(key)?;
        v.to_u32()
            .map(|x| x as usize)
            .or_else(|_| v.to_u64().map(|x| x as usize))
            .map_err(|e| err_at(&self.path, format!("metadata `{key}`: {e}")))
    }

    fn meta_f32(&self, key: &str) -> Result<f64> {
        self.meta(key)?
            .to_f32()
            .map(f64::from)
            .map_err(|e| err_at(&self.path, format!("metadata `{key}`: {e}")))
    }

    /// `general.architecture`.
    pub fn architecture(&self) -> Result<&str> {
        self.meta("general.architecture")?
            .to_string()
            .map(String::as_str)
            .map_err(|e| err_at(&self.path, format!("metadata `general.architecture`: {e}")))
    }

    /// The Gemma3 config of the file (see the module docs); errors name
    /// the missing or wrong metadata key.
    pub fn gemma3_config(&self) -> Result<Gemma3Config> {
        let arch = self.architecture()?;
        if arch != "gemma3" {
            return Err(err_at(
                &self.path,
                format!("general.architecture is {arch:?}, not gemma3"),
            ));
        }
        let k = |s: &str| format!("gemma3.{s}");
        let vocab = match self.content.tensor_infos.get("token_embd.weight") {
            Some(info) => info.shape.dims()[0],
            None => return Err(err_at(&self.path, "tensor `token_embd.weight` is missing")),
        };
        let head_dim = self.meta_u32(&k("attention.key_length"))?;
        let mut cfg = Gemma3Config {
            vocab_size: vocab,
            hidden_size: self.meta_u32(&k("embedding_length"))?,
            intermediate_size: self.meta_u32(&k("feed_forward_length"))?,
            num_hidden_layers: self.meta_u32(&k("block_count"))?,
            num_attention_heads: self.meta_u32(&k("attention.head_count"))?,
            num_key_value_heads: self.meta_u32(&k("attention.head_count_kv"))?,
            head_dim,
            rms_norm_eps: self.meta_f32(&k("attention.layer_norm_rms_epsilon"))?,
            rope_theta: self.meta_f32(&k("rope.freq_base"))?,
            rope_local_base_freq: 10_000.0,
            query_pre_attn_scalar: head_dim as f64,
            sliding_window: self.meta_u32(&k("attention.sliding_window"))?,
            layer_types: None,
            sliding_window_pattern: Some(6),
            ..Gemma3Config::default()
        };
        if let Some(v) = self.content.metadata.get(&k("final_logit_softcapping")) {
            cfg.final_logit_softcapping = Some(f64::from(v.to_f32()?));
        }
        if let (Some(t), Some(f)) = (
            self.content.metadata.get(&k("rope.scaling.type")),
            self.content.metadata.get(&k("rope.scaling.factor")),
        ) {
            cfg.rope_scaling = Some(crate::gemma3::RopeScaling {
                rope_type: t.to_string()?.clone(),
                factor: f64::from(f.to_f32()?),
            });
        }
        cfg.check().map_err(|e| err_at(&self.path, e))?;
        Ok(cfg)
    }

    /// Every tensor dequantised to `f32` on `device` under its Hugging Face
    /// name, norm weights shifted back by −1 (see the module docs). A tensor
    /// with no Gemma3 counterpart is an error naming it.
    pub fn gemma3_tensors(&self, device: &Device) -> Result<HashMap<String, Tensor>> {
        let f = File::open(&self.path).map_err(|e| err_at(&self.path, e))?;
        let mut reader = BufReader::new(f);
        let mut out = HashMap::new();
        for name in self.tensor_names() {
            let (hf, is_norm) = hf_name(name).ok_or_else(|| {
                err_at(
                    &self.path,
                    format!("tensor `{name}` has no Gemma3 counterpart"),
                )
            })?;
            let q = self
                .content
                .tensor(&mut reader, name, device)
                .map_err(|e| err_at(&self.path, format!("tensor `{name}`: {e}")))?;
            let mut t = q
                .dequantize(device)
                .map_err(|e| err_at(&self.path, format!("tensor `{name}`: {e}")))?
                .to_dtype(DType::F32)?;
            if is_norm {
                t = (t - 1.0)?;
            }
            out.insert(hf, t);
        }
        Ok(out)
    }

    /// The file's SentencePiece vocabulary.
    pub fn tokenizer(&self) -> Result<SpmTokenizer> {
        let model = self.meta("tokenizer.ggml.model")?.to_string()?;
        if model != "llama" {
            return Err(err_at(
                &self.path,
                format!(
                    "tokenizer.ggml.model is {model:?}; only SentencePiece (llama) is supported"
                ),
            ));
        }
        let tokens: Vec<String> = self
            .meta("tokenizer.ggml.tokens")?
            .to_vec()?
            .iter()
            .map(|v| v.to_string().cloned())
            .collect::<Result<_>>()
            .map_err(|e| err_at(&self.path, format!("tokenizer.ggml.tokens: {e}")))?;
        let scores: Vec<f32> = self
            .meta("tokenizer.ggml.scores")?
            .to_vec()?
            .iter()
            .map(Value::to_f32)
            .collect::<Result<_>>()
            .map_err(|e| err_at(&self.path, format!("tokenizer.ggml.scores: {e}")))?;
        if scores.len() != tokens.len() {
            return Err(err_at(
                &self.path,
                format!("{} tokens but {} scores", tokens.len(), scores.len()),
            ));
        }
        let get_id = |key: &str| -> Option<u32> {
            self.content.metadata.get(key).and_then(|v| v.to_u32().ok())
        };
        let flag = |key: &str, default: bool| -> bool {
            self.content
                .metadata
                .get(key)
                .and_then(|v| v.to_bool().ok())
                .unwrap_or(default)
        };
        Ok(SpmTokenizer::new(
            tokens,
            scores,
            get_id("tokenizer.ggml.bos_token_id"),
            get_id("tokenizer.ggml.unknown_token_id"),
            flag("tokenizer.ggml.add_bos_token", true),
            flag("tokenizer.ggml.add_space_prefix", false),
        ))
    }
}

/// The `Gemma3TextModel` name of a GGUF tensor, and whether it is a norm.
fn hf_name(gguf: &str) -> Option<(String, bool)> {
    match gguf {
        "token_embd.weight" => return Some(("embed_tokens.weight".into(), false)),
        "output_norm.weight" => return Some(("norm.weight".into(), true)),
        _ => {}
    }
    let rest = gguf.strip_prefix("blk.")?;
    let (layer, part) = rest.split_once('.')?;
    layer.parse::<usize>().ok()?;
    let part = part.strip_suffix(".weight")?;
    let (hf, norm) = match part {
        "attn_norm" => ("input_layernorm", true),
        "post_attention_norm" => ("post_attention_layernorm", true),
        "ffn_norm" => ("pre_feedforward_layernorm", true),
        "post_ffw_norm" => ("post_feedforward_layernorm", true),
        "attn_q_norm" => ("self_attn.q_norm", true),
        "attn_k_norm" => ("self_attn.k_norm", true),
        "attn_q" => ("self_attn.q_proj", false),
        "attn_k" => ("self_attn.k_proj", false),
        "attn_v" => ("self_attn.v_proj", false),
        "attn_output" => ("self_attn.o_proj", false),
        "ffn_gate" => ("mlp.gate_proj", false),
        "ffn_up" => ("mlp.up_proj", false),
        "ffn_down" => ("mlp.down_proj", false),
        _ => return None,
    };
    Some((format!("layers.{layer}.{hf}.weight"), norm))
}

/// Loads a Gemma3 GGUF file into [`Gemma3`] (dequantised, `f32`, on
/// `device`) with its config and tokenizer.
pub fn load_gemma3(path: &Path, device: &Device) -> Result<(Gemma3, SpmTokenizer)> {
    let file = GgufFile::open(path)?;
    let cfg = file.gemma3_config()?;
    let tensors = file.gemma3_tensors(device)?;
    let vb = candle_nn::VarBuilder::from_tensors(tensors, DType::F32, device);
    let model = Gemma3::new(&vb, &cfg).map_err(|e| err_at(path, e))?;
    Ok((model, file.tokenizer()?))
}

/// A SentencePiece-BPE tokenizer over a vocabulary with merge scores (see
/// the module docs).
#[derive(Debug, Clone)]
pub struct SpmTokenizer {
    tokens: Vec<String>,
    scores: Vec<f32>,
    index: HashMap<String, u32>,
    bytes: Vec<Option<u32>>,
    bos: Option<u32>,
    unk: Option<u32>,
    add_bos: bool,
    add_space_prefix: bool,
}

/// SentencePiece's whitespace symbol.
const SPACE: char = '\u{2581}';

impl SpmTokenizer {
    /// A tokenizer over `tokens` with merge `scores` (higher merges first).
    pub fn new(
        tokens: Vec<String>,
        scores: Vec<f32>,
        bos: Option<u32>,
        unk: Option<u32>,
        add_bos: bool,
        add_space_prefix: bool,
    ) -> Self {
        let mut index = HashMap::with_capacity(tokens.len());
        for (i, t) in tokens.iter().enumerate() {
            index.entry(t.clone()).or_insert(i as u32);
        }
        let bytes = (0..=255u8)
            .map(|b| index.get(&format!("<0x{b:02X}>")).copied())
            .collect();
        Self {
            tokens,
            scores,
            index,
            bytes,
            bos,
            unk,
            add_bos,
            add_space_prefix,
        }
    }

    /// Vocabulary size.
    pub fn vocab_size(&self) -> usize {
        self.tokens.len()
    }

    /// The id of an exact piece (e.g. `"▁Paris"`).
    pub fn token_id(&self, piece: &str) -> Option<u32> {
        self.index.get(piece).copied()
    }

    /// The piece of `id` (e.g. `"▁Paris"`).
    pub fn piece(&self, id: u32) -> Option<&str> {
        self.tokens.get(id as usize).map(String::as_str)
    }

    /// Ids of `text`: BOS (when the file asks for it), then the greedy
    /// highest-score merges of its characters (spaces as `▁`), characters
    /// outside the vocabulary as their UTF-8 byte tokens.
    pub fn encode(&self, text: &str) -> Vec<u32> {
        let mut s = String::new();
        if self.add_space_prefix {
            s.push(SPACE);
        }
        s.extend(text.chars().map(|c| if c == ' ' { SPACE } else { c }));
        let mut syms: Vec<String> = s.chars().map(String::from).collect();
        loop {
            let mut best: Option<(usize, f32)> = None;
            for i in 0..syms.len().saturating_sub(1) {
                let merged = format!("{}{}", syms[i], syms[i + 1]);
                if let Some(&id) = self.index.get(&merged) {
                    let score = self.scores[id as usize];
                    if best.is_none_or(|(_, s)| score > s) {
                        best = Some((i, score));
                    }
                }
            }
            let Some((i, _)) = best else { break };
            let right = syms.remove(i + 1);
            syms[i].push_str(&right);
        }
        let mut ids = Vec::with_capacity(syms.len() + 1);
        if self.add_bos
            && let Some(b) = self.bos
        {
            ids.push(b);
        }
        for sym in syms {
            match self.index.get(&sym) {
                Some(&id) => ids.push(id),
                None => {
                    for b in sym.bytes() {
                        match (self.bytes[b as usize], self.unk) {
                            (Some(id), _) | (None, Some(id)) => ids.push(id),
                            (None, None) => {}
                        }
                    }
                }
            }
        }
        ids
    }

    /// The text of `ids` (`▁` as spaces, byte tokens as bytes).
    pub fn decode(&self, ids: &[u32]) -> String {
        let mut bytes = Vec::new();
        for &id in ids {
            let Some(p) = self.piece(id) else { continue };
            if let Some(hex) = p.strip_prefix("<0x").and_then(|h| h.strip_suffix('>'))
                && let Ok(b) = u8::from_str_radix(hex, 16)
            {
                bytes.push(b);
                continue;
            }
            bytes.extend(p.replace(SPACE, " ").into_bytes());
        }
        String::from_utf8_lossy(&bytes).into_owned()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gguf_names_map_to_transformers_names() {
        assert_eq!(
            hf_name("blk.3.ffn_norm.weight"),
            Some(("layers.3.pre_feedforward_layernorm.weight".into(), true))
        );
        assert_eq!(
            hf_name("blk.17.attn_output.weight"),
            Some(("layers.17.self_attn.o_proj.weight".into(), false))
        );
        assert_eq!(
            hf_name("output_norm.weight"),
            Some(("norm.weight".into(), true))
        );
        assert_eq!(hf_name("blk.x.attn_q.weight"), None);
        assert_eq!(hf_name("output.weight"), None);
    }

    #[test]
    fn spm_merges_by_score_and_falls_back_to_bytes() {
        let vocab = [
            "<pad>", "<bos>", "a", "b", "▁", "ab", "▁ab", "bb", "<0xC3>", "<0xA9>",
        ];
        // "ab" (score 3) merges before "bb" (score 1); "▁ab" then merges.
        let scores = [0.0, 0.0, 0.0, 0.0, 0.0, 3.0, 2.0, 1.0, 0.0, 0.0];
        let tok = SpmTokenizer::new(
            vocab.iter().map(|s| s.to_string()).collect(),
            scores.to_vec(),
            Some(1),
            None,
            true,
            false,
        );
        let ids = tok.encode("abb ab é");
        // bos, "ab", "b", "▁ab", "▁", é as two bytes.
        assert_eq!(ids, vec![1, 5, 3, 6, 4, 8, 9]);
        assert_eq!(tok.decode(&ids[1..]), "abb ab é");
    }
}
