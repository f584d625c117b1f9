//! The paper's value network V_φ (section IV-B): a SigLIP vision tower, a
//! linear projector to the language model's width, the Gemma3 text model
//! over `[image tokens of every camera, prompt tokens, state token]`, and a
//! `Linear–GELU–Linear` head on the last token's hidden state giving logits
//! over return bins (default 201 over [-1, 0]).
//!
//! * **Images** `(B, cameras, 3, H, W)` in [-1, 1] go through the tower
//!   ([`Vit`], Hugging Face `SiglipVisionModel` names) camera by camera; its
//!   post-LayerNorm patch tokens are projected (`projector`) and are not
//!   scaled. Cached tower outputs `(B, cameras·patches, vision width)` can
//!   be given instead (`ObsBatch::image_tokens`); they skip the tower.
//! * **Prompt** ids go through Gemma3's `embed_tokens` scaled by `√width`
//!   ([`Gemma3::embed`]); padding (mask 0) is masked out as attention keys.
//! * **State** `(B, state_dim)` becomes one token through `state_proj`.
//! * **Trunk:** the causal Gemma3 with positions `cumsum(valid) − 1`, so
//!   padding does not shift the state token's position; the final-norm
//!   hidden state of the last (state) token feeds the shared [`BinHead`]
//!   (`head.fc1` → GELU (erf, torch's `nn.GELU()`) → `head.fc2`).
//! * **Loss and prediction** (through [`ValueModel`]): cross-entropy
//!   against one-hot (the paper), two-hot or HL-Gauss targets from
//!   `distal-core` ([`crate::value_head::targets_tensor`],
//!   [`crate::value_head::cross_entropy`]); the prediction is the expected
//!   bin centre under `softmax(logits)`.
//! * **What trains** ([`Trainable`]): everything, everything but the
//!   vision tower, or the head only; optionally not the token embeddings
//!   (`freeze_embeddings`). Frozen parts are cut from the graph
//!   (`detach`), and [`VlmValueNet::freeze_prefixes`] gives the trainer's
//!   freeze list.
//!
//! Parameter names: `vision.vision_model.*` (the SigLIP tower),
//! `projector.{weight,bias}`, `lm.*` (the `Gemma3TextModel` names),
//! `state_proj.{weight,bias}`, `head.fc1.*`, `head.fc2.*`. Pretrained
//! towers load with [`assign_pretrained`] (e.g. Gemma3 from a GGUF file via
//! [`crate::gguf`] under `lm`).

use std::collections::HashMap;

use candle_core::{DType, Device, Module, Result, Tensor, bail};
use candle_nn::{VarBuilder, VarMap};
use serde::{Deserialize, Serialize};

use crate::gemma3::{Gemma3, Gemma3Config};
use crate::nn::{Linear, sequence_validity};
use crate::obs::ObsBatch;
use crate::traits::ValueModel;
use crate::value_head::BinHead;
use crate::vit::{Vit, VitConfig};

/// Which parameters train.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Trainable {
    /// Every parameter.
    #[default]
    All,
    /// All but the vision tower (`vision.*`).
    FreezeVision,
    /// The MLP head only (`head.*`).
    HeadOnly,
}

/// Sizes of the value net. The default is the paper's: SigLIP So400m/14 at
/// 224 px, Gemma3-270M, 2 cameras, 201 bins.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VlmValueConfig {
    /// The Gemma3 text model (a Hugging Face `Gemma3TextConfig`).
    pub text: Gemma3Config,
    /// The SigLIP tower (a Hugging Face `SiglipVisionConfig`).
    pub vision: VitConfig,
    /// Cameras per observation.
    pub cameras: usize,
    /// Prompt length in tokens (padded).
    pub max_prompt_len: usize,
    /// Proprioceptive state dimension.
    pub state_dim: usize,
    /// Hidden width of the head's `Linear–GELU–Linear`.
    pub head_hidden: usize,
    /// Return bins over [-1, 0].
    pub num_bins: usize,
    /// What trains.
    pub trainable: Trainable,
    /// Also freeze Gemma3's token embeddings (`lm.embed_tokens`; 168M of
    /// Gemma3-270M's parameters, which a value net's few prompts barely
    /// use).
    pub freeze_embeddings: bool,
}

impl Default for VlmValueConfig {
    fn default() -> Self {
        Self {
            text: Gemma3Config::gemma3_270m(),
            vision: VitConfig::so400m_224(),
            cameras: 2,
            max_prompt_len: 48,
            state_dim: 8,
            head_hidden: 640,
            num_bins: distal_core::bins::DEFAULT_N_BINS,
            trainable: Trainable::All,
            freeze_embeddings: false,
        }
    }
}

