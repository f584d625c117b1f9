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
            vlm: None,
        }
    }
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
    cache: &TokenCache,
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

    // The benchmark's value net reads the frozen policy tower's tokens, the
    // instruction and the state; the paper's (VLM) net runs its own tower
    // on the images.
    let dev = Device::Cpu;
    let varmap = VarMap::new();
    let (net, freeze, cameras, cache): (Box<dyn ValueModel + Sync>, Vec<&str>, usize, _) =
        match &cfg.vlm {
            None => (
                Box::new(ValueNet::new(&varmap, &cfg.net, cfg.train.seed, &dev)?),
                Vec::new(),
                1,
                Some(cache),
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
    let mut trainer = Trainer::new(&varmap, cfg.train.clone(), &freeze, n)?;
    let loss_fn =
        |batch: &[usize], _rng: &mut rand_chacha::ChaCha8Rng| -> candle_core::Result<Tensor> {
            let err = |e: anyhow::Error| candle_core::Error::Msg(format!("{e:#}"));
            let p: Vec<String> = batch.iter().map(|&f| prompts[f].clone()).collect();
            let obs = frame_batch(store, batch, cameras, &p, tok, cache).map_err(err)?;
            let idx = Tensor::from_vec(
                batch.iter().map(|&f| f as u32).collect::<Vec<_>>(),
                batch.len(),
                &dev,
            )?;
            net.loss(&obs, &targets.index_select(&idx, 0)?)
        };
    trainer.run(cfg.train.steps, loss_fn, on_step)?;
    let losses = trainer.losses().to_vec();
    if trainer.ema().is_some() {
        trainer.swap_ema()?;
    }
    let values: Vec<f64> = super::par::map_chunks(
        n,
        256,
        |r| {
            let batch: Vec<usize> = r.collect();
            let p: Vec<String> = batch.iter().map(|&f| prompts[f].clone()).collect();
            let obs = frame_batch(store, &batch, cameras, &p, tok, cache)?;
            Ok(net.expected_values(&obs)?)
        },
        &|_| {},
    )?
    .into_iter()
    .flatten()
    .map(f64::from)
    .collect();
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
    })
}
