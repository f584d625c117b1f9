//! The VAE and action-chunk variance detectors: gradients, closed forms,
//! separation of in- from out-of-distribution queries, determinism, and
//! errors on bad input.

use std::time::Instant;

use candle_core::{DType, Device, Result, Tensor, Var};
use candle_nn::{Optimizer, VarMap};
use distal_core::auroc::{Aggregation, auroc_per_timestep, auroc_per_trajectory};
use distal_core::episodes::EpisodeLayout;
use distal_nn::flow::{SampleOpts, flow_inputs, sample_noise};
use distal_nn::mini_pi05::{MiniPi05, PolicyConfig};
use distal_nn::obs::{ObsBatch, repeat_obs};
use distal_nn::tokenizer::{AdvantageLabel, WordTokenizer, prompt};
use distal_nn::traits::{Detector, FlowPolicy};
use distal_nn::vae::{Standardizer, Vae, VaeConfig};
use distal_nn::variance::{ChunkVariance, Reduction, VarianceConfig};
use distal_nn::vit::VitConfig;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

const LN_2PI: f64 = 1.837_877_066_409_345_3;

fn randn(rng: &mut ChaCha8Rng, n: usize) -> Vec<f64> {
    (0..n)
        .map(|_| rng.sample::<f64, _>(StandardNormal))
        .collect()
}

// ---------------------------------------------------------------------------
// VAE
// ---------------------------------------------------------------------------

/// Synthetic "encoder features": `x = offset + scale ⊙ (A u + σ n)` with a
/// 3-d latent `u`, `d = 12`. The distribution is Gaussian with covariance
/// `S (AAᵀ + σ² I) S`, so its entropy is known in closed form.
struct Features {
    d: usize,
    a: Vec<f64>, // d × k
    sigma: f64,
    offset: Vec<f64>,
    scale: Vec<f64>,
}

impl Features {
    const K: usize = 3;

    fn new(d: usize, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let a = randn(&mut rng, d * Self::K);
        let offset = randn(&mut rng, d).into_iter().map(|x| 3.0 * x).collect();
        let scale = (0..d).map(|_| 0.5 + 2.0 * rng.random::<f64>()).collect();
        Self {
            d,
            a,
            sigma: 0.3,
            offset,
            scale,
        }
    }

    /// `n` rows; `shift` (standardised-ish units) is added along a fixed
    /// random direction of unit norm (an OOD query set when non-zero).
    fn sample(&self, rng: &mut ChaCha8Rng, n: usize, shift: f64) -> Vec<f32> {
        let mut dir = randn(&mut ChaCha8Rng::seed_from_u64(99), self.d);
        let norm = dir.iter().map(|x| x * x).sum::<f64>().sqrt();
        dir.iter_mut().for_each(|x| *x /= norm);
        let mut out = Vec::with_capacity(n * self.d);
        for _ in 0..n {
            let u = randn(rng, Self::K);
            let noise = randn(rng, self.d);
            for j in 0..self.d {
                let au: f64 = (0..Self::K).map(|k| self.a[j * Self::K + k] * u[k]).sum();
                let y = au + self.sigma * noise[j] + shift * dir[j];
                out.push((self.offset[j] + self.scale[j] * y) as f32);
            }
        }
        out
    }

    /// The exact differential entropy (nats) of the in-distribution features.
    fn entropy(&self) -> f64 {
        let d = self.d;
        let mut cov = vec![0.0; d * d];
        for i in 0..d {
            for j in 0..d {
                let aa: f64 = (0..Self::K)
                    .map(|k| self.a[i * Self::K + k] * self.a[j * Self::K + k])
                    .sum();
                let c = aa + if i == j { self.sigma * self.sigma } else { 0.0 };
                cov[i * d + j] = self.scale[i] * self.scale[j] * c;
            }
        }
        0.5 * (d as f64 * (1.0 + LN_2PI) + log_det_spd(&mut cov, d))
    }
}

/// `log det` of a symmetric positive-definite matrix by Cholesky.
fn log_det_spd(m: &mut [f64], d: usize) -> f64 {
    let mut log_det = 0.0;
    for j in 0..d {
        let mut s = m[j * d + j];
        for k in 0..j {
            s -= m[j * d + k] * m[j * d + k];
        }
        assert!(s > 0.0, "not positive definite");
        let l = s.sqrt();
        m[j * d + j] = l;
        log_det += 2.0 * l.ln();
        for i in j + 1..d {
            let mut s = m[i * d + j];
            for k in 0..j {
                s -= m[i * d + k] * m[j * d + k];
            }
            m[i * d + j] = s / l;
        }
    }
    log_det
}

