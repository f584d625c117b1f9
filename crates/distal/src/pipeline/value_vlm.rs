//! The paper's value net (SigLIP + Gemma3 + an MLP head over return bins,
//! [`distal_nn::value_vlm`]) on a LeRobot dataset: its TOML configuration
//! ([`ValueTrainConfig`]), reading the frames it sees (camera images resized
//! to the tower's input, the state, the prompt ids), training on a
//! per-frame table of returns or rewards ([`train`]) and predicting the
//! value of every frame ([`predict`]). `distal value` calls these.
//!
//! * [`train`] trains through the shared trainer with checkpoints under
//!   `DIR/checkpoints` (`resume` continues the newest bitwise) and writes
//!   `DIR/model.safetensors`, `DIR/value.json` and `DIR/train.json`.
//! * [`predict`] reads such a model directory and a dataset and writes a
//!   per-frame table (`index`, `episode_index`, `frame_index`, `value`),
//!   saving its progress every few episodes so that `resume` continues an
//!   interrupted run.
//!
//! See docs/VALUE.md.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use distal_core::EpisodeLayout;
use distal_core::bins::TargetKind;
use distal_core::returns::{ReturnConfig, normalised_returns};
use distal_data::{Dataset, TableColumn, write_frame_table};
use distal_nn::device::Compute;
use distal_nn::gguf::{GgufFile, SpmTokenizer};
use distal_nn::image::{resize_rgb8, rgb8_to_chw, to_tensor};
use distal_nn::obs::ObsBatch;
use distal_nn::tokenizer::WordTokenizer;
use distal_nn::train::{TrainConfig, Trainer, latest_checkpoint, save_varmap};
use distal_nn::traits::ValueModel;
use distal_nn::value_vlm::{VlmValueConfig, VlmValueNet, assign_pretrained};
use serde::{Deserialize, Serialize};

use crate::json::write_json;
use crate::progress;

/// Where the prompt's token ids come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TokenizerKind {
    /// The SentencePiece vocabulary of `[pretrained].gguf` (the default with
    /// a GGUF language model).
    Gguf,
    /// A word vocabulary built from the dataset's task strings (for a
    /// language model trained from scratch; the default without a GGUF).
    #[default]
    Word,
}

/// Pretrained weights to start from.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Pretrained {
    /// A Gemma3 GGUF file (e.g. Gemma 3 270M Q4_K_M): its config replaces
    /// `[net.text]`, its dequantised weights initialise the language model.
    pub gguf: Option<PathBuf>,
    /// A safetensors file with a SigLIP vision tower in Hugging Face names.
    pub siglip: Option<PathBuf>,
    /// The prefix of the tower's tensors in `siglip` (default
    /// `vision_model`; e.g. `paligemma_with_expert.paligemma.model.vision_tower.vision_model`
    /// for a pi0.5 checkpoint).
    pub siglip_prefix: Option<String>,
}

/// The TOML config of `distal value train`. Every field has a default;
/// unknown fields are an error.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ValueTrainConfig {
    /// The value net. `cameras` and `state_dim` are taken from the dataset.
    pub net: VlmValueConfig,
    /// Training (the paper: 20k steps, batch 64, lr 2.5e-5).
    pub train: TrainConfig,
    /// Target distribution over the bins (the paper: one-hot).
    pub targets: TargetKind,
    /// Return normalisation when the table holds rewards, not returns.
    pub returns: ReturnConfig,
    /// Camera features, in order (default: every camera of the dataset).
    pub cameras: Option<Vec<String>>,
    /// The state feature.
    pub state_key: String,
    /// The prompt's tokenizer (default: `gguf` with `[pretrained].gguf`,
    /// else `word`).
    pub tokenizer: Option<TokenizerKind>,
    /// Pretrained weights.
    pub pretrained: Pretrained,
}

impl Default for ValueTrainConfig {
    fn default() -> Self {
        Self {
            net: VlmValueConfig::default(),
            train: TrainConfig {
                steps: 20_000,
                batch_size: 64,
                lr: 2.5e-5,
                warmup_steps: 1000,
                checkpoint_every: Some(1000),
                keep_checkpoints: 2,
                ..TrainConfig::default()
            },
            targets: TargetKind::OneHot,
            returns: ReturnConfig::default(),
            cameras: None,
            state_key: "observation.state".into(),
            tokenizer: None,
            pretrained: Pretrained::default(),
        }
    }
}