impl VlmValueConfig {
    /// Image tokens per observation (`cameras · patches`).
    pub fn image_tokens(&self) -> usize {
        self.cameras * self.vision.num_patches()
    }

    /// Trunk sequence length: image tokens, prompt, state.
    pub fn seq_len(&self) -> usize {
        self.image_tokens() + self.max_prompt_len + 1
    }

    /// Checks the sizes; errors name the field.
    pub fn check(&self) -> Result<()> {
        self.text.check()?;
        for (name, v) in [
            ("cameras", self.cameras),
            ("state_dim", self.state_dim),
            ("head_hidden", self.head_hidden),
        ] {
            if v == 0 {
                bail!("value net config: {name} must be positive");
            }
        }
        if self.num_bins < 2 {
            bail!(
                "value net config: num_bins must be at least 2, got {}",
                self.num_bins
            );
        }
        Ok(())
    }
}

/// The paper's value net (see the module docs).
pub struct VlmValueNet {
    cfg: VlmValueConfig,
    vision: Vit,
    projector: Linear,
    lm: Gemma3,
    state_proj: Linear,
    head: BinHead,
    dtype: DType,
}

impl VlmValueNet {
    /// A value net with fresh parameters in `varmap`, initialised from
    /// `seed` (see [`crate::nn::seeded_var_builder`]).
    pub fn new(varmap: &VarMap, cfg: &VlmValueConfig, seed: u64, device: &Device) -> Result<Self> {
        let vb = crate::nn::seeded_var_builder(varmap, seed, DType::F32, device);
        Self::from_vb(&vb, cfg)
    }

    /// A value net reading (or creating) its parameters through `vb`; a
    /// missing or misshapen tensor fails with its name.
    pub fn from_vb(vb: &VarBuilder, cfg: &VlmValueConfig) -> Result<Self> {
        cfg.check()?;
        let w = cfg.text.hidden_size;
        Ok(Self {
            vision: Vit::new(&vb.pp("vision").pp("vision_model"), &cfg.vision)?,
            projector: Linear::new(&vb.pp("projector"), cfg.vision.hidden_size, w, true)?,
            lm: Gemma3::new(&vb.pp("lm"), &cfg.text)?,
            state_proj: Linear::new(&vb.pp("state_proj"), cfg.state_dim, w, true)?,
            head: BinHead::new(&vb.pp("head"), w, cfg.head_hidden, cfg.num_bins)?,
            cfg: cfg.clone(),
            dtype: DType::F32,
        })
    }

    /// The net computing in `dtype` (bf16 on a GPU): its parameters stay
    /// as they are (f32 masters for the optimiser; [`crate::nn::Linear`]
    /// casts them to the activations' dtype), the norms' statistics and the
    /// attention softmax are f32, and the head and its logits are f32.
    pub fn with_dtype(mut self, dtype: DType) -> Self {
        self.dtype = dtype;
        self
    }

    /// The compute dtype.
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// The configuration.
    pub fn config(&self) -> &VlmValueConfig {
        &self.cfg
    }

    /// The Gemma3 trunk.
    pub fn lm(&self) -> &Gemma3 {
        &self.lm
    }

    /// The vision tower.
    pub fn vision(&self) -> &Vit {
        &self.vision
    }

