//! A pi0.5 checkpoint and a LeRobot dataset's frames as its inputs: where
//! the checkpoint and its tokenizer are ([`Pi05Checkpoint`]), which dataset
//! camera feeds each of its image slots, the frames' images as the model's
//! image tensors ([`frame_images`]), and the frames' features, the kNN
//! reward's inputs ([`embed_frames`]). `distal policy`, `distal embed`,
//! `distal serve --policy pi05:DIR` and [`super::pi05_finetune`] use these.
//!
//! Non-square cameras are padded as the checkpoint's own stack pads them
//! (LeRobot's -3 for a checkpoint in LeRobot's naming, openpi's -1 for one
//! in openpi's; [`Pi05Checkpoint::padding`] overrides it).

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use candle_core::{DType, Device, Tensor};
use distal_data::{Column, Dataset, Frames};
use distal_nn::hf_tokenizer::HfTokenizer;
use distal_nn::image::{ABSENT, Padding, rgb8_to_chw_padded};
use distal_nn::pi05::normalize::Normalizer;
use distal_nn::pi05::prompt::{PromptBuilder, PromptFormat};
use distal_nn::pi05::{self, Naming, Pi05, Pi05Config, Pi05Obs, Weights};

use crate::progress;

/// A pi0.5 checkpoint directory and how its inputs are made.
#[derive(Debug, Clone)]
pub struct Pi05Checkpoint {
    /// A LeRobot pi0.5 checkpoint directory (config.json,
    /// model.safetensors, the policy_*processor files; sizes.json for
    /// non-standard sizes).
    pub model: PathBuf,
    /// The PaliGemma tokenizer.json (default: `model/tokenizer.json`).
    pub tokenizer: Option<PathBuf>,
    /// The prompt the checkpoint was trained with.
    pub prompt_format: PromptFormat,
    /// Compute dtype (norms always in f32).
    pub dtype: DType,
    /// Dataset camera → image slot mappings, `DATASET_KEY=SLOT_KEY` (the
    /// CLI's `--camera`); cameras named like a slot map to it.
    pub cameras: Vec<String>,
    /// How non-square images are padded (the CLI's `--image-padding`);
    /// None: as the checkpoint's own stack pads them
    /// ([`Naming::image_padding`]).
    pub padding: Option<Padding>,
}

/// A loaded pi0.5 checkpoint.
#[derive(Debug)]
pub struct LoadedPi05 {
    /// The network.
    pub model: Pi05,
    /// The naming its weights were in.
    pub naming: Naming,
    /// The padding its images get ([`Pi05Checkpoint::padding_for`]).
    pub padding: Padding,
}

impl Pi05Checkpoint {
    /// The padding of this checkpoint's images, given the naming of its
    /// weights: the override, else that of the stack the naming belongs to.
    pub fn padding_for(&self, naming: Naming) -> Padding {
        self.padding.unwrap_or(naming.image_padding())
    }

    /// The tokenizer file.
    pub fn tokenizer_path(&self) -> PathBuf {
        self.tokenizer
            .clone()
            .unwrap_or_else(|| self.model.join("tokenizer.json"))
    }

    /// Loads the checkpoint (as [`pi05::load_dir`]), with the padding its
    /// images get.
    pub fn load(&self, device: &Device) -> Result<LoadedPi05> {
        let sp = progress::spinner("loading pi0.5");
        let what = || format!("loading the pi0.5 checkpoint {}", self.model.display());
        let cfg = pi05::read_config(&self.model, None).with_context(what)?;
        let weights =
            Weights::read(&self.model.join(pi05::MODEL_FILE), device).with_context(what)?;
        let model = pi05::load::build(&weights, &cfg, self.dtype, device).with_context(what)?;
        sp.finish_and_clear();
        Ok(LoadedPi05 {
            model,
            naming: weights.naming,
            padding: self.padding_for(weights.naming),
        })
    }

    /// The prompt builder over the tokenizer.
    pub fn prompts(&self, cfg: &Pi05Config) -> Result<PromptBuilder> {
        let tok = HfTokenizer::from_file(&self.tokenizer_path())
            .context("pass the PaliGemma tokenizer.json with --tokenizer")?;
        Ok(PromptBuilder::new(
            tok,
            self.prompt_format,
            cfg.tokenizer_max_length,
            cfg.max_state_dim,
        ))
    }