/// What `predict` needs to rebuild the net: written to `DIR/value.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ValueModelSpec {
    /// The net, as trained.
    pub net: VlmValueConfig,
    /// Camera features, in order.
    pub cameras: Vec<String>,
    /// The state feature.
    pub state_key: String,
    /// The prompt's tokenizer.
    pub tokenizer: TokenizerKind,
    /// The GGUF whose vocabulary tokenizes prompts (with `tokenizer = gguf`).
    pub gguf: Option<PathBuf>,
    /// The word vocabulary (with `tokenizer = word`).
    pub words: Option<WordTokenizer>,
}

/// Prompt ids and masks from task strings.
enum Prompts {
    Spm(SpmTokenizer),
    Word(WordTokenizer),
}

impl Prompts {
    fn from_spec(spec: &ValueModelSpec) -> Result<Self> {
        Ok(match spec.tokenizer {
            TokenizerKind::Gguf => {
                let path = spec
                    .gguf
                    .as_ref()
                    .context("value.json: tokenizer `gguf` needs the `gguf` path")?;
                Prompts::Spm(GgufFile::open(path)?.tokenizer()?)
            }
            TokenizerKind::Word => Prompts::Word(
                spec.words
                    .clone()
                    .context("value.json: tokenizer `word` needs its `words` vocabulary")?,
            ),
        })
    }

    /// `(ids, mask)` padded to `len`; a prompt of more than `len` tokens is
    /// an error that names it (never cut silently).
    fn encode(&self, text: &str, len: usize) -> Result<(Vec<u32>, Vec<u8>)> {
        let (mut ids, mut mask) = match self {
            Prompts::Word(w) => w.encode(text)?,
            Prompts::Spm(t) => {
                let ids = t.encode(text);
                if ids.len() > len {
                    bail!(
                        "the prompt {text:?} is {} tokens, more than the value net's max_prompt_len of {len}",
                        ids.len()
                    );
                }
                let mask = vec![1u8; ids.len()];
                (ids, mask)
            }
        };
        ids.resize(len, 0);
        mask.resize(len, 0);
        Ok((ids, mask))
    }

    fn max_id(&self) -> usize {
        match self {
            Prompts::Word(w) => w.len(),
            Prompts::Spm(t) => t.vocab_size(),
        }
    }
}

/// The frames a value net reads, in memory: camera images resized to the
/// tower's input, the state, and each frame's prompt ids.
struct ValueFrames {
    /// `frames × cameras × size × size × 3` bytes.
    images: Vec<u8>,
    cameras: usize,
    size: usize,
    state: Vec<f32>,
    state_dim: usize,
    tokens: Vec<u32>,
    mask: Vec<u8>,
    prompt_len: usize,
    /// Dataset `index` of every frame.
    index: Vec<i64>,
    layout: EpisodeLayout,
    /// Task id of every episode (its first frame's `task_index`).
    episode_task: Vec<usize>,
}

impl ValueFrames {
    fn len(&self) -> usize {
        self.index.len()
    }

    fn batch(&self, frames: &[usize], dev: &Device) -> candle_core::Result<ObsBatch> {
        let b = frames.len();
        let (c, s, d, l) = (self.cameras, self.size, self.state_dim, self.prompt_len);
        let per = c * s * s * 3;
        let mut img = Vec::with_capacity(b * per);
        let (mut st, mut ids, mut mask) = (Vec::new(), Vec::new(), Vec::new());
        for &f in frames {
            img.extend(rgb8_to_chw(&self.images[f * per..(f + 1) * per], c, s));
            st.extend_from_slice(&self.state[f * d..(f + 1) * d]);
            ids.extend_from_slice(&self.tokens[f * l..(f + 1) * l]);
            mask.extend_from_slice(&self.mask[f * l..(f + 1) * l]);
        }
        Ok(ObsBatch {
            images: Some(to_tensor(img, b, c, s, dev)?),
            image_tokens: None,
            state: Tensor::from_vec(st, (b, d), dev)?,
            tokens: Tensor::from_vec(ids, (b, l), dev)?,
            token_mask: Tensor::from_vec(mask, (b, l), dev)?,
        })
    }
}