fn vae_cfg(d: usize) -> VaeConfig {
    VaeConfig {
        input_dim: d,
        hidden: vec![32, 16],
        latent_dim: 4,
        ..VaeConfig::default()
    }
}

fn grads_by_name(vm: &VarMap, loss: &Tensor) -> Result<Vec<(String, Option<f32>)>> {
    let g = loss.backward()?;
    let data = vm.data().lock().unwrap();
    let mut out = Vec::new();
    for (name, var) in data.iter() {
        let var: &Var = var;
        let n = g
            .get(var.as_tensor())
            .map(|t| t.abs()?.max_all()?.to_scalar::<f32>())
            .transpose()?;
        out.push((name.clone(), n));
    }
    out.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(out)
}

fn train_vae(vm: &VarMap, vae: &Vae, reference: &[f32], n: usize, steps: usize) -> Result<f32> {
    let d = vae.config().input_dim;
    let x = Tensor::from_slice(reference, (n, d), &Device::Cpu)?;
    let mut opt = candle_nn::AdamW::new(
        vm.all_vars(),
        candle_nn::ParamsAdamW {
            lr: 3e-3,
            weight_decay: 0.0,
            ..Default::default()
        },
    )?;
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let batch = 256;
    let mut last = f32::NAN;
    for step in 0..steps {
        let start = (step * batch) % (n - batch + 1);
        let loss = vae.loss(&x.narrow(0, start, batch)?, &mut rng)?;
        last = loss.to_scalar::<f32>()?;
        opt.backward_step(&loss)?;
    }
    Ok(last)
}

#[test]
fn vae_every_parameter_gets_a_gradient() -> Result<()> {
    let f = Features::new(12, 1);
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let reference = f.sample(&mut rng, 64, 0.0);
    let stats = Standardizer::fit(&reference, 64, 1e-6)?;
    let vm = VarMap::new();
    let vae = Vae::new(&vm, &vae_cfg(12), stats, 0, &Device::Cpu)?;
    let x = Tensor::from_slice(&reference, (64, 12), &Device::Cpu)?;
    // No layer starts at zero: the first backward pass reaches everything.
    let report = grads_by_name(&vm, &vae.loss(&x, &mut rng)?)?;
    let dead: Vec<_> = report
        .iter()
        .filter(|(_, g)| g.is_none_or(|g| g == 0.0 || !g.is_finite()))
        .collect();
    assert!(dead.is_empty(), "parameters without gradient: {dead:?}");
    let names: Vec<&str> = report.iter().map(|(n, _)| n.as_str()).collect();
    // 2 encoder layers × 4, mu (2), log_var (2); 2 decoder layers × 4,
    // out (2), decoder.log_var.
    assert_eq!(names.len(), 8 + 4 + 8 + 2 + 1, "{names:?}");
    for want in [
        "encoder.layers.0.fc.weight",
        "encoder.layers.1.norm.bias",
        "encoder.mu.weight",
        "encoder.log_var.bias",
        "decoder.layers.0.fc.weight",
        "decoder.out.weight",
        "decoder.log_var",
    ] {
        assert!(names.contains(&want), "no {want}: {names:?}");
    }
    Ok(())
}

