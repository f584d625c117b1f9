//! Steps 2–4 of DistAL on a deployment dataset: per-frame rewards (DistAL's
//! kNN distance or RECAP's binary reward), normalised returns, a
//! distributional value net fitted to them, Monte-Carlo advantages and the
//! per-task 30%-positive labels.

use anyhow::{Result, bail};
use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use distal_core::advantage::{AdvantageKind, AdvantageLabels};
use distal_core::bins::TargetKind;
use distal_core::returns::{ReturnConfig, Returns};
use distal_nn::tokenizer::WordTokenizer;
use distal_nn::train::{StepStats, TrainConfig, Trainer};
use distal_nn::traits::ValueModel;
use distal_nn::value::{ValueConfig, ValueNet};
use distal_nn::value_vlm::VlmValueConfig;
use distal_nn::value_vlm::VlmValueNet;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::frames::FrameStore;
use super::policy_train::{TokenCache, frame_batch};
use super::rewards::{RewardRun, RewardSource, advantage_labels, frame_rewards};

/// Settings of the value stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ValueStageConfig {
    /// The value net.
    pub net: ValueConfig,
    /// Its training.
    pub train: TrainConfig,
    /// Target distribution over the bins (the paper: one-hot).
    pub targets: TargetKind,
    /// Return normalisation.
    pub returns: ReturnConfig,
    /// Advantage estimator (the paper: Monte-Carlo).
    pub advantage: AdvantageKind,
    /// Per-task percentile of the threshold (70 → 30% positive).
    pub percentile: f64,
    /// The held-out split and early stopping (the authors' `train_value.py`).
    pub validation: ValidationConfig,
    /// What the benchmark's value net (`net`) sees of the images.
    pub encoder: ValueEncoder,
    /// The paper's value net (SigLIP → Gemma3 → MLP head, its own vision
    /// tower on the raw images) instead of the benchmark's `net`. Its model
    /// sizes come from here; `cameras`, `state_dim`, `max_prompt_len`,
    /// `vision.image_size` and `num_bins` are set from the data and `net`.
    pub vlm: Option<VlmValueConfig>,
}

impl Default for ValueStageConfig {
    fn default() -> Self {
        Self {
            net: ValueConfig::default(),
            train: TrainConfig {
                steps: 300,
                batch_size: 64,
                lr: 1e-3,
                warmup_steps: 20,
                ..TrainConfig::default()
            },
            targets: TargetKind::OneHot,
            returns: ReturnConfig::default(),
            advantage: AdvantageKind::MonteCarlo,
            percentile: 70.0,
            validation: ValidationConfig::default(),
            encoder: ValueEncoder::default(),
            vlm: None,
        }
    }
}

/// What the benchmark's value net sees of the images.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ValueEncoder {
    /// Its own vision tower, trainable with the rest of the net and
    /// initialised from the base policy's tower: the paper's value net has
    /// its own SigLIP, separate from the policy's, and both start from the
    /// same pretrained weights. The policy's tower is not changed, and the
    /// value net never reads the frozen features the DistAL reward is
    /// computed from.
    #[default]
    OwnFromPolicy,
    /// Its own vision tower, trainable, freshly initialised.
    OwnFresh,
    /// The base policy's frozen tower tokens, cached: cheaper, but these are
    /// the features the DistAL reward is computed from, so the value net
    /// then reads the reward's own input. A diagnostic, not the paper's
    /// setup.
    PolicyTokens,
}

impl ValueEncoder {
    /// Whether the net runs a tower of its own on the images.
    pub fn is_own(self) -> bool {
        !matches!(self, ValueEncoder::PolicyTokens)
    }
}

/// The base policy, as the value stage uses it: its tower's configuration
/// and variables (to initialise the value net's own tower from) and the
/// cached tokens of its frozen tower ([`ValueEncoder::PolicyTokens`]).
#[derive(Clone, Copy)]
pub struct ValueInputs<'a> {
    /// The base policy's configuration.
    pub policy: &'a distal_nn::mini_pi05::PolicyConfig,
    /// The base policy's variables.
    pub varmap: &'a VarMap,
    /// The frozen tower's tokens of the deployment frames.
    pub cache: &'a TokenCache,
}