/// Checks that `ds` has the cameras and the state the net reads.
fn check_features(ds: &Dataset, cameras: &[String], state_key: &str) -> Result<usize> {
    let root = ds.root().display().to_string();
    let have: Vec<&str> = ds.cameras().iter().map(|f| f.name.as_str()).collect();
    for c in cameras {
        if !have.contains(&c.as_str()) {
            bail!("{root}: no camera `{c}` (the dataset's cameras: {have:?})");
        }
    }
    let state = ds.feature(state_key).with_context(|| {
        format!("{root}: no state feature `{state_key}` (set `state_key` in the config)")
    })?;
    match state.shape.as_slice() {
        [d] if *d > 0 => Ok(*d),
        s => bail!("{root}: `{state_key}` has shape {s:?}, not a vector"),
    }
}

/// Reads every frame of `ds` (episode by episode, with progress).
fn load_frames(
    ds: &Dataset,
    cameras: &[String],
    state_key: &str,
    size: usize,
    prompts: &Prompts,
    prompt_len: usize,
    episodes: std::ops::Range<usize>,
) -> Result<ValueFrames> {
    let state_dim = check_features(ds, cameras, state_key)?;
    let root = ds.root().display().to_string();
    let mut cols: Vec<&str> = cameras.iter().map(String::as_str).collect();
    cols.push(state_key);
    let mut out = ValueFrames {
        images: Vec::new(),
        cameras: cameras.len(),
        size,
        state: Vec::new(),
        state_dim,
        tokens: Vec::new(),
        mask: Vec::new(),
        prompt_len,
        index: Vec::new(),
        // Replaced by the episodes read, below.
        layout: EpisodeLayout::from_lengths(&[1])?,
        episode_task: Vec::new(),
    };
    let mut lengths = Vec::new();
    let pb = progress::bar(episodes.len() as u64, "reading");
    let mut prompt_cache: HashMap<i64, (Vec<u32>, Vec<u8>)> = HashMap::new();
    for e in episodes {
        let fr = ds
            .read_episode(e, Some(&cols))
            .with_context(|| format!("{root}: episode {e}"))?;
        let n = fr.len();
        lengths.push(n);
        out.episode_task
            .push(fr.task_index.first().copied().unwrap_or(0).max(0) as usize);
        let imgs: Vec<&[distal_data::RgbImage]> = cameras
            .iter()
            .map(|c| {
                fr.column(c)
                    .and_then(|col| col.as_images())
                    .with_context(|| format!("{root}: episode {e}: `{c}` holds no images"))
            })
            .collect::<Result<_>>()?;
        let st = fr
            .column(state_key)
            .and_then(|c| c.as_f32())
            .with_context(|| format!("{root}: episode {e}: `{state_key}` is not float32"))?;
        if st.len() != n * state_dim {
            bail!(
                "{root}: episode {e}: `{state_key}` has {} values for {n} frames",
                st.len()
            );
        }
        out.state.extend_from_slice(st);
        for t in 0..n {
            for cam in &imgs {
                let img = &cam[t];
                out.images.extend(resize_rgb8(
                    img.as_bytes(),
                    img.width() as usize,
                    img.height() as usize,
                    size,
                ));
            }
            let task = fr.task_index[t];
            let (ids, mask) = match prompt_cache.entry(task) {
                std::collections::hash_map::Entry::Occupied(e) => e.into_mut(),
                std::collections::hash_map::Entry::Vacant(e) => {
                    let text = ds.task(task).unwrap_or("");
                    e.insert(
                        prompts
                            .encode(text, prompt_len)
                            .with_context(|| format!("{}: task {task}", ds.root().display()))?,
                    )
                }
            };
            out.tokens.extend_from_slice(ids);
            out.mask.extend_from_slice(mask);
        }
        out.index.extend_from_slice(&fr.index);
        pb.inc(1);
    }
    pb.finish_and_clear();
    if lengths.is_empty() {
        bail!("{root}: no episodes to read");
    }
    out.layout = EpisodeLayout::from_lengths(&lengths)?;
    Ok(out)
}