    /// Parameter prefixes the trainer must freeze for the configured
    /// [`Trainable`].
    pub fn freeze_prefixes(&self) -> Vec<&'static str> {
        let mut p = match self.cfg.trainable {
            Trainable::All => vec![],
            Trainable::FreezeVision => vec!["vision"],
            Trainable::HeadOnly => return vec!["vision", "projector", "lm", "state_proj"],
        };
        if self.cfg.freeze_embeddings {
            p.push("lm.embed_tokens");
        }
        p
    }

    /// The tower's patch tokens of every camera, `(B, cameras·patches,
    /// vision width)`, for caching when the tower is frozen.
    pub fn image_tokens(&self, images: &Tensor) -> Result<Tensor> {
        let (b, c, ch, h, w) = images.dims5()?;
        if c != self.cfg.cameras {
            bail!(
                "images have {c} cameras, the value net was built for {}",
                self.cfg.cameras
            );
        }
        let x = self
            .vision
            .forward(&images.to_dtype(self.dtype)?.reshape((b * c, ch, h, w))?)?;
        let (_, p, d) = x.dims3()?;
        x.reshape((b, c * p, d))
    }

    fn check_inputs(&self, obs: &ObsBatch) -> Result<usize> {
        let cfg = &self.cfg;
        let b = obs.state.dim(0)?;
        if b == 0 {
            bail!("empty observation batch");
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
        Ok(b)
    }

    /// The final-norm hidden state of the last (state) token, `(B, width)`.
    pub fn last_hidden(&self, obs: &ObsBatch) -> Result<Tensor> {
        let b = self.check_inputs(obs)?;
        let cfg = &self.cfg;
        let img = match (&obs.image_tokens, &obs.images) {
            (Some(t), _) => {
                let want = [b, cfg.image_tokens(), cfg.vision.hidden_size];
                if t.dims() != want {
                    bail!("image tokens must be {want:?}, got {:?}", t.dims());
                }
                t.to_dtype(self.dtype)?
            }
            (None, Some(images)) => {
                if images.dim(0)? != b {
                    bail!("images hold {} observations, the state {b}", images.dim(0)?);
                }
                self.image_tokens(images)?
            }
            (None, None) => bail!("an observation batch needs images or image tokens"),
        };
        let img = match cfg.trainable {
            Trainable::All => img,
            _ => img.detach(),
        };
        let dev = img.device().clone();
        let n_img = img.dim(1)?;
        let mut parts = vec![self.projector.forward(&img)?];
        if cfg.max_prompt_len > 0 {
            let e = self.lm.embed(&obs.tokens)?.to_dtype(self.dtype)?;
            parts.push(if cfg.freeze_embeddings { e.detach() } else { e });
        }
        parts.push(
            self.state_proj
                .forward(&obs.state.to_dtype(self.dtype)?)?
                .unsqueeze(1)?,
        );
        let x = Tensor::cat(&parts, 1)?;
        let valid = sequence_validity(b, n_img, &obs.token_mask, &dev)?;
        let positions = (valid.cumsum(1)? - 1.0)?.relu()?;
        let h = self.lm.forward_embeds(&x, Some(&valid), Some(&positions))?;
        // The head in f32.
        let h = crate::gemma3::last_position(&h)?.to_dtype(DType::F32)?;
        Ok(match cfg.trainable {
            Trainable::HeadOnly => h.detach(),
            _ => h,
        })
    }
}

impl ValueModel for VlmValueNet {
    fn last_hidden(&self, obs: &ObsBatch) -> Result<Tensor> {
        VlmValueNet::last_hidden(self, obs)
    }

    fn head(&self) -> &BinHead {
        &self.head
    }
}

/// Copies pretrained `tensors` (names relative to `prefix`, e.g. the
/// `Gemma3TextModel` names for `prefix = "lm"`) into the vars of `varmap`
/// named `{prefix}.{name}`, converting dtypes. Every var under `prefix` must
/// be covered and every tensor must name a var with its shape; errors list
/// the offenders. Returns the number of vars set.
pub fn assign_pretrained(
    varmap: &VarMap,
    prefix: &str,
    tensors: &HashMap<String, Tensor>,
) -> Result<usize> {
    let data = varmap
        .data()
        .lock()
        .expect("the VarMap lock is never poisoned here");
    let under = format!("{prefix}.");
    let mut names: Vec<&String> = data.keys().filter(|k| k.starts_with(&under)).collect();
    names.sort();
    let missing: Vec<&str> = names
        .iter()
        .map(|n| &n[under.len()..])
        .filter(|n| !tensors.contains_key(*n))
        .collect();
    let mut extra: Vec<&str> = tensors
        .keys()
        .map(String::as_str)
        .filter(|n| !data.contains_key(&format!("{under}{n}")))
        .collect();
    extra.sort();
    if !missing.is_empty() || !extra.is_empty() {
        bail!(
            "pretrained weights for `{prefix}`: missing {:?}{}, unexpected {:?}{}",
            &missing[..missing.len().min(8)],
            if missing.len() > 8 { " …" } else { "" },
            &extra[..extra.len().min(8)],
            if extra.len() > 8 { " …" } else { "" },
        );
    }
    for name in &names {
        let var = &data[*name];
        let t = &tensors[&name[under.len()..]];
        if t.dims() != var.dims() {
            bail!(
                "pretrained weights for `{prefix}`: `{name}` is {:?}, the model wants {:?}",
                t.dims(),
                var.dims()
            );
        }
        var.set(&t.to_dtype(var.dtype())?.to_device(var.device())?)?;
    }
    Ok(names.len())
}
