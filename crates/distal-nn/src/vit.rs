//! A SigLIP-style vision transformer: patch embedding, learned position
//! embedding, pre-norm blocks (LayerNorm, GELU-tanh MLP) and a final
//! LayerNorm. Config-driven, with Hugging Face `SiglipVisionModel` parameter
//! names (`embeddings.patch_embedding`, `embeddings.position_embedding`,
//! `encoder.layers.N…`, `post_layernorm`), so the same code serves the
//! benchmark's tiny tower and, loaded from a checkpoint, So400m/14.
//!
//! Its mean-pooled final-LayerNorm output is the paper's "SigLIP features
//! (pre-LM)".

use candle_core::{D, Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::nn::{Activation, Block, LayerNorm, expand_rows};

/// Sizes of a vision tower (Hugging Face `SiglipVisionConfig` names).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct VitConfig {
    /// Input side, pixels.
    pub image_size: usize,
    /// Patch side, pixels.
    pub patch_size: usize,
    /// Input channels.
    pub num_channels: usize,
    /// Width.
    pub hidden_size: usize,
    /// Blocks.
    pub num_hidden_layers: usize,
    /// Attention heads.
    pub num_attention_heads: usize,
    /// MLP width.
    pub intermediate_size: usize,
    /// LayerNorm epsilon.
    pub layer_norm_eps: f64,
    /// MLP activation (`hidden_act`).
    pub hidden_act: Activation,
    /// Initialise a fresh (not loaded) position embedding with the fixed 2D
    /// sin-cos table of MAE instead of `N(0, 0.02²)`, so that patch position
    /// is available from the first step. It stays a learned parameter.
    pub sincos_init: bool,
}

impl Default for VitConfig {
    /// The benchmark tier: 64×64 images in 16×16 patches, width 64, 2 blocks.
    fn default() -> Self {
        Self {
            image_size: 64,
            patch_size: 16,
            num_channels: 3,
            hidden_size: 64,
            num_hidden_layers: 2,
            num_attention_heads: 4,
            intermediate_size: 128,
            layer_norm_eps: 1e-6,
            hidden_act: Activation::QuickGelu,
            sincos_init: false,
        }
    }
}

impl VitConfig {
    /// SigLIP So400m/14 at 224 px (pi0.5's vision tower).
    pub fn so400m_224() -> Self {
        Self {
            image_size: 224,
            patch_size: 14,
            num_channels: 3,
            hidden_size: 1152,
            num_hidden_layers: 27,
            num_attention_heads: 16,
            intermediate_size: 4304,
            layer_norm_eps: 1e-6,
            hidden_act: Activation::GeluTanh,
            sincos_init: false,
        }
    }

    /// Patches per image.
    pub fn num_patches(&self) -> usize {
        (self.image_size / self.patch_size).pow(2)
    }
}

/// MAE's fixed 2D sin-cos position table for a `side × side` grid, row-major
/// `(side², dim)`: the first half of the features encode the row, the second
/// the column, each as `dim/4` sines then `dim/4` cosines of frequencies
/// `1/10000^(i/(dim/4))`.
pub fn sincos_2d(side: usize, dim: usize) -> Vec<f32> {
    let q = (dim / 4).max(1);
    let mut out = vec![0f32; side * side * dim];
    for r in 0..side {
        for c in 0..side {
            let row = &mut out[(r * side + c) * dim..][..dim];
            for (half, pos) in [(0, r), (1, c)] {
                for i in 0..q {
                    let w = 1.0 / 10000f64.powf(i as f64 / q as f64);
                    let a = pos as f64 * w;
                    let base = half * 2 * q;
                    if base + i < dim {
                        row[base + i] = a.sin() as f32;
                    }
                    if base + q + i < dim {
                        row[base + q + i] = a.cos() as f32;
                    }
                }
            }
        }
    }
    out
}

/// The vision tower.
#[derive(Debug, Clone)]
pub struct Vit {
    cfg: VitConfig,
    /// Conv-shaped `(hidden, channels, p, p)` patch weights, applied as one
    /// matmul on flattened patches (identical to the stride-p convolution).
    patch_weight: Tensor,
    patch_bias: Tensor,
    position: Tensor,
    layers: Vec<Block>,
    post_layernorm: LayerNorm,
}