/// The normalised return of every frame of `frames`, from the table at
/// `path`, checked against the dataset.
fn returns_for(
    path: &Path,
    ds: &Dataset,
    frames: &ValueFrames,
    cfg: &ReturnConfig,
) -> Result<Vec<f64>> {
    let table = distal_data::read_frame_table(path)?;
    let index = &table.index;
    let has = |c: &str| table.column_names().contains(&c);
    if !has("return") && !has("reward") {
        bail!(
            "{}: needs a `return` or a `reward` column (found {:?})",
            path.display(),
            table.column_names()
        );
    }
    let ret = if has("return") {
        Some(table.f64_column("return")?.to_vec())
    } else {
        None
    };
    let rew = if has("reward") {
        Some(table.f64_column("reward")?.to_vec())
    } else {
        None
    };
    let p = path.display();
    let root = ds.root().display();
    if index.len() != frames.len() {
        bail!(
            "{p} has {} rows, the dataset {root} has {} frames: the table must list every frame \
             of this dataset (is it for another dataset?)",
            index.len(),
            frames.len()
        );
    }
    if let Some(row) = (0..index.len()).find(|&i| index[i] != frames.index[i]) {
        bail!(
            "{p}: row {row} has index {}, but the dataset {root}'s frame {row} has index {}: \
             the table must list the dataset's frames in order",
            index[row],
            frames.index[row]
        );
    }
    if let Some(r) = ret {
        if let Some(i) = r
            .iter()
            .position(|g| !(g.is_finite() && (-1.0..=0.0).contains(g)))
        {
            bail!(
                "{p}: return {} at index {} is outside [-1, 0] (normalised returns)",
                r[i],
                index[i]
            );
        }
        return Ok(r);
    }
    let rew = rew.expect("a reward column");
    Ok(
        normalised_returns(&rew, &frames.layout, &frames.episode_task, cfg)
            .with_context(|| format!("{p}: returns of the `reward` column"))?
            .returns,
    )
}

/// The TOML config at `path` (unknown keys are an error), or the defaults.
pub fn read_config(path: Option<&Path>) -> Result<ValueTrainConfig> {
    let Some(path) = path else {
        return Ok(ValueTrainConfig::default());
    };
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("{}: cannot read", path.display()))?;
    toml::from_str(&text).with_context(|| format!("{}: invalid value config", path.display()))
}

/// What a training did.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainDone {
    /// Optimiser steps taken in all (a resumed run counts the earlier ones).
    pub steps: usize,
    /// Frames trained on.
    pub frames: usize,
}

