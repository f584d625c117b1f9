//! The benchmark tier's distributional value net: the paper's value model
//! (SigLIP → projector → Gemma3-270M → last token → MLP head over 201 return
//! bins) at small size.
//!
//! * **Inputs:** the same conditioning the policy sees. The image part is
//!   either
//!   - **its own vision tower** ([`ValueConfig::vision`] set, as the paper's
//!     value net has its own SigLIP): raw images `(B, cameras, 3, H, W)` in
//!     [-1, 1] go through a [`Vit`] (parameters `vision.*`, the same names
//!     as the policy's tower, so a policy's tower can initialise it) camera
//!     by camera, and the tower trains with the rest; or
//!   - the *frozen* vision tower's output of another model, cached: patch
//!     tokens `(B, cameras·patches, vision width)` (e.g. from
//!     [`crate::mini_pi05::MiniPi05::image_tokens`]), or pooled features
//!     `(B, vision width)` read as one token. These are detached: no
//!     gradient reaches the tower that made them.
//!
//!   A batch of the other kind is refused with an error that says which
//!   the net reads.
//! * **Trunk:** a linear `projector` maps image tokens to the trunk width;
//!   the prompt's word tokens (own `embed_tokens`, scaled by √width, as
//!   Gemma) and one state token (`state_proj`) follow; learned positions are
//!   added and pre-norm [`Block`]s attend over the sequence (padding keys
//!   masked), then a final LayerNorm. The paper's Gemma trunk is causal; this
//!   one is bidirectional like the policy's prefix — the last token sees the
//!   whole sequence either way.
//! * **Head, loss and prediction:** the last token's (the state token's)
//!   hidden state feeds the shared [`BinHead`] (`Linear–GELU–Linear` →
//!   `num_bins` logits; cross-entropy against soft targets; the expected
//!   bin centre), through [`ValueModel`].
//!
//! Parameter names (under the builder's prefix): `vision.*` (own tower
//! only; [`Vit`]'s names), `projector.{weight,bias}`,
//! `trunk.embed_tokens.weight`, `trunk.state_proj.*`,
//! `trunk.position_embedding.weight`, `trunk.layers.N.*` (the [`Block`]
//! names), `trunk.norm.*`, `head.fc1.*`, `head.fc2.*`.

use candle_core::{DType, Device, Module, Result, Tensor, bail};
use candle_nn::{Embedding, Init, VarBuilder, VarMap};
use serde::{Deserialize, Serialize};

use crate::mini_pi05::PolicyConfig;
use crate::nn::{Block, LayerNorm, Linear, key_mask, sequence_validity};
use crate::obs::ObsBatch;
use crate::traits::ValueModel;
use crate::value_head::BinHead;
use crate::vit::{Vit, VitConfig};

/// Sizes of the value net.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ValueConfig {
    /// The net's own vision tower; `None` reads cached tokens of a frozen
    /// tower instead. With a tower, `image_dim` must be its hidden size and
    /// `image_tokens` `cameras ·` its patch count ([`ValueConfig::with_tower`]
    /// sets both).
    pub vision: Option<VitConfig>,
    /// Cameras per observation (the images the own tower embeds; with cached
    /// tokens it only documents where they came from).
    pub cameras: usize,
    /// Width of the image tokens (the tower's hidden size).
    pub image_dim: usize,
    /// Image tokens per observation (`cameras · patches`; 1 for pooled
    /// features).
    pub image_tokens: usize,
    /// Trunk width.
    pub width: usize,
    /// Trunk blocks.
    pub layers: usize,
    /// Attention heads (`width` must be a multiple).
    pub heads: usize,
    /// Trunk MLP width.
    pub mlp: usize,
    /// Hidden width of the head's `Linear–GELU–Linear`.
    pub head_hidden: usize,
    /// Word vocabulary size.
    pub vocab_size: usize,
    /// Prompt length in tokens.
    pub max_prompt_len: usize,
    /// Proprioceptive state dimension.
    pub state_dim: usize,
    /// Return bins over [-1, 0] (the paper: 201).
    pub num_bins: usize,
    /// Norm epsilon.
    pub eps: f64,
}

impl Default for ValueConfig {
    /// Sized for CPU and for the default [`PolicyConfig`]'s inputs: 3
    /// cameras × 16 patches of width 64, width 64, 2 layers, 4 heads,
    /// MLP 128, 201 bins.
    fn default() -> Self {
        Self {
            vision: None,
            cameras: 3,
            image_dim: 64,
            image_tokens: 48,
            width: 64,
            layers: 2,
            heads: 4,
            mlp: 128,
            head_hidden: 64,
            vocab_size: 64,
            max_prompt_len: 16,
            state_dim: 8,
            num_bins: distal_core::bins::DEFAULT_N_BINS,
            eps: 1e-6,
        }
    }
}

impl ValueConfig {
    /// The default trunk, with the input sizes (image tokens, vocabulary,
    /// prompt length, state) of a policy whose frozen tower feeds it.
    pub fn for_policy(policy: &PolicyConfig) -> Self {
        Self {
            cameras: policy.cameras,
            image_dim: policy.vision_width(),
            image_tokens: policy.cameras * policy.tokens_per_camera(),
            vocab_size: policy.vocab_size,
            max_prompt_len: policy.max_prompt_len,
            state_dim: policy.state_dim,
            ..Self::default()
        }
    }