    /// For each image slot of `cfg`, the dataset camera feeding it: a
    /// camera named like the slot, or the one `cameras` maps to it; slots
    /// left without a camera are empty (masked out).
    pub fn slot_cameras(&self, ds: &Dataset, cfg: &Pi05Config) -> Result<Vec<Option<String>>> {
        let cams: Vec<String> = ds.cameras().iter().map(|f| f.name.clone()).collect();
        let mut slots: Vec<Option<String>> = cfg
            .image_keys
            .iter()
            .map(|k| cams.iter().find(|c| *c == k).cloned())
            .collect();
        for m in &self.cameras {
            let Some((cam, slot)) = m.split_once('=') else {
                bail!("--camera {m:?}: expected DATASET_KEY=SLOT_KEY");
            };
            if !cams.iter().any(|c| c == cam) {
                bail!("--camera {m:?}: the dataset has no camera {cam:?} (it has {cams:?})");
            }
            let Some(i) = cfg.image_keys.iter().position(|k| k == slot) else {
                bail!(
                    "--camera {m:?}: the checkpoint has no image slot {slot:?} (it has {:?})",
                    cfg.image_keys
                );
            };
            slots[i] = Some(cam.to_string());
        }
        if slots.iter().all(Option::is_none) {
            bail!(
                "no dataset camera maps to an image slot of the checkpoint (cameras {cams:?}, slots {:?}); use --camera KEY=SLOT",
                cfg.image_keys
            );
        }
        Ok(slots)
    }
}

/// The images `(B, slots, 3, S, S)` and slot masks `(B, slots)` of the
/// frames read with the slots' cameras, each resized with padding `pad` to
/// `size` (an empty slot is [`ABSENT`] everywhere, masked out).
pub fn frame_images(
    frames: &Frames,
    slots: &[Option<String>],
    size: usize,
    pad: Padding,
    device: &Device,
) -> Result<(Tensor, Tensor)> {
    let b = frames.len();
    let s = slots.len();
    let mut data = vec![ABSENT; b * s * 3 * size * size];
    let mut mask = vec![0u8; b * s];
    for (j, cam) in slots.iter().enumerate() {
        let Some(cam) = cam else { continue };
        let Some(Column::Image(imgs)) = frames.column(cam) else {
            bail!("camera {cam:?}: not read as images");
        };
        for (i, img) in imgs.iter().enumerate() {
            let px = rgb8_to_chw_padded(
                img.as_bytes(),
                img.width() as usize,
                img.height() as usize,
                size,
                pad,
            );
            let off = (i * s + j) * 3 * size * size;
            data[off..off + px.len()].copy_from_slice(&px);
            mask[i * s + j] = 1;
        }
    }
    Ok((
        distal_nn::image::to_tensor(data, b, s, size, device)?,
        Tensor::from_vec(mask, (b, s), device)?,
    ))
}

/// One dataset frame as pi0.5's observation: the conditional input (the
/// prompt with `advantage`'s label when given) and, when `with_uncond`,
/// the unconditional one (no label) that classifier-free guidance needs.
#[derive(Debug, Clone)]
pub struct FrameObservation {
    /// The task instruction the prompt was built from.
    pub task: String,
    /// The conditional observation.
    pub cond: Pi05Obs,
    /// The unconditional observation, when asked for.
    pub uncond: Option<Pi05Obs>,
}

/// Frame `frame` of `ds` as the model's observation: the checkpoint's
/// cameras (see [`Pi05Checkpoint::slot_cameras`]) resized to the model's
/// resolution with `padding` (see [`LoadedPi05::padding`]),
/// `observation.state` normalised with `norm` (when the dataset has it),
/// and the prompt of `task` (default: the frame's own task) with the
/// advantage label `advantage`. `distal policy sample` uses this.
#[allow(clippy::too_many_arguments)]
pub fn frame_observation(
    ckpt: &Pi05Checkpoint,
    cfg: &Pi05Config,
    norm: &Normalizer,
    ds: &Dataset,
    frame: usize,
    padding: Padding,
    task: Option<&str>,
    advantage: Option<bool>,
    with_uncond: bool,
    device: &Device,
) -> Result<FrameObservation> {
    if frame >= ds.num_frames() {
        bail!(
            "{}: frame {frame} out of range (the dataset has {})",
            ds.root().display(),
            ds.num_frames()
        );
    }
    let prompts = ckpt.prompts(cfg)?;
    let slots = ckpt.slot_cameras(ds, cfg)?;
    let mut cols: Vec<&str> = slots.iter().flatten().map(String::as_str).collect();
    let has_state = ds.feature("observation.state").is_some();
    if has_state {
        cols.push("observation.state");
    }
    let frames = ds.read_frames(frame..frame + 1, Some(&cols))?;
    let (images, image_masks) =
        frame_images(&frames, &slots, cfg.vision.image_size, padding, device)?;
    let task = match task {
        Some(t) => t.to_string(),
        None => ds
            .task(frames.task_index[0])
            .with_context(|| {
                format!("frame {frame} has no task; pass one (`distal policy sample --task`)")
            })?
            .to_string(),
    };
    let state = if has_state {
        let raw = frames
            .column("observation.state")
            .and_then(Column::as_f32)
            .context("observation.state is not float32")?;
        Some(norm.normalize_state(raw))
    } else {
        None
    };
    let build = |adv: Option<bool>| -> Result<Pi05Obs> {
        let p = prompts.build(&task, state.as_deref(), adv)?;
        let (tokens, token_mask) = distal_nn::hf_tokenizer::to_tensors(&[p], device)?;
        Ok(Pi05Obs {
            images: images.clone(),
            image_masks: image_masks.clone(),
            tokens,
            token_mask,
        })
    };
    let cond = build(advantage)?;
    let uncond = with_uncond.then(|| build(None)).transpose()?;
    Ok(FrameObservation { task, cond, uncond })
}