/// Trains the value net of `cfg` on the frames of `dataset` against the
/// per-frame table `rewards` (a `return` column in [-1, 0], or a `reward`
/// column turned into normalised returns) and writes it to the directory
/// `out`; `resume` continues from the newest checkpoint under
/// `out/checkpoints` (without it, existing checkpoints are an error).
/// Messages go to `log`.
pub fn train(
    dataset: &Path,
    rewards: &Path,
    mut cfg: ValueTrainConfig,
    out: &Path,
    resume: bool,
    compute: &Compute,
    log: &dyn Fn(&str),
) -> Result<TrainDone> {
    let ds = Dataset::open(dataset)?;
    let cameras = match &cfg.cameras {
        Some(c) if c.is_empty() => bail!("config: `cameras` is empty"),
        Some(c) => c.clone(),
        None => ds.cameras().iter().map(|f| f.name.clone()).collect(),
    };
    if cameras.is_empty() {
        bail!("{}: the dataset has no cameras", dataset.display());
    }
    let gguf = match &cfg.pretrained.gguf {
        Some(p) => {
            let f = GgufFile::open(p)?;
            cfg.net.text = f.gemma3_config()?;
            Some(f)
        }
        None => None,
    };
    let kind = cfg.tokenizer.unwrap_or(if gguf.is_some() {
        TokenizerKind::Gguf
    } else {
        TokenizerKind::Word
    });
    let (prompts, words) = match kind {
        TokenizerKind::Gguf => {
            let f = gguf
                .as_ref()
                .context("config: `tokenizer = \"gguf\"` needs `[pretrained] gguf`")?;
            (Prompts::Spm(f.tokenizer()?), None)
        }
        TokenizerKind::Word => {
            let w = WordTokenizer::build(
                ds.tasks().iter().map(String::as_str),
                cfg.net.max_prompt_len,
            );
            (Prompts::Word(w.clone()), Some(w))
        }
    };
    if prompts.max_id() > cfg.net.text.vocab_size {
        bail!(
            "the prompt vocabulary has {} tokens, the language model's vocab_size is {}",
            prompts.max_id(),
            cfg.net.text.vocab_size
        );
    }
    cfg.net.state_dim = check_features(&ds, &cameras, &cfg.state_key)?;
    cfg.net.cameras = cameras.len();
    let frames = load_frames(
        &ds,
        &cameras,
        &cfg.state_key,
        cfg.net.vision.image_size,
        &prompts,
        cfg.net.max_prompt_len,
        0..ds.num_episodes(),
    )?;
    let returns = returns_for(rewards, &ds, &frames, &cfg.returns)?;

    std::fs::create_dir_all(out).with_context(|| format!("{}: cannot create", out.display()))?;
    let dev = compute.device.clone();
    let varmap = VarMap::new();
    let net = VlmValueNet::new(&varmap, &cfg.net, cfg.train.seed, &dev)?.with_dtype(compute.dtype);
    let ck_root = out.join("checkpoints");
    let latest = latest_checkpoint(&ck_root)?;
    let n = frames.len();
    let mut trainer = match (&latest, resume) {
        (Some(dir), true) => {
            log(&format!("resuming from {}", dir.display()));
            Trainer::resume(dir, &varmap, n)?
        }
        (Some(dir), false) => bail!(
            "{} already holds checkpoints ({}); pass --resume to continue, or choose another --out",
            out.display(),
            dir.display()
        ),
        (None, _) => {
            if let Some(f) = &gguf {
                let t = f.gemma3_tensors(&dev)?;
                assign_pretrained(&varmap, "lm", &t)
                    .with_context(|| format!("{}", f.path().display()))?;
            }
            if let Some(p) = &cfg.pretrained.siglip {
                let prefix = cfg
                    .pretrained
                    .siglip_prefix
                    .clone()
                    .unwrap_or_else(|| "vision_model".into());
                let all = candle_core::safetensors::load(p, &dev)
                    .with_context(|| format!("{}: not a safetensors file", p.display()))?;
                let want = format!("{prefix}.");
                let t: HashMap<String, Tensor> = all
                    .into_iter()
                    .filter_map(|(k, v)| {
                        k.strip_prefix(&want)
                            .map(|rest| (format!("vision_model.{rest}"), v))
                    })
                    .collect();
                assign_pretrained(&varmap, "vision", &t)
                    .with_context(|| format!("{} (prefix `{prefix}`)", p.display()))?;
            }
            Trainer::new(&varmap, cfg.train.clone(), &net.freeze_prefixes(), n)?
        }
    };
    trainer.set_checkpoint_root(&ck_root);
    let spec = ValueModelSpec {
        net: cfg.net.clone(),
        cameras: cameras.clone(),
        state_key: cfg.state_key.clone(),
        tokenizer: kind,
        gguf: cfg.pretrained.gguf.clone(),
        words,
    };
    write_json(&out.join("value.json"), &spec)?;

    let targets = net.targets(&returns, cfg.targets)?;
    let pb = progress::bar(cfg.train.steps as u64, "training");
    pb.set_position(trainer.step_count() as u64);
    let loss_fn = |batch: &[usize], _: &mut rand_chacha::ChaCha8Rng| {
        let idx = Tensor::from_vec(
            batch.iter().map(|&f| f as u32).collect::<Vec<_>>(),
            batch.len(),
            &dev,
        )?;
        net.loss(&frames.batch(batch, &dev)?, &targets.index_select(&idx, 0)?)
    };
    trainer.run(cfg.train.steps, loss_fn, &mut |s| {
        pb.set_position(s.step as u64);
        pb.set_message(format!("loss {:.4}", s.loss));
        tracing::info!(step = s.step, loss = s.loss, lr = s.lr, "value step");
    })?;
    pb.finish_and_clear();
    if trainer.ema().is_some() {
        trainer.swap_ema()?;
    }
    save_varmap(&varmap, &out.join("model.safetensors"))?;
    let losses = trainer.losses();
    let tail = &losses[losses.len().saturating_sub(100)..];
    write_json(
        &out.join("train.json"),
        &serde_json::json!({
            "dataset": dataset,
            "rewards": rewards,
            "frames": n,
            "episodes": frames.layout.n_episodes(),
            "steps": trainer.step_count(),
            "config": cfg,
            "first_loss": losses.first(),
            "final_loss_mean_last_100": tail.iter().sum::<f64>() / tail.len().max(1) as f64,
        }),
    )?;
    Ok(TrainDone {
        steps: trainer.step_count(),
        frames: n,
    })
}

/// Progress of an interrupted `predict`.
#[derive(Debug, Serialize, Deserialize)]
struct PartialPredict {
    model: PathBuf,
    dataset: PathBuf,
    frames: usize,
    episodes_done: usize,
    values: Vec<f64>,
}