    /// The same net with its own vision tower `vision` over `cameras`
    /// images per observation (`image_dim` and `image_tokens` follow).
    pub fn with_tower(self, vision: VitConfig, cameras: usize) -> Self {
        Self {
            image_dim: vision.hidden_size,
            image_tokens: cameras * vision.num_patches(),
            cameras,
            vision: Some(vision),
            ..self
        }
    }

    /// Trunk sequence length: image tokens, prompt, state.
    pub fn seq_len(&self) -> usize {
        self.image_tokens + self.max_prompt_len + 1
    }

    fn check(&self) -> Result<()> {
        let positive = [
            ("image_dim", self.image_dim),
            ("image_tokens", self.image_tokens),
            ("width", self.width),
            ("layers", self.layers),
            ("heads", self.heads),
            ("mlp", self.mlp),
            ("head_hidden", self.head_hidden),
            ("vocab_size", self.vocab_size),
            ("state_dim", self.state_dim),
        ];
        if let Some((name, _)) = positive.iter().find(|(_, v)| *v == 0) {
            bail!("value config: {name} must be positive");
        }
        if !self.width.is_multiple_of(self.heads) {
            bail!(
                "value config: width {} is not a multiple of heads {}",
                self.width,
                self.heads
            );
        }
        if self.num_bins < 2 {
            bail!("value config: need at least 2 bins, got {}", self.num_bins);
        }
        if let Some(v) = &self.vision {
            if self.cameras == 0 {
                bail!("value config: cameras must be positive");
            }
            let want = (v.hidden_size, self.cameras * v.num_patches());
            if (self.image_dim, self.image_tokens) != want {
                bail!(
                    "value config: with its own tower the image tokens are {} × {} \
                     (cameras · patches × tower width), not image_tokens {} × image_dim {}",
                    want.1,
                    want.0,
                    self.image_tokens,
                    self.image_dim
                );
            }
        }
        Ok(())
    }
}

/// The value net (see the module docs).
pub struct ValueNet {
    cfg: ValueConfig,
    vision: Option<Vit>,
    projector: Linear,
    embed_tokens: Embedding,
    state_proj: Linear,
    position_embedding: Tensor,
    layers: Vec<Block>,
    norm: LayerNorm,
    head: BinHead,
}

impl ValueNet {
    /// A value net with fresh parameters in `varmap`, initialised from
    /// `seed` (see [`crate::nn::seeded_var_builder`]).
    pub fn new(varmap: &VarMap, cfg: &ValueConfig, seed: u64, device: &Device) -> Result<Self> {
        let vb = crate::nn::seeded_var_builder(varmap, seed, DType::F32, device);
        Self::from_vb(&vb, cfg)
    }

    /// A value net reading (or creating) its parameters through `vb`.
    pub fn from_vb(vb: &VarBuilder, cfg: &ValueConfig) -> Result<Self> {
        cfg.check()?;
        let w = cfg.width;
        let trunk = vb.pp("trunk");
        let embed = trunk.pp("embed_tokens").get_with_hints(
            (cfg.vocab_size, w),
            "weight",
            Init::Randn {
                mean: 0.0,
                stdev: 1.0 / (w as f64).sqrt(),
            },
        )?;
        let position_embedding = trunk.pp("position_embedding").get_with_hints(
            (cfg.seq_len(), w),
            "weight",
            Init::Randn {
                mean: 0.0,
                stdev: 0.02,
            },
        )?;
        let layers = (0..cfg.layers)
            .map(|i| {
                Block::new(
                    &trunk.pp("layers").pp(i.to_string()),
                    w,
                    cfg.heads,
                    cfg.mlp,
                    cfg.eps,
                    crate::nn::Activation::QuickGelu,
                )
            })
            .collect::<Result<Vec<_>>>()?;
        let vision = cfg
            .vision
            .as_ref()
            .map(|v| Vit::new(&vb.pp("vision"), v))
            .transpose()?;
        Ok(Self {
            vision,
            projector: Linear::new(&vb.pp("projector"), cfg.image_dim, w, true)?,
            embed_tokens: Embedding::new(embed, w),
            state_proj: Linear::new(&trunk.pp("state_proj"), cfg.state_dim, w, true)?,
            position_embedding,
            layers,
            norm: LayerNorm::new(&trunk.pp("norm"), w, cfg.eps)?,
            head: BinHead::new(&vb.pp("head"), w, cfg.head_hidden, cfg.num_bins)?,
            cfg: cfg.clone(),
        })
    }

    /// The configuration.
    pub fn config(&self) -> &ValueConfig {
        &self.cfg
    }

    /// Whether the net has its own vision tower (and so reads raw images).
    pub fn has_tower(&self) -> bool {
        self.vision.is_some()
    }

