//! The VAE-likelihood OOD detector (the paper's row 4): an MLP VAE on
//! standardised encoder features, scored by its negative ELBO.
//!
//! * **Standardisation:** the reference features' per-dimension mean and
//!   standard deviation ([`Standardizer`], `f64`, population std) are stored
//!   with the model; every input is mapped to `z = (x − mean) / std` first.
//! * **Encoder:** `d → hidden[0] → … → hidden[last]`, each a
//!   `Linear → LayerNorm → SiLU`, then two linear heads to the latent mean
//!   `μ` and log-variance `log s²` (the paper: 1152 → 512 → 256 → 64).
//! * **Decoder:** the mirror image, `latent → hidden[last] → … → hidden[0]`
//!   (`Linear → LayerNorm → SiLU`), then a linear layer back to `d`, plus one
//!   learned scalar log-variance `log σ²` shared by every dimension.
//! * **Negative ELBO** of a standardised `z`, in nats, for one latent draw
//!   `u = μ + s·ε`, `ε ~ N(0, I)` (the reparameterisation trick):
//!   `½ Σ_d [(z_d − x̂_d(u))² / σ² + log σ² + log 2π] + KL(N(μ, s²) ‖ N(0, I))`,
//!   with `KL = ½ Σ_j (μ_j² + s_j² − 1 − log s_j²)`. Its expectation over `ε`
//!   is an upper bound on `−log p(z)`.
//! * **Score** ([`Detector`]): the negative ELBO averaged over
//!   `score_samples` (16) draws, plus the standardisation's log-Jacobian
//!   `Σ_d log std_d`, i.e. an upper bound on the NLL of the *raw* features
//!   in nats (the Jacobian is the same for every query, so rankings and
//!   AUROC do not depend on it). The draws are seeded and shared by all rows
//!   (common random numbers): a row's score depends only on the row, the
//!   model and the seed, not on the batch it is scored in. The Monte-Carlo
//!   error is then correlated across rows rather than averaging out: the
//!   mean score of many rows moves with the seed by a few tenths of a nat
//!   at 16 draws (the test's 12-d features).
//!
//! Parameter names (under the builder's prefix): `encoder.layers.N.fc.*`,
//! `encoder.layers.N.norm.*`, `encoder.mu.*`, `encoder.log_var.*`,
//! `decoder.layers.N.fc.*`, `decoder.layers.N.norm.*`, `decoder.out.*`,
//! `decoder.log_var` (shape `(1,)`). [`Vae::save`] adds the statistics as
//! `standardizer.mean` and `standardizer.std` (`f64`).

use std::collections::HashMap;
use std::path::Path;

use candle_core::{D, DType, Device, Module, Result, Tensor, bail};
use candle_nn::{Init, VarBuilder, VarMap};
use rand::{Rng, RngExt, SeedableRng};
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::nn::{LayerNorm, Linear};
use crate::traits::Detector;

const LN_2PI: f64 = 1.837_877_066_409_345_3;

/// Rows per forward pass when scoring (times `score_samples` decoder rows).
const SCORE_CHUNK: usize = 256;

/// Sizes and scoring settings of the VAE.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct VaeConfig {
    /// Feature dimension `d` (the paper: 1152, SigLIP So400m).
    pub input_dim: usize,
    /// Hidden widths of the encoder, outermost first (the paper: 512, 256);
    /// the decoder uses them in reverse.
    pub hidden: Vec<usize>,
    /// Latent dimension (the paper: 64).
    pub latent_dim: usize,
    /// LayerNorm epsilon.
    pub eps: f64,
    /// Initial decoder log-variance `log σ²` (0: unit variance in
    /// standardised units).
    pub init_log_var: f64,
    /// Latent draws averaged by the score (the paper: 16).
    pub score_samples: usize,
    /// Seed of the score's latent draws.
    pub seed: u64,
    /// Standard deviations below this (constant features) are replaced by 1
    /// when fitting the [`Standardizer`].
    pub min_std: f64,
}