/// Predicts the value (expected return) of every frame of `dataset` with the
/// model directory `model` (written by [`train`]), `batch` frames per
/// forward pass, and writes the per-frame table `out`; `resume` continues an
/// interrupted run from `<out>.partial.json`; the net runs on `compute`.
/// Returns the frames scored. Messages go to `log`.
pub fn predict(
    model: &Path,
    dataset: &Path,
    out: &Path,
    batch: usize,
    resume: bool,
    compute: &Compute,
    log: &dyn Fn(&str),
) -> Result<usize> {
    if batch == 0 {
        bail!("--batch must be at least 1");
    }
    let spec_path = model.join("value.json");
    let spec: ValueModelSpec =
        serde_json::from_str(&std::fs::read_to_string(&spec_path).with_context(|| {
            format!(
                "{}: cannot read (not a model directory?)",
                spec_path.display()
            )
        })?)
        .with_context(|| format!("{}: invalid model spec", spec_path.display()))?;
    let ds = Dataset::open(dataset)?;
    let state_dim = check_features(&ds, &spec.cameras, &spec.state_key)?;
    if state_dim != spec.net.state_dim {
        bail!(
            "{}: `{}` has {state_dim} values per frame, the model was trained on {}",
            dataset.display(),
            spec.state_key,
            spec.net.state_dim
        );
    }
    let prompts = Prompts::from_spec(&spec)?;
    let dev = compute.device.clone();
    let weights = model.join("model.safetensors");
    let tensors = candle_core::safetensors::load(&weights, &dev)
        .with_context(|| format!("{}: cannot load", weights.display()))?;
    let vb = VarBuilder::from_tensors(tensors, DType::F32, &dev);
    let net = VlmValueNet::from_vb(&vb, &spec.net)
        .with_context(|| format!("{}", weights.display()))?
        .with_dtype(compute.dtype);

    let partial_path = PathBuf::from(format!("{}.partial.json", out.display()));
    let mut state = PartialPredict {
        model: model.to_path_buf(),
        dataset: dataset.to_path_buf(),
        frames: ds.num_frames(),
        episodes_done: 0,
        values: Vec::new(),
    };
    if resume && partial_path.exists() {
        let p: PartialPredict = serde_json::from_str(&std::fs::read_to_string(&partial_path)?)
            .with_context(|| format!("{}: unreadable", partial_path.display()))?;
        if p.model != state.model || p.dataset != state.dataset || p.frames != state.frames {
            bail!(
                "{}: is for model {} on dataset {} ({} frames), not this run; delete it or drop --resume",
                partial_path.display(),
                p.model.display(),
                p.dataset.display(),
                p.frames
            );
        }
        log(&format!("resuming after {} episodes", p.episodes_done));
        state = p;
    }
    let n_ep = ds.num_episodes();
    let pb = progress::bar(n_ep as u64, "predicting");
    pb.set_position(state.episodes_done as u64);
    // Episodes are read and scored a few at a time, and the progress saved.
    let chunk = 8;
    while state.episodes_done < n_ep {
        let end = (state.episodes_done + chunk).min(n_ep);
        let fr = load_frames(
            &ds,
            &spec.cameras,
            &spec.state_key,
            spec.net.vision.image_size,
            &prompts,
            spec.net.max_prompt_len,
            state.episodes_done..end,
        )?;
        for start in (0..fr.len()).step_by(batch) {
            let idx: Vec<usize> = (start..(start + batch).min(fr.len())).collect();
            let v = net.expected_values(&fr.batch(&idx, &dev)?)?;
            state.values.extend(v.into_iter().map(f64::from));
        }
        state.episodes_done = end;
        pb.set_position(end as u64);
        if end < n_ep {
            write_json(&partial_path, &state)?;
        }
    }
    pb.finish_and_clear();
    let lengths: Vec<usize> = ds.episodes().iter().map(|e| e.length).collect();
    let first = ds
        .episodes()
        .first()
        .map_or(0, |e| e.dataset_from_index as i64);
    write_frame_table(
        out,
        &lengths,
        first,
        &[("value", TableColumn::F64(state.values))],
    )?;
    if partial_path.exists() {
        std::fs::remove_file(&partial_path)
            .with_context(|| format!("{}: cannot remove", partial_path.display()))?;
    }
    Ok(state.frames)
}
