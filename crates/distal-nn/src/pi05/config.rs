//! pi0.5's configuration: read from a LeRobot `config.json`, with the model
//! sizes as parameters (the named variants, or explicit sizes for tiny test
//! models).

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::{Error, Result, format_err, io_err};
use crate::nn::Activation;
use crate::vit::VitConfig;

/// The sizes of one Gemma stream (LeRobot's / openpi's `GemmaConfig` names).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct GemmaSizes {
    /// Hidden width.
    pub width: usize,
    /// Layers.
    pub depth: usize,
    /// MLP width.
    pub mlp_dim: usize,
    /// Query heads.
    pub num_heads: usize,
    /// Key/value heads.
    pub num_kv_heads: usize,
    /// Width of one head.
    pub head_dim: usize,
}

impl GemmaSizes {
    /// A named variant: `gemma_2b` (PaliGemma's LM) or `gemma_300m` (the
    /// action expert), as in openpi's `gemma.get_config`.
    pub fn variant(name: &str) -> Option<Self> {
        match name {
            "gemma_2b" => Some(Self {
                width: 2048,
                depth: 18,
                mlp_dim: 16_384,
                num_heads: 8,
                num_kv_heads: 1,
                head_dim: 256,
            }),
            "gemma_300m" => Some(Self {
                width: 1024,
                depth: 18,
                mlp_dim: 4096,
                num_heads: 8,
                num_kv_heads: 1,
                head_dim: 256,
            }),
            _ => None,
        }
    }
}

/// Explicit sizes overriding the variants (a tiny test model, or a
/// checkpoint of another shape): the `sizes.json` beside a checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Sizes {
    /// Vocabulary rows of `embed_tokens`.
    pub vocab_size: usize,
    /// The PaliGemma LM.
    pub paligemma: GemmaSizes,
    /// The action expert.
    pub action_expert: GemmaSizes,
    /// The SigLIP tower (Hugging Face `SiglipVisionConfig` names; the image
    /// size comes from the policy config).
    pub vision: VisionSizes,
}

/// SigLIP sizes (Hugging Face names).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VisionSizes {
    /// Width.
    pub hidden_size: usize,
    /// Blocks.
    pub num_hidden_layers: usize,
    /// Heads.
    pub num_attention_heads: usize,
    /// MLP width.
    pub intermediate_size: usize,
    /// Patch side.
    pub patch_size: usize,
}

impl VisionSizes {
    /// SigLIP So400m/14.
    pub fn so400m() -> Self {
        Self {
            hidden_size: 1152,
            num_hidden_layers: 27,
            num_attention_heads: 16,
            intermediate_size: 4304,
            patch_size: 14,
        }
    }
}

/// `config.json`'s `input_features`, in file order (the rest of the file
/// is skipped).
#[derive(Deserialize)]
struct OrderedInputs {
    input_features: OrderedMap,
}

/// A JSON object as `(key, value)` pairs in file order.
struct OrderedMap(Vec<(String, serde_json::Value)>);

impl<'de> Deserialize<'de> for OrderedMap {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        struct Visit;
        impl<'de> serde::de::Visitor<'de> for Visit {
            type Value = OrderedMap;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("an object")
            }
            fn visit_map<A: serde::de::MapAccess<'de>>(
                self,
                mut map: A,
            ) -> std::result::Result<OrderedMap, A::Error> {
                let mut out: Vec<(String, serde_json::Value)> = Vec::new();
                while let Some((k, v)) = map.next_entry::<String, serde_json::Value>()? {
                    // A repeated key keeps its first place and its last
                    // value, as Python's json module does.
                    match out.iter_mut().find(|(key, _)| *key == k) {
                        Some(slot) => slot.1 = v,
                        None => out.push((k, v)),
                    }
                }
                Ok(OrderedMap(out))
            }
        }
        d.deserialize_map(Visit)
    }
}