#[test]
fn vae_matches_the_closed_form_at_a_known_state() -> Result<()> {
    // With the encoder heads and the decoder output at zero, q(u|x) = N(0, I)
    // = the prior (KL = 0) and x̂ = 0 for every u: the model is
    // z ~ N(0, σ² I) in standardised units, the ELBO is tight, and the score
    // is the exact NLL  ½ Σ (z²/σ² + log σ² + log 2π) + Σ log std.
    let d = 12;
    let f = Features::new(d, 3);
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let reference = f.sample(&mut rng, 200, 0.0);
    let stats = Standardizer::fit(&reference, 200, 1e-6)?;
    let mut vm = VarMap::new();
    let vae = Vae::new(&vm, &vae_cfg(d), stats.clone(), 0, &Device::Cpu)?;
    let log_var = 0.37f64;
    for (name, shape) in [
        ("encoder.mu.weight", (4, 16)),
        ("encoder.log_var.weight", (4, 16)),
        ("decoder.out.weight", (d, 32)),
    ] {
        vm.set_one(name, Tensor::zeros(shape, DType::F32, &Device::Cpu)?)?;
    }
    vm.set_one(
        "encoder.mu.bias",
        Tensor::zeros(4, DType::F32, &Device::Cpu)?,
    )?;
    vm.set_one(
        "encoder.log_var.bias",
        Tensor::zeros(4, DType::F32, &Device::Cpu)?,
    )?;
    vm.set_one(
        "decoder.out.bias",
        Tensor::zeros(d, DType::F32, &Device::Cpu)?,
    )?;
    vm.set_one(
        "decoder.log_var",
        Tensor::new(&[log_var as f32], &Device::Cpu)?,
    )?;
    let queries = f.sample(&mut rng, 10, 1.5);
    let scores = vae.score(&queries, 10)?;
    for (row, s) in queries.chunks(d).zip(&scores) {
        let nll: f64 = row
            .iter()
            .enumerate()
            .map(|(j, &x)| {
                let z = (f64::from(x) - stats.mean[j]) / stats.std[j];
                0.5 * (z * z / f64::from(log_var as f32).exp() + f64::from(log_var as f32) + LN_2PI)
            })
            .sum::<f64>()
            + stats.log_det();
        let rel = (s - nll).abs() / nll.abs();
        assert!(rel < 1e-5, "score {s} vs closed form {nll} (rel {rel:e})");
    }
    // The training loss (one draw, standardised space, mean over rows) is
    // the same NLL without the Jacobian.
    let x = Tensor::from_slice(&queries, (10, d), &Device::Cpu)?;
    let loss = f64::from(vae.loss(&x, &mut rng)?.to_scalar::<f32>()?);
    let mean_score = scores.iter().sum::<f64>() / 10.0 - stats.log_det();
    assert!(
        (loss - mean_score).abs() < 1e-4 * mean_score.abs(),
        "loss {loss} vs {mean_score}"
    );
    Ok(())
}

#[test]
fn vae_separates_shifted_queries_and_respects_the_nll_bounds() -> Result<()> {
    let d = 12;
    let f = Features::new(d, 7);
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let n = 4096;
    let reference = f.sample(&mut rng, n, 0.0);
    let stats = Standardizer::fit(&reference, n, 1e-6)?;
    let vm = VarMap::new();
    let vae = Vae::new(&vm, &vae_cfg(d), stats, 0, &Device::Cpu)?;
    let start = Instant::now();
    let steps = 1200;
    let last = train_vae(&vm, &vae, &reference, n, steps)?;
    let train_s = start.elapsed().as_secs_f64();

    // 25 success episodes (in-distribution) and 25 failure episodes (shifted
    // by 1.5 along a fixed direction), 10 frames each.
    let (eps, len) = (50, 10);
    let mut queries = Vec::new();
    let mut failure = Vec::new();
    for e in 0..eps {
        let fail = e % 2 == 1;
        queries.extend(f.sample(&mut rng, len, if fail { 1.5 } else { 0.0 }));
        failure.extend(vec![fail; len]);
    }
    let m = eps * len;
    let start = Instant::now();
    let scores = vae.score(&queries, m)?;
    let score_ms = start.elapsed().as_secs_f64() * 1e3;
    let layout = EpisodeLayout::from_lengths(&vec![len; eps]).unwrap();
    let traj = auroc_per_trajectory(&scores, &failure, &layout, Aggregation::Mean).unwrap();
    let step = auroc_per_timestep(&scores, &failure, &layout).unwrap();

    // Bounds. H(p) ≤ H(p, q) ≤ E_p[score]: the mean score of fresh
    // in-distribution rows is above the data's exact entropy; and the
    // importance-weighted bound with K = 256 draws is tighter (lower) than
    // the Monte-Carlo ELBO on the same draws, row by row.
    let held = f.sample(&mut rng, 2000, 0.0);
    let held_scores = vae.score(&held, 2000)?;
    let mean_nll = held_scores.iter().sum::<f64>() / 2000.0;
    let entropy = f.entropy();
    let (iwae, elbo) = iwae_and_elbo(&vae, &held[..200 * d], 200, 256)?;
    let mean_iwae = iwae.iter().sum::<f64>() / 200.0;
    let mean_elbo200 = held_scores[..200].iter().sum::<f64>() / 200.0;
    for (i, (w, e)) in iwae.iter().zip(&elbo).enumerate() {
        // Jensen, draw by draw: log-mean-exp ≥ mean-log.
        assert!(
            *w <= e + 1e-9,
            "row {i}: IWAE {w} above the ELBO {e} on the same draws"
        );
    }
    eprintln!(
        "vae: {steps} steps in {train_s:.2} s (final loss {last:.3}); scored {m} rows × 16 draws in {score_ms:.1} ms; \
         AUROC per-trajectory {traj:.3}, per-timestep {step:.3}; held-out mean neg-ELBO {mean_nll:.3} nats, \
         IWAE-256 {mean_iwae:.3} (first 200: neg-ELBO {mean_elbo200:.3} with 16 draws), exact data entropy {entropy:.3}"
    );
    assert!(traj > 0.9, "per-trajectory AUROC {traj}");
    assert!(
        mean_nll > entropy - 0.15,
        "mean neg-ELBO {mean_nll} below the data entropy {entropy}"
    );
    // The score with 256 shared draws estimates the same expectation as
    // the f64 neg-ELBO with 256 independent draws per row. (With shared
    // draws the Monte-Carlo error of the mean does not average out over
    // rows: with 16 draws it is a few tenths of a nat here.)
    let mean_elbo256 = elbo.iter().sum::<f64>() / 200.0;
    let score256 = vae.score_with(&held[..200 * d], 200, 256, 0)?;
    let mean_score256 = score256.iter().sum::<f64>() / 200.0;
    eprintln!(
        "vae: mean over 200 rows: score with 16 draws {mean_elbo200:.3}, 256 draws {mean_score256:.3}; f64 neg-ELBO (256 own draws) {mean_elbo256:.3}"
    );
    assert!(
        (mean_score256 - mean_elbo256).abs() < 0.25,
        "256-draw score {mean_score256} vs 256-draw f64 neg-ELBO {mean_elbo256}"
    );
    assert!(
        (mean_elbo200 - mean_elbo256).abs() < 0.8,
        "16-draw score {mean_elbo200} vs 256-draw f64 neg-ELBO {mean_elbo256}"
    );
    assert!(
        mean_iwae > entropy - 0.5,
        "IWAE {mean_iwae} far below the data entropy {entropy}"
    );
    // A trained model is close to the data: within a few nats of H(p).
    assert!(
        mean_nll < entropy + 3.0,
        "mean neg-ELBO {mean_nll} vs entropy {entropy}"
    );
    Ok(())
}