/// Copies the base policy's tower variables (`vision.*`) into the value
/// net's own tower (the same names); a variable missing on either side or
/// of another shape is an error naming it.
fn init_tower_from_policy(value: &VarMap, policy: &VarMap) -> Result<usize> {
    let dst = value
        .data()
        .lock()
        .expect("the varmap lock is not poisoned");
    let src = policy
        .data()
        .lock()
        .expect("the varmap lock is not poisoned");
    let mut n = 0;
    for (name, var) in dst.iter().filter(|(k, _)| k.starts_with("vision.")) {
        let Some(from) = src.get(name) else {
            bail!(
                "value.encoder = own_from_policy: the base policy has no tower variable `{name}`"
            );
        };
        if from.shape() != var.shape() {
            bail!(
                "value.encoder = own_from_policy: the base policy's `{name}` is {:?}, the value net's tower needs {:?}",
                from.dims(),
                var.dims()
            );
        }
        var.set(&from.as_tensor().copy()?)?;
        n += 1;
    }
    Ok(n)
}

/// The value net's held-out episodes and early stopping, as the authors'
/// `train_value.py` has them: a stratified episode-level split, the
/// validation MAE every `every` steps, training stopped after `patience`
/// evaluations without an improvement of `min_delta`, and the advantages
/// computed with the best evaluation's weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ValidationConfig {
    /// Fraction of the episodes of each outcome (success, failure) held out;
    /// 0 trains on every episode, without early stopping.
    pub fraction: f64,
    /// Validation every this many optimizer steps (and after the last).
    pub every: usize,
    /// Evaluations without an improvement before training stops.
    pub patience: usize,
    /// The smallest decrease of the validation MAE that counts.
    pub min_delta: f64,
    /// Seed of the split (with the run's seed).
    pub seed: u64,
}

impl Default for ValidationConfig {
    fn default() -> Self {
        Self {
            fraction: 0.1,
            every: 100,
            patience: 20,
            min_delta: 0.001,
            seed: 0,
        }
    }
}

/// What the validation measured.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ValidationRun {
    /// Episodes trained on and held out.
    pub train_episodes: usize,
    /// Held-out episodes.
    pub val_episodes: usize,
    /// `(step, validation MAE, validation cross-entropy)` at every
    /// evaluation.
    pub curve: Vec<(usize, f64, f64)>,
    /// The step whose weights were kept.
    pub best_step: usize,
    /// Validation MAE of the kept weights.
    pub val_mae: f64,
    /// Validation cross-entropy of the kept weights.
    pub val_loss: f64,
    /// Training-episode MAE of the kept weights.
    pub train_mae: f64,
    /// Training-episode cross-entropy of the kept weights.
    #[serde(default)]
    pub train_loss: f64,
    /// Validation MAE of the constant prediction by the mean training
    /// return (what a value net has to beat).
    pub mean_baseline_mae: f64,
    /// Whether training stopped before `steps` for want of improvement.
    pub stopped_early: bool,
}