/// pi0.5's configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Pi05Config {
    /// The SigLIP tower (its `image_size` is the input resolution).
    pub vision: VitConfig,
    /// The PaliGemma LM.
    pub paligemma: GemmaSizes,
    /// The action expert (same heads and head width as the LM: the two share
    /// attention).
    pub action_expert: GemmaSizes,
    /// Vocabulary rows.
    pub vocab_size: usize,
    /// Actions per chunk (`chunk_size`, openpi's `action_horizon`).
    pub chunk_size: usize,
    /// Padded action width the model sees (`max_action_dim`).
    pub max_action_dim: usize,
    /// Padded state width (`max_state_dim`, for the discrete-state prompt).
    pub max_state_dim: usize,
    /// The real action dimension (`output_features.action.shape[0]`).
    pub action_dim: usize,
    /// Prompt length in tokens (`tokenizer_max_length`).
    pub tokenizer_max_length: usize,
    /// Euler steps at inference (`num_inference_steps`).
    pub num_inference_steps: usize,
    /// Time-embedding periods (`min_period`, `max_period`).
    pub min_period: f64,
    /// See `min_period`.
    pub max_period: f64,
    /// Flow-time sampling: `t ~ Beta(alpha, beta)·scale + offset`.
    pub time_sampling_beta_alpha: f64,
    /// See `time_sampling_beta_alpha`.
    pub time_sampling_beta_beta: f64,
    /// See `time_sampling_beta_alpha`.
    pub time_sampling_scale: f64,
    /// See `time_sampling_beta_alpha`.
    pub time_sampling_offset: f64,
    /// The image features in input order (`observation.images.*`), one
    /// prefix slot each.
    pub image_keys: Vec<String>,
    /// Gemma's RMSNorm epsilon.
    pub rms_norm_eps: f64,
    /// RoPE base.
    pub rope_theta: f64,
    /// Freeze the vision tower and the LM, train the expert only.
    pub train_expert_only: bool,
}

impl Pi05Config {
    /// Full-size pi0.5 (So400m/14 at 224 px, Gemma 2B, Gemma 300M) with
    /// LIBERO's settings (openpi `pi05_libero`): three image slots,
    /// `chunk_size` 10, 32-dimensional actions (7 used), 200 prompt tokens.
    pub fn pi05_libero() -> Self {
        let mut vision = VitConfig::so400m_224();
        vision.hidden_act = Activation::GeluTanh;
        Self {
            vision,
            paligemma: GemmaSizes::variant("gemma_2b").expect("known variant"),
            action_expert: GemmaSizes::variant("gemma_300m").expect("known variant"),
            vocab_size: 257_152,
            chunk_size: 10,
            max_action_dim: 32,
            max_state_dim: 32,
            action_dim: 7,
            tokenizer_max_length: 200,
            num_inference_steps: 10,
            min_period: 4e-3,
            max_period: 4.0,
            time_sampling_beta_alpha: 1.5,
            time_sampling_beta_beta: 1.0,
            time_sampling_scale: 0.999,
            time_sampling_offset: 0.001,
            image_keys: ["base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"]
                .iter()
                .map(|s| format!("observation.images.{s}"))
                .collect(),
            rms_norm_eps: 1e-6,
            rope_theta: 10_000.0,
            train_expert_only: false,
        }
    }