impl Vit {
    /// A tower under `vb` (e.g. `vision_model`).
    pub fn new(vb: &VarBuilder, cfg: &VitConfig) -> Result<Self> {
        if cfg.patch_size == 0
            || cfg.num_attention_heads == 0
            || !cfg.image_size.is_multiple_of(cfg.patch_size)
            || !cfg.hidden_size.is_multiple_of(cfg.num_attention_heads)
        {
            candle_core::bail!(
                "vision config: image_size {} must be a multiple of patch_size {}, and hidden_size {} of the heads {}",
                cfg.image_size,
                cfg.patch_size,
                cfg.hidden_size,
                cfg.num_attention_heads
            );
        }
        let emb = vb.pp("embeddings");
        let p = cfg.patch_size;
        let fan_in = cfg.num_channels * p * p;
        let bound = 1.0 / (fan_in as f64).sqrt();
        let patch_weight = emb.pp("patch_embedding").get_with_hints(
            (cfg.hidden_size, cfg.num_channels, p, p),
            "weight",
            Init::Uniform {
                lo: -bound,
                up: bound,
            },
        )?;
        let patch_bias = emb.pp("patch_embedding").get_with_hints(
            cfg.hidden_size,
            "bias",
            Init::Uniform {
                lo: -bound,
                up: bound,
            },
        )?;
        let pos_vb = emb.pp("position_embedding");
        let fresh = !pos_vb.contains_tensor("weight");
        let position = pos_vb.get_with_hints(
            (cfg.num_patches(), cfg.hidden_size),
            "weight",
            Init::Randn {
                mean: 0.0,
                stdev: 0.02,
            },
        )?;
        if fresh && cfg.sincos_init {
            let side = cfg.image_size / p;
            let table = sincos_2d(side, cfg.hidden_size);
            let t = Tensor::from_vec(table, (side * side, cfg.hidden_size), position.device())?
                .to_dtype(position.dtype())?;
            // In place: `position` shares the new variable's storage.
            position.slice_set(&t, 0, 0)?;
        }
        let enc = vb.pp("encoder").pp("layers");
        let layers = (0..cfg.num_hidden_layers)
            .map(|i| {
                Block::new(
                    &enc.pp(i.to_string()),
                    cfg.hidden_size,
                    cfg.num_attention_heads,
                    cfg.intermediate_size,
                    cfg.layer_norm_eps,
                    cfg.hidden_act,
                )
            })
            .collect::<Result<Vec<_>>>()?;
        let post_layernorm = LayerNorm::new(
            &vb.pp("post_layernorm"),
            cfg.hidden_size,
            cfg.layer_norm_eps,
        )?;
        Ok(Self {
            cfg: cfg.clone(),
            patch_weight,
            patch_bias,
            position,
            layers,
            post_layernorm,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &VitConfig {
        &self.cfg
    }

    /// Patch tokens after the final LayerNorm: images `(B, C, H, W)` in
    /// [-1, 1] → `(B, patches, hidden)`.
    pub fn forward(&self, images: &Tensor) -> Result<Tensor> {
        let (b, c, h, w) = images.dims4()?;
        let p = self.cfg.patch_size;
        if h != self.cfg.image_size || w != self.cfg.image_size || c != self.cfg.num_channels {
            candle_core::bail!(
                "vision tower expects {}×{}×{} images, got {c}×{h}×{w}",
                self.cfg.num_channels,
                self.cfg.image_size,
                self.cfg.image_size
            );
        }
        let (gh, gw) = (h / p, w / p);
        // (B, C, gh, p, gw, p) → (B, gh, gw, C, p, p) → (B·N, C·p·p).
        let patches = images
            .reshape((b, c, gh, p, gw, p))?
            .permute((0, 2, 4, 1, 3, 5))?
            .contiguous()?
            .reshape((b * gh * gw, c * p * p))?;
        // The images' dtype is the compute dtype (f32 weights under bf16
        // images compute in bf16, see `nn::Linear`).
        let dt = images.dtype();
        let wmat = self
            .patch_weight
            .to_dtype(dt)?
            .reshape((self.cfg.hidden_size, c * p * p))?;
        let x = patches
            .matmul(&wmat.t()?)?
            .broadcast_add(&self.patch_bias.to_dtype(dt)?)?
            .reshape((b, gh * gw, self.cfg.hidden_size))?;
        let pos = expand_rows(&self.position.to_dtype(dt)?, b)?;
        let mut x = (x + pos.reshape((b, gh * gw, self.cfg.hidden_size))?)?;
        for layer in &self.layers {
            x = layer.forward(&x, None)?;
        }
        self.post_layernorm.forward(&x)
    }

    /// Mean-pooled final-LayerNorm features `(B, hidden)`.
    pub fn pooled(&self, images: &Tensor) -> Result<Tensor> {
        self.forward(images)?.mean(D::Minus2)
    }
}

impl Module for Vit {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        Vit::forward(self, xs)
    }
}