/// Per row, with the same `k` draws `u_s = μ + s·ε_s` from q: the
/// importance-weighted NLL bound `−log (1/k Σ_s w_s)` and the Monte-Carlo
/// neg-ELBO `−1/k Σ_s log w_s`, `w_s = p(x|u_s) p(u_s) / q(u_s|x)` (raw-feature
/// nats), computed in f64 from the public encode/decode. Also checks
/// [`Vae::neg_elbo`] on the same draws against an independent f64 ELBO.
fn iwae_and_elbo(vae: &Vae, features: &[f32], m: usize, k: usize) -> Result<(Vec<f64>, Vec<f64>)> {
    let cfg = vae.config();
    let (d, l) = (cfg.input_dim, cfg.latent_dim);
    let x = vae.standardize(&Tensor::from_slice(features, (m, d), &Device::Cpu)?)?;
    let (mu, lv) = vae.encode(&x)?;
    let mut rng = ChaCha8Rng::seed_from_u64(1234);
    let eps: Vec<f32> = (0..k * m * l).map(|_| rng.sample(StandardNormal)).collect();
    let eps = Tensor::from_vec(eps, (k, m, l), &Device::Cpu)?;
    let model = vae
        .neg_elbo(&x, &eps)?
        .to_dtype(DType::F64)?
        .to_vec2::<f64>()?;
    let z = eps
        .broadcast_mul(&(&lv * 0.5)?.exp()?.unsqueeze(0)?)?
        .broadcast_add(&mu.unsqueeze(0)?)?;
    let x_hat = vae.decode(&z.reshape((k * m, l))?)?.reshape((k, m, d))?;
    let s2 = f64::from(vae.decoder_log_var().to_vec1::<f32>()?[0]);
    let flat =
        |t: &Tensor| -> Result<Vec<f64>> { t.to_dtype(DType::F64)?.flatten_all()?.to_vec1() };
    let (x, x_hat, z, mu, lv) = (flat(&x)?, flat(&x_hat)?, flat(&z)?, flat(&mu)?, flat(&lv)?);
    let log_det = vae.standardizer().log_det();
    let (mut iwae, mut elbo) = (Vec::new(), Vec::new());
    for i in 0..m {
        let mut rec = 0.0;
        let logw: Vec<f64> = (0..k)
            .map(|s| {
                let log_px: f64 = (0..d)
                    .map(|j| {
                        let r = x[i * d + j] - x_hat[(s * m + i) * d + j];
                        -0.5 * (r * r / s2.exp() + s2 + LN_2PI)
                    })
                    .sum();
                rec -= log_px / k as f64;
                let (mut log_pz, mut log_q) = (0.0, 0.0);
                for j in 0..l {
                    let zz = z[(s * m + i) * l + j];
                    let (mm, v) = (mu[i * l + j], lv[i * l + j]);
                    log_pz += -0.5 * (zz * zz + LN_2PI);
                    log_q += -0.5 * ((zz - mm).powi(2) / v.exp() + v + LN_2PI);
                }
                log_px + log_pz - log_q
            })
            .collect();
        let mx = logw.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let lse = mx + (logw.iter().map(|w| (w - mx).exp()).sum::<f64>() / k as f64).ln();
        iwae.push(-lse + log_det);
        let e = -logw.iter().sum::<f64>() / k as f64;
        elbo.push(e + log_det);
        // The model's neg-ELBO: the same reconstruction term plus the
        // analytic KL.
        let kl: f64 = (0..l)
            .map(|j| {
                let (mm, v) = (mu[i * l + j], lv[i * l + j]);
                0.5 * (mm * mm + v.exp() - 1.0 - v)
            })
            .sum();
        let ours = (0..k).map(|s| model[s][i]).sum::<f64>() / k as f64;
        let want = rec + kl;
        assert!(
            (ours - want).abs() < 1e-4 * want.abs().max(1.0),
            "row {i}: neg_elbo {ours} vs f64 {want}"
        );
    }
    Ok((iwae, elbo))
}