/// Episode indices held out: `fraction` of each outcome class (rounded,
/// at least one of a class that has two or more, never all of it), drawn
/// with `seed`; sorted.
pub fn stratified_split(success: &[bool], fraction: f64, seed: u64) -> Vec<usize> {
    if fraction <= 0.0 {
        return Vec::new();
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut held = Vec::new();
    for class in [true, false] {
        let mut eps: Vec<usize> = (0..success.len())
            .filter(|&e| success[e] == class)
            .collect();
        if eps.len() < 2 {
            continue;
        }
        eps.shuffle(&mut rng);
        let k = ((eps.len() as f64 * fraction).round() as usize).clamp(1, eps.len() - 1);
        held.extend_from_slice(&eps[..k]);
    }
    held.sort_unstable();
    held
}

/// Everything the labels stage computed, per frame.
pub struct LabelRun {
    /// Rewards (after shaping and the terminal rule).
    pub rewards: Vec<f64>,
    /// Normalised returns in [-1, 0].
    pub returns: Returns,
    /// The value net's expected values.
    pub values: Vec<f64>,
    /// Advantages.
    pub advantages: Vec<f64>,
    /// Labels and their per-task summary.
    pub labels: AdvantageLabels,
    /// Value-net training losses.
    pub losses: Vec<f64>,
    /// The held-out split and early stopping (None with `fraction` 0).
    pub validation: Option<ValidationRun>,
}

/// Per-episode task ids (position of the task in `distal_sim::TaskKind::ALL`).
pub fn episode_tasks(store: &FrameStore) -> Vec<usize> {
    store
        .episodes
        .iter()
        .map(|e| {
            distal_sim::TaskKind::ALL
                .iter()
                .position(|t| t.name() == e.task_kind)
                .unwrap_or(usize::MAX)
        })
        .collect()
}

/// The whole labels chain on a deployment set: rewards → returns → value
/// net → advantages → labels (the threshold step alone is
/// [`advantage_labels`]).
pub fn label_deployment(
    store: &FrameStore,
    inputs: ValueInputs<'_>,
    tok: &WordTokenizer,
    source: &RewardSource,
    cfg: &ValueStageConfig,
    on_step: &mut dyn FnMut(&StepStats),
) -> Result<LabelRun> {
    let layout = &store.layout;
    let success: Vec<bool> = store.episodes.iter().map(|e| e.success).collect();
    let tasks = episode_tasks(store);
    if tasks.contains(&usize::MAX) {
        bail!("an episode's task is not one of the benchmark's tasks");
    }
    let RewardRun {
        rewards, returns, ..
    } = frame_rewards(source, layout, &success, &tasks, &cfg.returns)?;

    // The benchmark's value net runs its own tower on the images (or, as a
    // diagnostic, reads the frozen policy tower's tokens), the instruction
    // and the state; the paper's (VLM) net runs its own tower on the images.
    let dev = Device::Cpu;
    let varmap = VarMap::new();
    let (net, freeze, cameras, cache): (Box<dyn ValueModel + Sync>, Vec<&str>, usize, _) =
        match &cfg.vlm {
            None if cfg.encoder.is_own() => {
                let p = inputs.policy;
                if p.encoder != distal_nn::mini_pi05::EncoderKind::Vit {
                    bail!(
                        "value.encoder = {:?} gives the value net a ViT tower like the policy's; \
                         this policy's encoder is not a ViT (set value.encoder = \"policy_tokens\")",
                        cfg.encoder
                    );
                }
                let net_cfg = cfg.net.clone().with_tower(p.vision.clone(), p.cameras);
                let net = ValueNet::new(&varmap, &net_cfg, cfg.train.seed, &dev)?;
                if cfg.encoder == ValueEncoder::OwnFromPolicy {
                    init_tower_from_policy(&varmap, inputs.varmap)?;
                }
                (Box::new(net), Vec::new(), p.cameras, None)
            }
            None => (
                Box::new(ValueNet::new(&varmap, &cfg.net, cfg.train.seed, &dev)?),
                Vec::new(),
                1,
                Some(inputs.cache),
            ),
            Some(v) => {
                let mut v = v.clone();
                v.cameras = v.cameras.clamp(1, store.cameras);
                v.state_dim = cfg.net.state_dim;
                v.max_prompt_len = tok.max_len;
                v.vision.image_size = store.size;
                v.num_bins = cfg.net.num_bins;
                if v.text.vocab_size < tok.len() {
                    bail!(
                        "value.vlm.text.vocab_size {} is smaller than the benchmark's vocabulary ({})",
                        v.text.vocab_size,
                        tok.len()
                    );
                }
                let net = VlmValueNet::new(&varmap, &v, cfg.train.seed, &dev)?;
                let freeze = net.freeze_prefixes();
                (Box::new(net), freeze, v.cameras, None)
            }
        };
    let n = store.len();
    let targets = net.targets(&returns.returns, cfg.targets)?;
    let prompts = store.frame_prompts();
    let vcfg = &cfg.validation;
    let held = stratified_split(&success, vcfg.fraction, vcfg.seed ^ cfg.train.seed);
    let ep_of = layout.episode_of_frames();
    let is_held: Vec<bool> = {
        let mut v = vec![false; store.episodes.len()];
        for &e in &held {
            v[e] = true;
        }
        v
    };
    let (train_frames, val_frames): (Vec<usize>, Vec<usize>) =
        (0..n).partition(|&f| !is_held[ep_of[f]]);
    // Expected values of `frames` under the current weights.
    let predict = |frames: &[usize]| -> Result<Vec<f64>> {
        Ok(super::par::map_chunks(
            frames.len(),
            256,
            |r| {
                let batch: Vec<usize> = r.map(|i| frames[i]).collect();
                let p: Vec<String> = batch.iter().map(|&f| prompts[f].clone()).collect();
                let obs = frame_batch(store, &batch, cameras, &p, tok, cache)?;
                Ok(net.expected_values(&obs)?)
            },
            &|_| {},
        )?
        .into_iter()
        .flatten()
        .map(f64::from)
        .collect())
    };
    let mae = |frames: &[usize], values: &[f64]| -> f64 {
        frames
            .iter()
            .zip(values)
            .map(|(&f, v)| (v - returns.returns[f]).abs())
            .sum::<f64>()
            / frames.len().max(1) as f64
    };
    let mut trainer = Trainer::new(&varmap, cfg.train.clone(), &freeze, train_frames.len())?;
    let loss_of = |frames: &[usize]| -> candle_core::Result<Tensor> {
        let err = |e: anyhow::Error| candle_core::Error::Msg(format!("{e:#}"));
        let p: Vec<String> = frames.iter().map(|&f| prompts[f].clone()).collect();
        let obs = frame_batch(store, frames, cameras, &p, tok, cache).map_err(err)?;
        let idx = Tensor::from_vec(
            frames.iter().map(|&f| f as u32).collect::<Vec<_>>(),
            frames.len(),
            &dev,
        )?;
        net.loss(&obs, &targets.index_select(&idx, 0)?)
    };
    let loss_fn = |batch: &[usize], _rng: &mut ChaCha8Rng| -> candle_core::Result<Tensor> {
        let frames: Vec<usize> = batch.iter().map(|&i| train_frames[i]).collect();
        loss_of(&frames)
    };
    let validation = if val_frames.is_empty() {
        trainer.run(cfg.train.steps, loss_fn, on_step)?;
        if trainer.ema().is_some() {
            trainer.swap_ema()?;
        }
        None
    } else {
        // The mean loss over `frames`, in chunks of at most 256 frames.
        let mean_loss = |frames: &[usize]| -> Result<f64> {
            let mut sum = 0.0;
            for c in frames.chunks(256) {
                sum += f64::from(loss_of(c)?.to_scalar::<f32>()?) * c.len() as f64;
            }
            Ok(sum / frames.len().max(1) as f64)
        };
        let val_loss = || mean_loss(&val_frames);
        let every = vcfg.every.max(1);
        let mut curve = Vec::new();
        // (validation MAE, step, validation loss, weights) of the best evaluation.
        let mut best: Option<(f64, usize, f64, Weights)> = None;
        let mut since = 0;
        let mut stopped_early = false;
        while trainer.step_count() < cfg.train.steps {
            let stats = trainer.step(loss_fn)?;
            on_step(&stats);
            let t = trainer.step_count();
            if t % every != 0 && t != cfg.train.steps {
                continue;
            }
            let ema = trainer.ema().is_some();
            if ema {
                trainer.swap_ema()?;
            }
            let m = mae(&val_frames, &predict(&val_frames)?);
            let l = val_loss()?;
            curve.push((t, m, l));
            let better = best.as_ref().is_none_or(|(b, ..)| m < b - vcfg.min_delta);
            if better {
                best = Some((m, t, l, snapshot(&varmap)?));
                since = 0;
            } else {
                since += 1;
            }
            if ema {
                trainer.swap_ema()?;
            }
            if since >= vcfg.patience && t < cfg.train.steps {
                stopped_early = true;
                break;
            }
        }
        let (val_mae, best_step, val_loss, weights) =
            best.expect("the last step is always evaluated");
        restore(&varmap, &weights)?;
        let train_mean = train_frames
            .iter()
            .map(|&f| returns.returns[f])
            .sum::<f64>()
            / train_frames.len().max(1) as f64;
        let baseline = vec![train_mean; val_frames.len()];
        Some(ValidationRun {
            train_episodes: store.episodes.len() - held.len(),
            val_episodes: held.len(),
            curve,
            best_step,
            val_mae,
            val_loss,
            train_mae: mae(&train_frames, &predict(&train_frames)?),
            train_loss: mean_loss(&train_frames)?,
            mean_baseline_mae: mae(&val_frames, &baseline),
            stopped_early,
        })
    };
    let losses = trainer.losses().to_vec();
    let all: Vec<usize> = (0..n).collect();
    let values = predict(&all)?;
    let (adv, labels) = advantage_labels(
        &returns,
        &values,
        layout,
        &tasks,
        cfg.advantage,
        cfg.percentile,
    )?;
    Ok(LabelRun {
        rewards,
        returns,
        values,
        advantages: adv,
        labels,
        losses,
        validation,
    })
}

/// Named copies of a varmap's variables.
type Weights = Vec<(String, Tensor)>;

/// A copy of every variable of `varmap`.
fn snapshot(varmap: &VarMap) -> Result<Weights> {
    let data = varmap
        .data()
        .lock()
        .expect("the varmap lock is not poisoned");
    data.iter()
        .map(|(k, v)| Ok((k.clone(), v.as_tensor().copy()?)))
        .collect()
}

/// Puts `weights` (from [`snapshot`]) back into `varmap`.
fn restore(varmap: &VarMap, weights: &[(String, Tensor)]) -> Result<()> {
    let data = varmap
        .data()
        .lock()
        .expect("the varmap lock is not poisoned");
    for (k, t) in weights {
        if let Some(v) = data.get(k) {
            v.set(t)?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_own_tower_starts_from_the_policy_tower_and_is_a_copy() {
        use distal_nn::mini_pi05::{MiniPi05, PolicyConfig};
        let dev = Device::Cpu;
        let pcfg = PolicyConfig::default();
        let pvm = VarMap::new();
        MiniPi05::new(&pvm, &pcfg, 1, &dev).unwrap();
        let vcfg = ValueConfig::for_policy(&pcfg).with_tower(pcfg.vision.clone(), pcfg.cameras);
        let vvm = VarMap::new();
        ValueNet::new(&vvm, &vcfg, 2, &dev).unwrap();
        let n = init_tower_from_policy(&vvm, &pvm).unwrap();
        let get = |vm: &VarMap, k: &str| {
            vm.data().lock().unwrap()[k]
                .as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        };
        let names: Vec<String> = vvm
            .data()
            .lock()
            .unwrap()
            .keys()
            .filter(|k| k.starts_with("vision."))
            .cloned()
            .collect();
        assert_eq!(n, names.len());
        assert!(n > 10);
        for k in &names {
            assert_eq!(get(&vvm, k), get(&pvm, k), "{k}");
        }
        // A copy: changing the value net's tower leaves the policy's alone.
        let k = &names[0];
        let v = vvm.data().lock().unwrap()[k].clone();
        v.set(&(v.as_tensor().ones_like().unwrap() * 0.5).unwrap())
            .unwrap();
        assert_ne!(get(&vvm, k), get(&pvm, k));
        // A tower of another size is an error naming the variable.
        let mut wide = pcfg.vision.clone();
        wide.hidden_size *= 2;
        wide.intermediate_size *= 2;
        let other = VarMap::new();
        ValueNet::new(
            &other,
            &ValueConfig::for_policy(&pcfg).with_tower(wide, pcfg.cameras),
            2,
            &dev,
        )
        .unwrap();
        let e = init_tower_from_policy(&other, &pvm)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("value.encoder = own_from_policy") && e.contains("vision."),
            "{e}"
        );
    }

    #[test]
    fn the_split_holds_out_a_fraction_of_each_outcome() {
        let success: Vec<bool> = (0..30).map(|e| e % 3 != 0).collect(); // 20 ok, 10 failed
        let held = stratified_split(&success, 0.1, 7);
        assert_eq!(held.iter().filter(|&&e| success[e]).count(), 2);
        assert_eq!(held.iter().filter(|&&e| !success[e]).count(), 1);
        assert!(held.windows(2).all(|w| w[0] < w[1]), "sorted, distinct");
        assert_eq!(held, stratified_split(&success, 0.1, 7), "deterministic");
        assert_ne!(held, stratified_split(&success, 0.1, 8), "seeded");
        assert!(stratified_split(&success, 0.0, 7).is_empty());
    }

    #[test]
    fn the_split_keeps_one_of_a_small_class_and_never_all_of_it() {
        // Two failures: one held out, one trained on; one failure: none
        // held out (it cannot be both).
        let two = [true, true, true, true, false, false];
        let held = stratified_split(&two, 0.1, 0);
        assert_eq!(held.iter().filter(|&&e| !two[e]).count(), 1);
        assert_eq!(held.iter().filter(|&&e| two[e]).count(), 1);
        let one = [true, true, true, false];
        let held = stratified_split(&one, 0.5, 0);
        assert!(held.iter().all(|&e| one[e]));
        assert_eq!(held.len(), 2);
        // Even a fraction of 1 leaves one episode of each class to train on.
        let held = stratified_split(&two, 1.0, 0);
        assert_eq!(held.len(), 4 - 1 + 2 - 1);
    }
}