/// Which pi0.5 features [`embed_frames`] computes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pi05Features {
    /// SigLIP final-LayerNorm tokens mean-pooled over all patches of all
    /// present cameras (pre-LM, 1152-d for So400m).
    Siglip,
    /// PaliGemma LM outputs mean-pooled over the valid prefix tokens
    /// (images and prompt; 2048-d for Gemma 2B).
    PostLm,
}

/// Features of dataset frames, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Embedding {
    /// `rows × dim` features.
    pub features: Vec<f32>,
    /// Feature dimension.
    pub dim: usize,
    /// The dataset `index` of each row.
    pub index: Vec<i64>,
    /// The `episode_index` of each row.
    pub episode_index: Vec<i64>,
}

/// The `kind` features of `frames` (ascending positions in `ds`) under the
/// checkpoint `ckpt` running on `device`, read in contiguous runs of at most `batch` frames;
/// `progress` gets the number of frames done.
pub fn embed_frames(
    ckpt: &Pi05Checkpoint,
    device: &Device,
    ds: &Dataset,
    frames: &[usize],
    kind: Pi05Features,
    batch: usize,
    progress: &dyn Fn(usize),
) -> Result<Embedding> {
    if batch == 0 {
        bail!("embedding needs batches of at least one frame");
    }
    let device = device.clone();
    let LoadedPi05 { model, padding, .. } = ckpt.load(&device)?;
    let cfg = model.config().clone();
    let slots = ckpt.slot_cameras(ds, &cfg)?;
    let post = kind == Pi05Features::PostLm;
    let (prompts, norm) = if post {
        (
            Some(ckpt.prompts(&cfg)?),
            Some(Normalizer::from_lerobot_dir(&ckpt.model)?),
        )
    } else {
        (None, None)
    };
    let mut cols: Vec<&str> = slots.iter().flatten().map(String::as_str).collect();
    let has_state = ds.feature("observation.state").is_some();
    if post && has_state {
        cols.push("observation.state");
    }

    let mut out = Embedding {
        features: Vec::new(),
        dim: 0,
        index: Vec::with_capacity(frames.len()),
        episode_index: Vec::with_capacity(frames.len()),
    };
    // Read contiguous runs of the selection in batches.
    let mut i = 0;
    while i < frames.len() {
        let mut j = i + 1;
        while j < frames.len() && j - i < batch && frames[j] == frames[j - 1] + 1 {
            j += 1;
        }
        let fr = ds.read_frames(frames[i]..frames[j - 1] + 1, Some(&cols))?;
        let (images, masks) = frame_images(&fr, &slots, cfg.vision.image_size, padding, &device)?;
        let feats = if post {
            let prompts = prompts.as_ref().expect("post-LM has prompts");
            let norm = norm.as_ref().expect("post-LM has stats");
            let states = if has_state {
                let raw = fr
                    .column("observation.state")
                    .and_then(Column::as_f32)
                    .context("observation.state is not float32")?;
                let w = raw.len() / fr.len().max(1);
                Some(
                    raw.chunks(w.max(1))
                        .map(|s| norm.normalize_state(s))
                        .collect::<Vec<_>>(),
                )
            } else {
                None
            };
            let tasks: Vec<String> = fr
                .task_index
                .iter()
                .map(|&t| ds.task(t).unwrap_or("").to_string())
                .collect();
            let tasks: Vec<&str> = tasks.iter().map(String::as_str).collect();
            let (tokens, token_mask) =
                prompts.batch(&tasks, states.as_deref(), &vec![None; tasks.len()], &device)?;
            model.post_lm_features(&Pi05Obs {
                images,
                image_masks: masks,
                tokens,
                token_mask,
            })?
        } else {
            model.siglip_features(&images, Some(&masks))?
        };
        out.dim = feats.dim(1)?;
        out.features.extend(
            feats
                .to_dtype(DType::F32)?
                .flatten_all()?
                .to_vec1::<f32>()?,
        );
        out.index.extend(fr.index.iter().copied());
        out.episode_index.extend(fr.episode_index.iter().copied());
        progress(j);
        i = j;
    }
    Ok(out)
}