impl Default for VaeConfig {
    /// The paper's sizes for 1152-d SigLIP features.
    fn default() -> Self {
        Self {
            input_dim: 1152,
            hidden: vec![512, 256],
            latent_dim: 64,
            eps: 1e-5,
            init_log_var: 0.0,
            score_samples: 16,
            seed: 0,
            min_std: 1e-6,
        }
    }
}

impl VaeConfig {
    /// The benchmark tier's sizes for its 64-d features: 64 → 32 → 8.
    pub fn benchmark() -> Self {
        Self {
            input_dim: 64,
            hidden: vec![32],
            latent_dim: 8,
            ..Self::default()
        }
    }

    fn check(&self) -> Result<()> {
        if self.input_dim == 0 || self.latent_dim == 0 {
            bail!("vae config: input_dim and latent_dim must be positive");
        }
        if self.hidden.contains(&0) {
            bail!(
                "vae config: hidden widths must be positive, got {:?}",
                self.hidden
            );
        }
        if self.score_samples == 0 {
            bail!("vae config: score_samples must be positive");
        }
        if !self.init_log_var.is_finite() {
            bail!("vae config: init_log_var must be finite");
        }
        Ok(())
    }
}

/// Per-dimension standardisation statistics of the reference features.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Standardizer {
    /// Mean of every dimension.
    pub mean: Vec<f64>,
    /// Population standard deviation of every dimension (floored, see
    /// [`Standardizer::fit`]).
    pub std: Vec<f64>,
}

impl Standardizer {
    /// Statistics of `n` reference rows (`features`, row-major `n × d`, `d`
    /// = `features.len() / n`), computed in `f64` (two passes). A dimension
    /// whose std is below `min_std` (or not finite) gets std 1, so constant
    /// features pass through centred. Errors on no rows, a length that is
    /// not a multiple of `n`, or a non-finite feature.
    pub fn fit(features: &[f32], n: usize, min_std: f64) -> Result<Self> {
        if n == 0 || features.is_empty() {
            bail!("standardizer: no reference features");
        }
        if !features.len().is_multiple_of(n) {
            bail!("standardizer: {} values are not {n} rows", features.len());
        }
        check_finite(features)?;
        let d = features.len() / n;
        let mut mean = vec![0.0f64; d];
        for row in features.chunks_exact(d) {
            for (m, &x) in mean.iter_mut().zip(row) {
                *m += f64::from(x);
            }
        }
        mean.iter_mut().for_each(|m| *m /= n as f64);
        let mut var = vec![0.0f64; d];
        for row in features.chunks_exact(d) {
            for ((v, &x), m) in var.iter_mut().zip(row).zip(&mean) {
                *v += (f64::from(x) - m).powi(2);
            }
        }
        let std = var
            .into_iter()
            .map(|v| {
                let s = (v / n as f64).sqrt();
                if s.is_finite() && s >= min_std {
                    s
                } else {
                    1.0
                }
            })
            .collect();
        Ok(Self { mean, std })
    }

    /// Feature dimension.
    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// `Σ_d log std_d`, the log-Jacobian between raw and standardised
    /// densities: `−log p(x) = −log p(z) + Σ_d log std_d`.
    pub fn log_det(&self) -> f64 {
        self.std.iter().map(|s| s.ln()).sum()
    }

    fn check(&self) -> Result<()> {
        if self.mean.len() != self.std.len() {
            bail!(
                "standardizer: {} means but {} stds",
                self.mean.len(),
                self.std.len()
            );
        }
        if self.mean.iter().chain(&self.std).any(|v| !v.is_finite())
            || self.std.iter().any(|&s| s <= 0.0)
        {
            bail!("standardizer: means must be finite and stds finite and positive");
        }
        Ok(())
    }
}

fn check_finite(features: &[f32]) -> Result<()> {
    if let Some(i) = features.iter().position(|x| !x.is_finite()) {
        bail!(
            "features hold a non-finite value ({}) at position {i}",
            features[i]
        );
    }
    Ok(())
}