#[test]
fn vae_score_is_deterministic_and_batch_independent() -> Result<()> {
    let d = 12;
    let f = Features::new(d, 9);
    let mut rng = ChaCha8Rng::seed_from_u64(10);
    let reference = f.sample(&mut rng, 512, 0.0);
    let stats = Standardizer::fit(&reference, 512, 1e-6)?;
    let vm = VarMap::new();
    let vae = Vae::new(&vm, &vae_cfg(d), stats, 0, &Device::Cpu)?;
    train_vae(&vm, &vae, &reference, 512, 50)?;
    let q = f.sample(&mut rng, 300, 0.5);
    let a = vae.score(&q, 300)?;
    let b = vae.score(&q, 300)?;
    assert_eq!(a, b, "same seed, same scores");
    let c = vae.score_with(&q, 300, 16, 1)?;
    assert_ne!(a, c, "another seed draws other latents");
    let rel = a
        .iter()
        .zip(&c)
        .map(|(x, y)| (x - y).abs() / x.abs())
        .fold(0.0, f64::max);
    assert!(
        rel < 0.2,
        "the seed moves scores only by Monte-Carlo noise: {rel}"
    );
    // Common random numbers: a row scores the same alone as in a batch
    // (up to matmul round-off), including across the scoring chunks.
    for i in [0, 7, 299] {
        let alone = vae.score(&q[i * d..(i + 1) * d], 1)?[0];
        assert!(
            (alone - a[i]).abs() <= 1e-5 * a[i].abs().max(1.0),
            "row {i}: {alone} vs {}",
            a[i]
        );
    }
    // Save → load gives identical scores.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("vae.safetensors");
    vae.save(&vm, &path)?;
    let mut vm2 = VarMap::new();
    let vae2 = Vae::load(&mut vm2, vae.config(), &path, &Device::Cpu)?;
    assert_eq!(vae2.standardizer(), vae.standardizer());
    assert_eq!(vae2.score(&q, 300)?, a);
    Ok(())
}