    /// The own tower's patch tokens of every camera: images `(B, cameras,
    /// 3, H, W)` → `(B, cameras·patches, tower width)`, with gradients.
    fn tower_tokens(&self, tower: &Vit, images: &Tensor) -> Result<Tensor> {
        let (b, c, ch, h, w) = match images.dims() {
            &[b, c, ch, h, w] => (b, c, ch, h, w),
            dims => bail!("images must be (B, cameras, 3, H, W), got {dims:?}"),
        };
        if c != self.cfg.cameras {
            bail!(
                "the value net's tower expects {} cameras per observation, got {c}",
                self.cfg.cameras
            );
        }
        let tokens = tower.forward(&images.to_dtype(DType::F32)?.reshape((b * c, ch, h, w))?)?;
        let (_, p, d) = tokens.dims3()?;
        tokens.reshape((b, c * p, d))
    }

    /// Checks an observation batch against the config; returns its image
    /// tokens as `(B, image_tokens, image_dim)` and the batch size.
    fn inputs(&self, obs: &ObsBatch) -> Result<(Tensor, usize)> {
        let cfg = &self.cfg;
        let own;
        let img = match (&self.vision, &obs.image_tokens, &obs.images) {
            (Some(tower), _, Some(images)) => {
                own = self.tower_tokens(tower, images)?;
                &own
            }
            (Some(_), _, None) => bail!(
                "this value net has its own vision tower and reads raw images; \
                 fill `images` instead of cached `image_tokens`"
            ),
            (None, Some(t), _) => t,
            (None, None, Some(_)) => bail!(
                "the value net reads cached image tokens of the frozen vision tower; \
                 fill `image_tokens` (e.g. with MiniPi05::image_tokens) instead of raw images"
            ),
            (None, None, None) => bail!("an observation batch needs image tokens"),
        };
        let img = match img.rank() {
            2 => img.unsqueeze(1)?,
            3 => img.clone(),
            r => bail!(
                "image tokens must be (B, tokens, dim) or pooled (B, dim), got rank {r} {:?}",
                img.dims()
            ),
        };
        let (b, n, d) = img.dims3()?;
        if b == 0 {
            bail!("empty observation batch");
        }
        if n != cfg.image_tokens || d != cfg.image_dim {
            bail!(
                "image tokens are ({n}, {d}) per observation, the value net was built for ({}, {})",
                cfg.image_tokens,
                cfg.image_dim
            );
        }
        let want2 = |what: &str, t: &Tensor, cols: usize| -> Result<()> {
            match t.dims() {
                [tb, tc] if *tb == b && *tc == cols => Ok(()),
                dims => bail!("{what} must be ({b}, {cols}), got {dims:?}"),
            }
        };
        want2("state", &obs.state, cfg.state_dim)?;
        want2("prompt tokens", &obs.tokens, cfg.max_prompt_len)?;
        want2("prompt mask", &obs.token_mask, cfg.max_prompt_len)?;
        if !obs.tokens.dtype().is_int() {
            bail!(
                "prompt tokens must be integer ids, got {:?}",
                obs.tokens.dtype()
            );
        }
        if cfg.max_prompt_len > 0 {
            let ids = obs
                .tokens
                .to_dtype(DType::I64)?
                .flatten_all()?
                .to_vec1::<i64>()?;
            if let Some(&bad) = ids
                .iter()
                .find(|&&i| i < 0 || i as u64 >= cfg.vocab_size as u64)
            {
                bail!(
                    "prompt token id {bad} is outside the vocabulary of {}",
                    cfg.vocab_size
                );
            }
        }
        if self.vision.is_some() {
            // The own tower trains with the net.
            return Ok((img.clone(), b));
        }
        // A cached tower's tokens: no gradient flows back into whatever made them.
        Ok((img.to_dtype(DType::F32)?.detach(), b))
    }

    /// The final-norm hidden state of the last (state) token, `(B, width)`.
    pub fn last_hidden(&self, obs: &ObsBatch) -> Result<Tensor> {
        let (img, b) = self.inputs(obs)?;
        let dev = img.device().clone();
        let img = self.projector.forward(&img)?;
        let n_img = img.dim(1)?;
        let mut parts = vec![img];
        if self.cfg.max_prompt_len > 0 {
            parts.push((self.embed_tokens.forward(&obs.tokens)? * (self.cfg.width as f64).sqrt())?);
        }
        parts.push(
            self.state_proj
                .forward(&obs.state.to_dtype(DType::F32)?)?
                .unsqueeze(1)?,
        );
        let x = Tensor::cat(&parts, 1)?;
        let mut x = x.broadcast_add(&self.position_embedding.unsqueeze(0)?)?;
        let valid = sequence_validity(b, n_img, &obs.token_mask, &dev)?;
        let mask = key_mask(&valid)?;
        for block in &self.layers {
            x = block.forward(&x, Some(&mask))?;
        }
        let t = x.dim(1)?;
        self.norm.forward(&x.narrow(1, t - 1, 1)?.squeeze(1)?)
    }
}

impl ValueModel for ValueNet {
    fn last_hidden(&self, obs: &ObsBatch) -> Result<Tensor> {
        ValueNet::last_hidden(self, obs)
    }

    fn head(&self) -> &BinHead {
        &self.head
    }
}