struct Layer {
    fc: Linear,
    norm: LayerNorm,
}

impl Layer {
    fn new(vb: &VarBuilder, i: usize, inp: usize, out: usize, eps: f64) -> Result<Self> {
        let vb = vb.pp("layers").pp(i.to_string());
        Ok(Self {
            fc: Linear::new(&vb.pp("fc"), inp, out, true)?,
            norm: LayerNorm::new(&vb.pp("norm"), out, eps)?,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        candle_nn::ops::silu(&self.norm.forward(&self.fc.forward(x)?)?)
    }
}

/// The VAE detector (see the module docs).
pub struct Vae {
    cfg: VaeConfig,
    stats: Standardizer,
    mean: Tensor,
    inv_std: Tensor,
    encoder: Vec<Layer>,
    mu: Linear,
    log_var: Linear,
    decoder: Vec<Layer>,
    out: Linear,
    dec_log_var: Tensor,
    device: Device,
}

impl Vae {
    /// A VAE with fresh parameters in `varmap` (initialised from `seed`, see
    /// [`crate::nn::seeded_var_builder`]), standardising with `stats`.
    pub fn new(
        varmap: &VarMap,
        cfg: &VaeConfig,
        stats: Standardizer,
        seed: u64,
        device: &Device,
    ) -> Result<Self> {
        let vb = crate::nn::seeded_var_builder(varmap, seed, DType::F32, device);
        Self::from_vb(&vb, cfg, stats)
    }

    /// A VAE reading (or creating) its parameters through `vb`.
    pub fn from_vb(vb: &VarBuilder, cfg: &VaeConfig, stats: Standardizer) -> Result<Self> {
        cfg.check()?;
        stats.check()?;
        if stats.dim() != cfg.input_dim {
            bail!(
                "standardizer has {} dims, the vae input_dim is {}",
                stats.dim(),
                cfg.input_dim
            );
        }
        let device = vb.device().clone();
        let to_t = |v: Vec<f32>| Tensor::from_vec(v, (1, cfg.input_dim), &device);
        let mean = to_t(stats.mean.iter().map(|&m| m as f32).collect())?;
        let inv_std = to_t(stats.std.iter().map(|&s| (1.0 / s) as f32).collect())?;
        let enc = vb.pp("encoder");
        let dec = vb.pp("decoder");
        let mut widths = vec![cfg.input_dim];
        widths.extend(&cfg.hidden);
        let encoder = widths
            .windows(2)
            .enumerate()
            .map(|(i, w)| Layer::new(&enc, i, w[0], w[1], cfg.eps))
            .collect::<Result<Vec<_>>>()?;
        let top = *widths.last().expect("at least the input width");
        let mut back: Vec<usize> = vec![cfg.latent_dim];
        back.extend(cfg.hidden.iter().rev());
        let decoder = back
            .windows(2)
            .enumerate()
            .map(|(i, w)| Layer::new(&dec, i, w[0], w[1], cfg.eps))
            .collect::<Result<Vec<_>>>()?;
        let last = *back.last().expect("at least the latent width");
        Ok(Self {
            mu: Linear::new(&enc.pp("mu"), top, cfg.latent_dim, true)?,
            log_var: Linear::new(&enc.pp("log_var"), top, cfg.latent_dim, true)?,
            out: Linear::new(&dec.pp("out"), last, cfg.input_dim, true)?,
            dec_log_var: dec.get_with_hints(1, "log_var", Init::Const(cfg.init_log_var))?,
            cfg: cfg.clone(),
            stats,
            mean,
            inv_std,
            encoder,
            decoder,
            device,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &VaeConfig {
        &self.cfg
    }

    /// The standardisation statistics.
    pub fn standardizer(&self) -> &Standardizer {
        &self.stats
    }

    /// Raw features `(B, d)` → standardised `(B, d)` (`f32`).
    pub fn standardize(&self, features: &Tensor) -> Result<Tensor> {
        self.check_input(features)?;
        features
            .to_dtype(DType::F32)?
            .broadcast_sub(&self.mean)?
            .broadcast_mul(&self.inv_std)
    }

    fn check_input(&self, x: &Tensor) -> Result<()> {
        match x.dims() {
            [b, d] if *b > 0 && *d == self.cfg.input_dim => Ok(()),
            dims => bail!(
                "vae input must be (B > 0, {}), got {dims:?}",
                self.cfg.input_dim
            ),
        }
    }

    /// The approximate posterior of standardised `x` `(B, d)`: `(μ, log s²)`,
    /// each `(B, latent)`.
    pub fn encode(&self, x_std: &Tensor) -> Result<(Tensor, Tensor)> {
        self.check_input(x_std)?;
        let mut h = x_std.clone();
        for layer in &self.encoder {
            h = layer.forward(&h)?;
        }
        Ok((self.mu.forward(&h)?, self.log_var.forward(&h)?))
    }

    /// The decoder mean `x̂` `(…, d)` of latents `(…, latent)`.
    pub fn decode(&self, latent: &Tensor) -> Result<Tensor> {
        if latent.dims().last() != Some(&self.cfg.latent_dim) {
            bail!(
                "latents must end in the latent dim {}, got {:?}",
                self.cfg.latent_dim,
                latent.dims()
            );
        }
        let mut h = latent.clone();
        for layer in &self.decoder {
            h = layer.forward(&h)?;
        }
        self.out.forward(&h)
    }

    /// The learned decoder log-variance `log σ²`, shape `(1,)`.
    pub fn decoder_log_var(&self) -> &Tensor {
        &self.dec_log_var
    }

    /// The negative ELBO (nats, standardised space) of standardised `x`
    /// `(B, d)` for standard-normal draws `eps` `(S, B, latent)`: one value
    /// per draw and row, `(S, B)`; differentiable (see the module docs).
    pub fn neg_elbo(&self, x_std: &Tensor, eps: &Tensor) -> Result<Tensor> {
        let (mu, lv) = self.encode(x_std)?;
        let (b, l) = mu.dims2()?;
        let (s, eb, el) = eps.dims3()?;
        if eb != b || el != l || s == 0 {
            bail!("draws must be (S > 0, {b}, {l}), got {:?}", eps.dims());
        }
        let sd = (&lv * 0.5)?.exp()?;
        let z = eps
            .broadcast_mul(&sd.unsqueeze(0)?)?
            .broadcast_add(&mu.unsqueeze(0)?)?;
        let d = self.cfg.input_dim;
        let x_hat = self.decode(&z.reshape((s * b, l))?)?.reshape((s, b, d))?;
        let sq = x_hat
            .broadcast_sub(&x_std.unsqueeze(0)?)?
            .sqr()?
            .sum(D::Minus1)?; // (S, B)
        let prec = self.dec_log_var.neg()?.exp()?;
        let konst = ((&self.dec_log_var + LN_2PI)? * d as f64)?;
        let rec = (sq.broadcast_mul(&prec)?.broadcast_add(&konst)? * 0.5)?;
        let kl = (((mu.sqr()? + lv.exp()?)? - 1.0)? - &lv)?.sum(D::Minus1)?; // (B,)
        rec.broadcast_add(&(kl * 0.5)?.unsqueeze(0)?)
    }

    /// The training loss: the mean negative ELBO (nats per row,
    /// standardised space) of raw `features` `(B, d)`, with one latent draw
    /// per row from `rng`.
    pub fn loss<R: Rng>(&self, features: &Tensor, rng: &mut R) -> Result<Tensor> {
        let x = self.standardize(features)?;
        let b = x.dim(0)?;
        let eps = normal(rng, (1, b, self.cfg.latent_dim), &self.device)?;
        self.neg_elbo(&x, &eps)?.mean_all()
    }

    /// [`Detector::score`] with an explicit number of draws and seed.
    pub fn score_with(
        &self,
        features: &[f32],
        m: usize,
        samples: usize,
        seed: u64,
    ) -> Result<Vec<f64>> {
        let d = self.cfg.input_dim;
        if features.len() != m * d {
            bail!(
                "vae score: {} values are not {m} rows of {d}",
                features.len()
            );
        }
        if samples == 0 {
            bail!("vae score: need at least one draw");
        }
        check_finite(features)?;
        let l = self.cfg.latent_dim;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let eps = normal(&mut rng, (samples, 1, l), &self.device)?;
        let log_det = self.stats.log_det();
        let mut scores = Vec::with_capacity(m);
        for chunk in features.chunks(SCORE_CHUNK * d) {
            let c = chunk.len() / d;
            let x = Tensor::from_slice(chunk, (c, d), &self.device)?;
            let x = self.standardize(&x)?;
            let e = eps.broadcast_as((samples, c, l))?.contiguous()?;
            let ne = self
                .neg_elbo(&x, &e)?
                .detach()
                .to_dtype(DType::F64)?
                .to_vec2::<f64>()?;
            for j in 0..c {
                let mean = ne.iter().map(|row| row[j]).sum::<f64>() / samples as f64;
                scores.push(mean + log_det);
            }
        }
        Ok(scores)
    }

    /// Writes every tensor of `varmap` (which should hold this VAE's
    /// parameters) and the standardisation statistics (`standardizer.mean`,
    /// `standardizer.std`, `f64`) to one safetensors file.
    pub fn save<P: AsRef<Path>>(&self, varmap: &VarMap, path: P) -> Result<()> {
        let mut map: HashMap<String, Tensor> = HashMap::new();
        {
            let data = varmap
                .data()
                .lock()
                .map_err(|_| candle_core::Error::msg("varmap lock poisoned"))?;
            for (name, var) in data.iter() {
                map.insert(name.clone(), var.as_tensor().clone());
            }
        }
        map.insert(
            "standardizer.mean".into(),
            Tensor::new(self.stats.mean.as_slice(), &Device::Cpu)?,
        );
        map.insert(
            "standardizer.std".into(),
            Tensor::new(self.stats.std.as_slice(), &Device::Cpu)?,
        );
        candle_core::safetensors::save(&map, path)
    }

    /// Builds a VAE with `cfg` in `varmap` and loads what [`Vae::save`]
    /// wrote: the statistics and every parameter (`varmap` must hold no
    /// other model's vars).
    pub fn load<P: AsRef<Path>>(
        varmap: &mut VarMap,
        cfg: &VaeConfig,
        path: P,
        device: &Device,
    ) -> Result<Self> {
        let path = path.as_ref();
        let file = candle_core::safetensors::load(path, &Device::Cpu)?;
        let get = |name: &str| -> Result<Vec<f64>> {
            match file.get(name) {
                Some(t) => t.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>(),
                None => bail!(
                    "{}: no `{name}` tensor (not written by Vae::save?)",
                    path.display()
                ),
            }
        };
        let stats = Standardizer {
            mean: get("standardizer.mean")?,
            std: get("standardizer.std")?,
        };
        // The initialisation seed does not matter: every weight is loaded.
        let vae = Self::new(varmap, cfg, stats, 0, device)?;
        varmap.load(path)?;
        Ok(vae)
    }
}

impl Detector for Vae {
    /// The negative ELBO averaged over `score_samples` seeded draws, plus the
    /// standardisation's log-Jacobian: an upper bound on the raw features'
    /// NLL in nats (see the module docs).
    fn score(&self, features: &[f32], m: usize) -> Result<Vec<f64>> {
        self.score_with(features, m, self.cfg.score_samples, self.cfg.seed)
    }
}

fn normal<R: Rng, S: Into<candle_core::Shape>>(
    rng: &mut R,
    shape: S,
    device: &Device,
) -> Result<Tensor> {
    let shape = shape.into();
    let v: Vec<f32> = (0..shape.elem_count())
        .map(|_| rng.sample(StandardNormal))
        .collect();
    Tensor::from_vec(v, shape, device)
}