#[test]
fn vae_bad_input_is_an_error_and_the_standardizer_is_exact() -> Result<()> {
    // Standardizer: population statistics; constant dims get std 1.
    let x = [1.0f32, 5.0, 3.0, 5.0, 5.0, 5.0];
    let s = Standardizer::fit(&x, 3, 1e-6)?;
    assert_eq!(s.mean, vec![3.0, 5.0]);
    assert!((s.std[0] - (8.0f64 / 3.0).sqrt()).abs() < 1e-12);
    assert_eq!(s.std[1], 1.0);
    assert!(Standardizer::fit(&x, 4, 1e-6).is_err());
    assert!(Standardizer::fit(&[], 0, 1e-6).is_err());
    assert!(Standardizer::fit(&[1.0, f32::NAN], 1, 1e-6).is_err());

    let cfg = VaeConfig {
        input_dim: 2,
        hidden: vec![4],
        latent_dim: 2,
        ..VaeConfig::default()
    };
    let vae = Vae::new(&VarMap::new(), &cfg, s.clone(), 0, &Device::Cpu)?;
    assert!(
        vae.score(&[0.0; 5], 2).is_err(),
        "5 values are not 2 rows of 2"
    );
    assert!(vae.score(&[0.0, f32::INFINITY], 1).is_err());
    assert!(vae.score_with(&[0.0, 0.0], 1, 0, 0).is_err());
    assert_eq!(vae.score(&[], 0)?, Vec::<f64>::new());
    let bad = VaeConfig {
        input_dim: 3,
        ..cfg.clone()
    };
    assert!(
        Vae::new(&VarMap::new(), &bad, s, 0, &Device::Cpu).is_err(),
        "stats of another width"
    );
    let x = Tensor::zeros((2, 3), DType::F32, &Device::Cpu)?;
    assert!(vae.loss(&x, &mut ChaCha8Rng::seed_from_u64(0)).is_err());
    assert!(
        vae.neg_elbo(
            &Tensor::zeros((2, 2), DType::F32, &Device::Cpu)?,
            &Tensor::zeros((1, 3, 2), DType::F32, &Device::Cpu)?
        )
        .is_err()
    );

    // The config deserialises with defaults; the paper's and the benchmark's
    // sizes.
    let parsed: VaeConfig =
        serde_json::from_str(r#"{"input_dim": 64, "hidden": [32], "latent_dim": 8}"#).unwrap();
    assert_eq!(parsed, VaeConfig::benchmark());
    let paper = VaeConfig::default();
    assert_eq!(
        (
            paper.input_dim,
            paper.hidden.as_slice(),
            paper.latent_dim,
            paper.score_samples
        ),
        (1152, &[512, 256][..], 64, 16)
    );
    let vm = VarMap::new();
    let stats = Standardizer {
        mean: vec![0.0; 1152],
        std: vec![1.0; 1152],
    };
    let big = Vae::new(&vm, &paper, stats, 0, &Device::Cpu)?;
    let row: Vec<f32> = (0..1152).map(|i| (i as f32 * 0.01).sin()).collect();
    assert!(big.score(&row, 1)?[0].is_finite());
    Ok(())
}

// ---------------------------------------------------------------------------
// Action-chunk variance
// ---------------------------------------------------------------------------

fn tiny_policy() -> PolicyConfig {
    PolicyConfig {
        vision: VitConfig {
            image_size: 16,
            patch_size: 8,
            hidden_size: 32,
            num_hidden_layers: 1,
            num_attention_heads: 2,
            intermediate_size: 64,
            ..VitConfig::default()
        },
        cameras: 2,
        width: 32,
        expert_width: 24,
        layers: 2,
        heads: 2,
        head_dim: 8,
        mlp: 64,
        expert_mlp: 48,
        vocab_size: 32,
        max_prompt_len: 7,
        state_dim: 2,
        action_dim: 3,
        action_horizon: 4,
        eps: 1e-6,
        ..PolicyConfig::default()
    }
}

fn obs_batch(cfg: &PolicyConfig, prompts: &[String], seed: u64) -> Result<ObsBatch> {
    let dev = Device::Cpu;
    let b = prompts.len();
    let s = cfg.image_size();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let images: Vec<f32> = (0..b * cfg.cameras * 3 * s * s)
        .map(|_| rng.random::<f32>() * 2.0 - 1.0)
        .collect();
    let state = sample_noise(&mut rng, b, 1, cfg.state_dim, &dev)?.reshape((b, cfg.state_dim))?;
    let tok = WordTokenizer::build(["push the red block", "pick the cube"], cfg.max_prompt_len);
    let (mut ids, mut mask) = (Vec::new(), Vec::new());
    for p in prompts {
        let (i, m) = tok.encode(p).unwrap();
        ids.extend(i);
        mask.extend(m);
    }
    Ok(ObsBatch {
        images: Some(Tensor::from_vec(images, (b, cfg.cameras, 3, s, s), &dev)?),
        image_tokens: None,
        state,
        tokens: Tensor::from_vec(ids, (b, cfg.max_prompt_len), &dev)?,
        token_mask: Tensor::from_vec(mask, (b, cfg.max_prompt_len), &dev)?,
    })
}

/// MiniPi05 that ignores the noise it is given (always starts from zeros):
/// its samples do not depend on the noise.
struct IgnoresNoise(MiniPi05);

impl FlowPolicy for IgnoresNoise {
    fn action_horizon(&self) -> usize {
        self.0.action_horizon()
    }
    fn action_dim(&self) -> usize {
        self.0.action_dim()
    }
    fn sample_actions(&self, cond: &ObsBatch, noise: &Tensor, opts: &SampleOpts) -> Result<Tensor> {
        self.0.sample_actions(cond, &noise.zeros_like()?, opts)
    }
}

/// A "policy" whose chunk is `c · noise + f(state)`: its spread across
/// samples is exactly `c` times the noise's.
struct ScaledNoise(f64);

impl FlowPolicy for ScaledNoise {
    fn action_horizon(&self) -> usize {
        4
    }
    fn action_dim(&self) -> usize {
        3
    }
    fn sample_actions(&self, cond: &ObsBatch, noise: &Tensor, opts: &SampleOpts) -> Result<Tensor> {
        // No prefix cache: the observations repeated, one row per sample.
        let cond = repeat_obs(cond, opts.times)?;
        let offset = cond.state.sum_keepdim(1)?.unsqueeze(2)?; // (times·B, 1, 1)
        (noise * self.0)?.broadcast_add(&offset)
    }
}

#[test]
fn variance_is_zero_when_samples_ignore_the_noise() -> Result<()> {
    let cfg = tiny_policy();
    let vm = VarMap::new();
    let policy = IgnoresNoise(MiniPi05::new(&vm, &cfg, 0, &Device::Cpu)?);
    let prompts: Vec<String> = vec![
        "push the red block".into(),
        "pick the cube".into(),
        "push the cube".into(),
    ];
    let obs = obs_batch(&cfg, &prompts, 1)?;
    for reduction in [Reduction::Std, Reduction::Var] {
        let det = ChunkVariance::new(VarianceConfig {
            reduction,
            ..VarianceConfig::default()
        })?;
        let s = det.score(&policy, &obs, None)?;
        assert_eq!(s.len(), 3);
        // Identical rows of one batch may differ by matmul round-off only.
        assert!(
            s.iter().all(|&v| (0.0..1e-6).contains(&v)),
            "{reduction:?}: {s:?}"
        );
    }
    let exact =
        ChunkVariance::new(VarianceConfig::default())?.score(&ScaledNoise(0.0), &obs, None)?;
    assert_eq!(exact, vec![0.0; 3]);
    Ok(())
}

#[test]
fn variance_scales_with_the_noise_and_the_reductions_agree() -> Result<()> {
    let cfg = tiny_policy();
    let obs = obs_batch(
        &cfg,
        &[
            "pick the cube".to_string(),
            "push the red block".to_string(),
        ],
        2,
    )?;
    let std = ChunkVariance::new(VarianceConfig::default())?;
    let var = ChunkVariance::new(VarianceConfig {
        reduction: Reduction::Var,
        ..VarianceConfig::default()
    })?;
    let s1 = std.score(&ScaledNoise(1.0), &obs, None)?;
    let s2 = std.score(&ScaledNoise(2.0), &obs, None)?;
    let v1 = var.score(&ScaledNoise(1.0), &obs, None)?;
    // Common random numbers: every observation sees the same noises, and the
    // state offset does not change the spread.
    assert!((s1[0] - s1[1]).abs() < 1e-5, "{s1:?}");
    for i in 0..2 {
        assert!(
            (s2[i] - 2.0 * s1[i]).abs() < 1e-5,
            "std is scale-equivariant: {s2:?} vs {s1:?}"
        );
        // The sample std of N(0, 1) noise, averaged over 12 entries.
        assert!((0.75..1.25).contains(&s1[i]), "std score {}", s1[i]);
        assert!((0.5..1.6).contains(&v1[i]), "var score {}", v1[i]);
        assert!(v1[i] >= s1[i] * s1[i], "mean(var) ≥ mean(std)² (Jensen)");
    }
    Ok(())
}

#[test]
fn variance_of_minipi05_is_positive_sensible_and_seeded() -> Result<()> {
    let cfg = tiny_policy();
    let vm = VarMap::new();
    let policy = MiniPi05::new(&vm, &cfg, 0, &Device::Cpu)?;
    let task = "push the red block";
    // At init the expert's adaRMS gates are zero, so the velocity ignores
    // the prefix and every observation gets the same score (shared noises):
    let at_init = {
        let obs = obs_batch(&cfg, &[task.to_string(), "pick the cube".to_string()], 5)?;
        ChunkVariance::new(VarianceConfig::default())?.score(&policy, &obs, None)?
    };
    assert_eq!(at_init[0], at_init[1]);
    assert!((0.2..5.0).contains(&at_init[0]), "{at_init:?}");
    // one optimizer step (as training does) makes the gates and the context live.
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    let warm = obs_batch(&cfg, &[task.to_string(), "pick the cube".to_string()], 7)?;
    let actions = sample_noise(
        &mut rng,
        2,
        cfg.action_horizon,
        cfg.action_dim,
        &Device::Cpu,
    )?;
    let (noise, t) = flow_inputs(
        &mut rng,
        2,
        cfg.action_horizon,
        cfg.action_dim,
        &Device::Cpu,
    )?;
    let mut opt = candle_nn::AdamW::new_lr(vm.all_vars(), 1e-2)?;
    opt.backward_step(&policy.loss(&warm, &actions, &noise, &t)?)?;
    let prompts: Vec<String> = vec![
        prompt(task, Some(AdvantageLabel::Positive)),
        prompt("pick the cube", Some(AdvantageLabel::Positive)),
    ];
    let cond = obs_batch(&cfg, &prompts, 3)?;
    let uncond = obs_batch(&cfg, &[task.to_string(), "pick the cube".to_string()], 3)?;
    let det = ChunkVariance::new(VarianceConfig::default())?;
    let start = Instant::now();
    let a = det.score(&policy, &cond, None)?;
    let ms = start.elapsed().as_secs_f64() * 1e3;
    let b = det.score(&policy, &cond, None)?;
    assert_eq!(a, b, "same seed, same scores");
    let other = ChunkVariance::new(VarianceConfig {
        seed: 1,
        ..VarianceConfig::default()
    })?
    .score(&policy, &cond, None)?;
    assert_ne!(a, other);
    // At init the velocity is small, so the chunks stay close to their
    // noises: the spread is of the order of the noise's (≈ 1).
    for s in a.iter().chain(&other) {
        assert!(s.is_finite() && (0.2..5.0).contains(s), "score {s}");
    }
    assert_ne!(a[0], a[1], "the context now changes the spread");
    // Grouping (max_batch) and batch composition do not change a score.
    let small = ChunkVariance::new(VarianceConfig {
        max_batch: 16,
        ..VarianceConfig::default()
    })?;
    let g = small.score(&policy, &cond, None)?;
    assert!(
        a.iter()
            .zip(&g)
            .all(|(x, y)| (x - y).abs() < 1e-5 * x.abs()),
        "{a:?} vs {g:?}"
    );
    // Guidance runs both branches; the paper's N = 16 and the code's N = 8.
    let guided = ChunkVariance::new(VarianceConfig {
        guidance: 2.0,
        ..VarianceConfig::default()
    })?
    .score(&policy, &cond, Some(&uncond))?;
    assert!(
        guided.iter().all(|s| s.is_finite() && *s > 0.0),
        "{guided:?}"
    );
    let eight = ChunkVariance::new(VarianceConfig {
        samples: 8,
        ..VarianceConfig::default()
    })?
    .score(&policy, &cond, None)?;
    assert!(eight.iter().all(|s| s.is_finite() && *s > 0.0));
    eprintln!(
        "chunk variance: MiniPi05 at init {at_init:?}; after one step, 2 obs × 16 samples × 10 steps in {ms:.1} ms: std {a:?} (seed 1: {other:?}), w = 2: {guided:?}, N = 8: {eight:?}"
    );

    // Bad settings and batches are errors.
    assert!(
        ChunkVariance::new(VarianceConfig {
            samples: 1,
            ..VarianceConfig::default()
        })
        .is_err()
    );
    assert!(
        ChunkVariance::new(VarianceConfig {
            steps: 0,
            ..VarianceConfig::default()
        })
        .is_err()
    );
    let one = obs_batch(&cfg, &[task.to_string()], 4)?;
    assert!(
        det.score(&policy, &cond, Some(&one)).is_err(),
        "uncond batch of another size"
    );
    let parsed: VarianceConfig =
        serde_json::from_str(r#"{"samples": 8, "reduction": "Var"}"#).unwrap();
    assert_eq!(
        parsed,
        VarianceConfig {
            samples: 8,
            reduction: Reduction::Var,
            ..VarianceConfig::default()
        }
    );
    Ok(())
}