    /// Reads a LeRobot pi0.5 `config.json` (`"type": "pi05"`). The sizes
    /// come from `paligemma_variant` / `action_expert_variant` and SigLIP
    /// So400m/14, unless `sizes` overrides them. The image slots keep the
    /// order of `input_features` in the file, as LeRobot feeds them.
    pub fn from_lerobot_json(path: &Path, sizes: Option<&Sizes>) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(io_err(path))?;
        Self::from_lerobot_str(&text, path, sizes)
    }

    /// [`Self::from_lerobot_json`] on the file's text (`path` names it in
    /// errors).
    ///
    /// The camera order is read from the text itself: `serde_json::Value`
    /// (without the crate-wide `preserve_order` feature) sorts object keys,
    /// and the slot order changes the image tokens' positions, so a parsed
    /// `Value` cannot give it.
    pub fn from_lerobot_str(text: &str, path: &Path, sizes: Option<&Sizes>) -> Result<Self> {
        let v: serde_json::Value =
            serde_json::from_str(text).map_err(|e| format_err(path, "json", e.to_string()))?;
        if !v.get("input_features").is_some_and(|f| f.is_object()) {
            return Err(format_err(path, "input_features", "expected an object"));
        }
        let ordered: OrderedInputs = serde_json::from_str(text)
            .map_err(|e| format_err(path, "input_features", e.to_string()))?;
        Self::from_parts(&v, &ordered.input_features.0, path, sizes)
    }

    /// The config from parsed JSON `v`, with `input_features` as
    /// `(name, feature)` pairs in file order.
    fn from_parts(
        v: &serde_json::Value,
        inputs: &[(String, serde_json::Value)],
        path: &Path,
        sizes: Option<&Sizes>,
    ) -> Result<Self> {
        let field = |name: &str| -> Result<&serde_json::Value> {
            v.get(name)
                .ok_or_else(|| format_err(path, name, "missing field"))
        };
        let usize_of = |name: &str| -> Result<usize> {
            field(name)?
                .as_u64()
                .map(|x| x as usize)
                .ok_or_else(|| format_err(path, name, "expected a non-negative integer"))
        };
        let f64_or = |name: &str, default: f64| -> Result<f64> {
            match v.get(name) {
                None => Ok(default),
                Some(x) => x
                    .as_f64()
                    .ok_or_else(|| format_err(path, name, "expected a number")),
            }
        };
        let str_of = |name: &str| -> Result<&str> {
            field(name)?
                .as_str()
                .ok_or_else(|| format_err(path, name, "expected a string"))
        };
        match v.get("type").and_then(|t| t.as_str()) {
            Some("pi05") => {}
            other => {
                return Err(format_err(
                    path,
                    "type",
                    format!("expected \"pi05\", found {other:?}"),
                ));
            }
        }
        let res = field("image_resolution")?
            .as_array()
            .filter(|a| a.len() == 2)
            .and_then(|a| Some((a[0].as_u64()? as usize, a[1].as_u64()? as usize)))
            .ok_or_else(|| format_err(path, "image_resolution", "expected [height, width]"))?;
        if res.0 != res.1 {
            return Err(format_err(
                path,
                "image_resolution",
                format!("PaliGemma needs square images, got {res:?}"),
            ));
        }
        let (paligemma, action_expert, vocab_size, vsizes) = match sizes {
            Some(s) => (s.paligemma, s.action_expert, s.vocab_size, s.vision.clone()),
            None => {
                let variant = |name: &str| -> Result<GemmaSizes> {
                    let s = str_of(name)?;
                    GemmaSizes::variant(s).ok_or_else(|| {
                        format_err(
                            path,
                            name,
                            format!("unknown variant {s:?} (gemma_2b or gemma_300m)"),
                        )
                    })
                };
                (
                    variant("paligemma_variant")?,
                    variant("action_expert_variant")?,
                    257_152,
                    VisionSizes::so400m(),
                )
            }
        };
        let vision = VitConfig {
            image_size: res.0,
            patch_size: vsizes.patch_size,
            num_channels: 3,
            hidden_size: vsizes.hidden_size,
            num_hidden_layers: vsizes.num_hidden_layers,
            num_attention_heads: vsizes.num_attention_heads,
            intermediate_size: vsizes.intermediate_size,
            layer_norm_eps: 1e-6,
            hidden_act: Activation::GeluTanh,
            sincos_init: false,
        };
        let mut image_keys: Vec<String> = inputs
            .iter()
            .filter(|(_, f)| f.get("type").and_then(|t| t.as_str()) == Some("VISUAL"))
            .map(|(k, _)| k.clone())
            .collect();
        // LeRobot's `validate_features` sets these keys in `input_features`
        // (a dict: a key already there keeps its place).
        for i in 0..v.get("empty_cameras").and_then(|x| x.as_u64()).unwrap_or(0) {
            let key = format!("observation.images.empty_camera_{i}");
            if !image_keys.contains(&key) {
                image_keys.push(key);
            }
        }
        if image_keys.is_empty() {
            return Err(format_err(
                path,
                "input_features",
                "no VISUAL feature: pi0.5 needs at least one camera",
            ));
        }
        let action_dim = field("output_features")?
            .get("action")
            .and_then(|a| a.get("shape"))
            .and_then(|s| s.get(0))
            .and_then(|d| d.as_u64())
            .ok_or_else(|| format_err(path, "output_features.action.shape", "missing"))?
            as usize;
        let cfg = Self {
            vision,
            paligemma,
            action_expert,
            vocab_size,
            chunk_size: usize_of("chunk_size")?,
            max_action_dim: usize_of("max_action_dim")?,
            max_state_dim: usize_of("max_state_dim")?,
            action_dim,
            tokenizer_max_length: usize_of("tokenizer_max_length")?,
            num_inference_steps: usize_of("num_inference_steps")?,
            min_period: f64_or("min_period", 4e-3)?,
            max_period: f64_or("max_period", 4.0)?,
            time_sampling_beta_alpha: f64_or("time_sampling_beta_alpha", 1.5)?,
            time_sampling_beta_beta: f64_or("time_sampling_beta_beta", 1.0)?,
            time_sampling_scale: f64_or("time_sampling_scale", 0.999)?,
            time_sampling_offset: f64_or("time_sampling_offset", 0.001)?,
            image_keys,
            rms_norm_eps: 1e-6,
            rope_theta: 10_000.0,
            train_expert_only: v
                .get("train_expert_only")
                .and_then(|x| x.as_bool())
                .unwrap_or(false),
        };
        cfg.validate().map_err(|e| match e {
            Error::Format { field, msg, .. } => format_err(path, field, msg),
            other => other,
        })?;
        Ok(cfg)
    }

    /// Checks the sizes fit together (shared attention needs equal heads and
    /// head widths in both streams, and so on).
    pub fn validate(&self) -> Result<()> {
        let bad = |field: &str, msg: String| Err(format_err("<config>", field, msg));
        let (p, e) = (&self.paligemma, &self.action_expert);
        if p.depth != e.depth {
            return bad(
                "action_expert.depth",
                format!(
                    "the expert shares attention layer by layer: depth {} vs the LM's {}",
                    e.depth, p.depth
                ),
            );
        }
        if p.num_heads != e.num_heads
            || p.num_kv_heads != e.num_kv_heads
            || p.head_dim != e.head_dim
        {
            return bad(
                "action_expert",
                format!(
                    "the expert shares attention with the LM: heads/kv heads/head_dim {}/{}/{} vs {}/{}/{}",
                    e.num_heads,
                    e.num_kv_heads,
                    e.head_dim,
                    p.num_heads,
                    p.num_kv_heads,
                    p.head_dim
                ),
            );
        }
        if p.num_kv_heads == 0 || !p.num_heads.is_multiple_of(p.num_kv_heads) || p.head_dim % 2 != 0
        {
            return bad(
                "paligemma",
                "heads must be a multiple of the kv heads and head_dim even".into(),
            );
        }
        if self.chunk_size == 0 || self.max_action_dim == 0 || self.action_dim > self.max_action_dim
        {
            return bad(
                "chunk_size",
                format!(
                    "chunk_size {} must be positive and action_dim {} at most max_action_dim {}",
                    self.chunk_size, self.action_dim, self.max_action_dim
                ),
            );
        }
        if !self.action_expert.width.is_multiple_of(2) {
            return bad(
                "action_expert.width",
                "the time embedding needs an even width".into(),
            );
        }
        Ok(())
    }

    /// Image tokens per slot.
    pub fn tokens_per_image(&self) -> usize {
        self.vision.num_patches()
    }

    /// Prefix length: image tokens of every slot plus the prompt.
    pub fn prefix_len(&self) -> usize {
        self.image_keys.len() * self.tokens_per_image() + self.tokenizer_max_length
    }
}
