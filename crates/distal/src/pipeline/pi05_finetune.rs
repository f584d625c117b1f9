//! Step 5 of DistAL with the real model: a pi0.5 checkpoint fine-tuned on a
//! LeRobot dataset, advantage-conditioned by per-frame labels (`distal
//! advantage`'s table) or plain ([`finetune`]).
//!
//! Every frame trains the flow-matching loss on its normalised action chunk
//! (the next `chunk_size` actions of its episode, the last one repeated past
//! the end; [`training_samples`]). With labels, the prompt ends with
//! "Advantage: positive/negative" by the frame's `label`, dropped with
//! probability `label_dropout` so that the unconditional branch trains for
//! CFG; without them this is plain fine-tuning (SFT on whatever frames the
//! dataset holds). By default only the action expert trains (the vision
//! tower and the LM are frozen and run without gradient).
//!
//! The output directory becomes a pi0.5 checkpoint directory that `distal
//! policy sample`, `distal embed` and `distal serve --policy pi05:DIR` load:
//! the weights in the input's layout (the same tensor names, LeRobot's
//! `model.` prefix and tied `lm_head` included, dtypes, shapes and file
//! metadata, so that LeRobot loads a fine-tuned LeRobot checkpoint as its
//! own), the config, processor, sizes and tokenizer files, and
//! `finetune.json`. Training checkpoints go to `out/checkpoints`; `resume`
//! continues. Frames are held in memory (slots × 3 × S × S floats each),
//! non-square cameras padded as the checkpoint's stack pads them
//! ([`Pi05Checkpoint::padding_for`]).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use candle_core::{Device, Tensor};
use distal_data::{Column, Dataset};
use distal_nn::image::Padding;
use distal_nn::pi05::normalize::Normalizer;
use distal_nn::pi05::train::{TrainSample, batch_loss, freeze_prefixes};
use distal_nn::pi05::{self, Pi05Config};
use distal_nn::train::{TrainConfig, Trainer, latest_checkpoint};

use super::pi05_inputs::{Pi05Checkpoint, frame_images};
use crate::json::write_json;
use crate::progress;

/// The fine-tune's settings (the authors': 5000 steps of 128 frames at
/// 5e-5 after 1000 warmup steps, label dropout 0.3).
#[derive(Debug, Clone, PartialEq)]
pub struct FinetuneConfig {
    /// Probability of dropping a frame's label.
    pub label_dropout: f64,
    /// Optimizer steps.
    pub steps: usize,
    /// Frames per step.
    pub batch: usize,
    /// Peak learning rate.
    pub lr: f64,
    /// Linear warmup steps (capped below `steps`).
    pub warmup: usize,
    /// EMA decay of the saved weights (none: the raw weights).
    pub ema: Option<f64>,
    /// Train every parameter, not only the action expert.
    pub full: bool,
    /// Save a training checkpoint every this many steps.
    pub checkpoint_every: usize,
    /// Seed of the data order, times, noise and label dropout.
    pub seed: u64,
    /// Continue from the newest checkpoint under `out/checkpoints`.
    pub resume: bool,
}

/// What a fine-tune did.
#[derive(Debug, Clone, PartialEq)]
pub struct FinetuneDone {
    /// Optimizer steps taken in all (a resumed run counts the earlier ones).
    pub steps: usize,
    /// Frames trained on.
    pub frames: usize,
}

/// Every frame of `ds` as a pi0.5 training sample, episode by episode
/// (chunks do not cross episodes): the checkpoint's image slots filled
/// from `slots` (padded as `pad` says), the normalised state and action
/// chunk, the task, and the frame's advantage label from `labels` (one per
/// frame of `ds`, in order).
pub fn training_samples(
    ds: &Dataset,
    cfg: &Pi05Config,
    norm: &Normalizer,
    slots: &[Option<String>],
    pad: Padding,
    labels: Option<&[bool]>,
    device: &Device,
) -> Result<Vec<TrainSample>> {
    let root = ds.root().display();
    let adim = action_dim(ds, cfg)?;
    let mut cols: Vec<&str> = slots.iter().flatten().map(String::as_str).collect();
    cols.push("action");
    let has_state = ds.feature("observation.state").is_some();
    if has_state {
        cols.push("observation.state");
    }
    let mut samples: Vec<TrainSample> = Vec::with_capacity(ds.num_frames());
    let pb = progress::bar(ds.episodes().len() as u64, "reading frames");
    let h = cfg.chunk_size;
    for e in ds.episodes() {
        let fr = ds.read_frames(e.frames(), Some(&cols))?;
        let (images, masks) = frame_images(&fr, slots, cfg.vision.image_size, pad, device)?;
        let mut actions = fr
            .column("action")
            .and_then(Column::as_f32)
            .with_context(|| format!("{root}: `action` is not float32"))?
            .to_vec();
        for row in actions.chunks_exact_mut(adim) {
            norm.action.normalize(row);
        }
        let state = if has_state {
            Some(
                fr.column("observation.state")
                    .and_then(Column::as_f32)
                    .with_context(|| format!("{root}: `observation.state` is not float32"))?,
            )
        } else {
            None
        };
        let sdim = state.map(|s| s.len() / fr.len().max(1)).unwrap_or(0);
        let mask_rows = masks.to_vec2::<u8>()?;
        for t in 0..fr.len() {
            let chunk: Vec<f32> = (0..h)
                .flat_map(|k| {
                    let r = (t + k).min(fr.len() - 1);
                    actions[r * adim..(r + 1) * adim].iter().copied()
                })
                .collect();
            let task = ds
                .task(fr.task_index[t])
                .with_context(|| format!("{root}: frame {} has no task", fr.index[t]))?
                .to_string();
            let global = fr.index[t] as usize - ds.episodes()[0].dataset_from_index;
            samples.push(TrainSample {
                images: images.get(t)?,
                image_mask: mask_rows[t].clone(),
                task,
                state: state.map(|s| norm.normalize_state(&s[t * sdim..(t + 1) * sdim])),
                advantage: labels.map(|l| l[global]),
                actions: Tensor::from_vec(chunk, (h, adim), device)?,
            });
        }
        pb.inc(1);
    }
    pb.finish_and_clear();
    Ok(samples)
}

/// The values per frame of `ds`'s `action`, which must be the checkpoint's
/// `action_dim`.
fn action_dim(ds: &Dataset, cfg: &Pi05Config) -> Result<usize> {
    let root = ds.root().display();
    let Some(action_spec) = ds.feature("action") else {
        bail!("{root}: the dataset has no `action` feature to train on");
    };
    let adim = action_spec.num_values();
    if adim != cfg.action_dim {
        bail!(
            "{root}: `action` has {adim} values per frame, the checkpoint's action_dim is {}",
            cfg.action_dim
        );
    }
    Ok(adim)
}

/// The `label` column of the per-frame table `path`, checked against the
/// frames of `ds`.
fn read_labels(path: &Path, ds: &Dataset) -> Result<Vec<bool>> {
    let lengths: Vec<usize> = ds.episodes().iter().map(|e| e.length).collect();
    let t = distal_data::read_frame_table(path)?;
    t.check_frames(
        &lengths,
        ds.episodes()
            .first()
            .map_or(0, |e| e.dataset_from_index as i64),
    )
    .with_context(|| format!("{} against {}", path.display(), ds.root().display()))?;
    Ok(t.bool_column("label")?.to_vec())
}

/// Copies the checkpoint's side files (config, sizes, tokenizer, processors)
/// from `dir` into `out`, and the `tokenizer` given apart from it.
fn copy_side_files(dir: &Path, tokenizer: Option<&Path>, out: &Path) -> Result<()> {
    for e in std::fs::read_dir(dir).with_context(|| format!("{}: cannot list", dir.display()))? {
        let e = e?;
        let name = e.file_name().to_string_lossy().into_owned();
        let side = name == pi05::CONFIG_FILE
            || name == pi05::SIZES_FILE
            || name == "tokenizer.json"
            || (name.starts_with("policy_")
                && (name.ends_with(".json") || name.ends_with(".safetensors")));
        if side && e.file_type()?.is_file() {
            copy_atomic(&e.path(), &out.join(&name))?;
        }
    }
    if let Some(tok) = tokenizer {
        copy_atomic(tok, &out.join("tokenizer.json"))?;
    }
    Ok(())
}

/// Copies `src` to `dst` through a temporary file beside it.
fn copy_atomic(src: &Path, dst: &Path) -> Result<()> {
    let pending = distal_core::atomic::PendingFile::new(dst)?;
    std::fs::copy(src, pending.path())
        .map_err(|e| pending.error(e))
        .with_context(|| format!("copying {}", src.display()))?;
    pending.commit()?;
    Ok(())
}

/// Fails when `out` is, or lies inside, one of `inputs` (`(what, path)`):
/// writing there would overwrite an input (inputs are never modified).
/// Paths are compared after resolving symbolic links and `..`; an `out`
/// that does not exist yet is resolved through its nearest existing parent.
pub fn refuse_overwriting_inputs(out: &Path, inputs: &[(&str, &Path)]) -> Result<()> {
    // The deepest existing ancestor, resolved, then the rest: directories
    // that do not exist hold no symbolic link, so `..` among them is
    // lexical.
    fn resolve(p: &Path) -> Option<std::path::PathBuf> {
        use std::path::Component;
        let abs = std::path::absolute(p).ok()?;
        let mut rest = Vec::new();
        let mut cur = abs.as_path();
        loop {
            if let Ok(mut c) = cur.canonicalize() {
                for part in rest.iter().rev() {
                    match part {
                        Component::ParentDir => {
                            c.pop();
                        }
                        Component::Normal(n) => c.push(n),
                        _ => {}
                    }
                }
                return Some(c);
            }
            match cur.components().next_back()? {
                c @ (Component::ParentDir | Component::Normal(_)) => rest.push(c),
                Component::CurDir => {}
                _ => return None,
            }
            cur = cur.parent()?;
        }
    }
    let Some(o) = resolve(out) else {
        return Ok(());
    };
    for (what, input) in inputs {
        if let Some(i) = resolve(input)
            && o.starts_with(&i)
        {
            bail!(
                "--out {} is inside the input {what} {}: the fine-tune would overwrite its own input; choose another directory",
                out.display(),
                input.display()
            );
        }
    }
    Ok(())
}

/// Fine-tunes the checkpoint `ckpt` on `dataset` (with the per-frame
/// advantage labels of the table `labels`, if given) on `device` and writes
/// the fine-tuned checkpoint directory `out`. Messages go to `log`.
/// `out` must not be, or lie inside, the checkpoint or the dataset.
pub fn finetune(
    ckpt: &Pi05Checkpoint,
    device: &Device,
    dataset: &Path,
    labels: Option<&Path>,
    cfg: &FinetuneConfig,
    out: &Path,
    log: &dyn Fn(&str),
) -> Result<FinetuneDone> {
    if !(0.0..=1.0).contains(&cfg.label_dropout) {
        bail!("--label-dropout {} is not a probability", cfg.label_dropout);
    }
    if cfg.batch == 0 || cfg.steps == 0 {
        bail!("--batch and --steps must be at least 1");
    }
    refuse_overwriting_inputs(out, &[("checkpoint", &ckpt.model), ("dataset", dataset)])?;
    let device = device.clone();
    let dir = &ckpt.model;
    let sizes = pi05::read_sizes(dir)?;
    let mut pcfg = pi05::read_config(dir, sizes.as_ref())?;
    pcfg.train_expert_only = !cfg.full;
    let prompts = ckpt.prompts(&pcfg)?;
    let norm = Normalizer::from_lerobot_dir(dir)?;
    let ds = Dataset::open(dataset)?;
    action_dim(&ds, &pcfg)?;
    let label_values = labels.map(|p| read_labels(p, &ds)).transpose()?;
    let slots = ckpt.slot_cameras(&ds, &pcfg)?;
    // The weights first: their naming says how the images are padded.
    let weights = pi05::Weights::read(&dir.join(pi05::MODEL_FILE), &device)?;
    let pad = ckpt.padding_for(weights.naming);
    let samples = training_samples(
        &ds,
        &pcfg,
        &norm,
        &slots,
        pad,
        label_values.as_deref(),
        &device,
    )?;
    let n = samples.len();

    std::fs::create_dir_all(out).with_context(|| format!("{}: cannot create", out.display()))?;
    let (model, varmap) = pi05::load::build_trainable(&weights, &pcfg, &device)?;
    // f32 parameters and optimiser state; `--dtype bf16` computes in bf16.
    let model = model.with_dtype(ckpt.dtype);
    // The output is written in the input's layout; the file's tensors the
    // network does not use (the expert's `lm_head`) pass through as read.
    let layout = weights.layout.clone();
    let unused: HashMap<String, Tensor> = weights
        .tensors
        .into_iter()
        .filter(|(k, _)| pi05::load::IGNORED.contains(&k.as_str()))
        .collect();
    let ck_root = out.join("checkpoints");
    let tc = TrainConfig {
        steps: cfg.steps,
        batch_size: cfg.batch,
        lr: cfg.lr,
        warmup_steps: cfg.warmup.min(cfg.steps.saturating_sub(1)),
        ema_decay: cfg.ema,
        seed: cfg.seed,
        checkpoint_every: Some(cfg.checkpoint_every.max(1)),
        ..TrainConfig::default()
    };
    let mut trainer = match (latest_checkpoint(&ck_root)?, cfg.resume) {
        (Some(ck), true) => {
            log(&format!("resuming from {}", ck.display()));
            Trainer::resume(&ck, &varmap, n)?
        }
        (Some(ck), false) => bail!(
            "{} already holds checkpoints ({}); pass --resume to continue, or choose another --out",
            out.display(),
            ck.display()
        ),
        (None, _) => Trainer::new(&varmap, tc, &freeze_prefixes(&pcfg), n)?,
    };
    trainer.set_checkpoint_root(&ck_root);
    let pb = progress::bar(cfg.steps as u64, "fine-tuning");
    pb.set_position(trainer.step_count() as u64);
    let dropout = if label_values.is_some() {
        cfg.label_dropout
    } else {
        0.0
    };
    trainer.run(
        cfg.steps,
        |idx, rng| {
            let batch: Vec<&TrainSample> = idx.iter().map(|&i| &samples[i]).collect();
            batch_loss(&model, &prompts, &batch, dropout, rng)
        },
        &mut |st| {
            pb.set_position(st.step as u64);
            pb.set_message(format!("loss {:.4}", st.loss));
            tracing::info!(step = st.step, loss = st.loss, lr = st.lr, "pi0.5 step");
        },
    )?;
    pb.finish_and_clear();
    if trainer.ema().is_some() {
        trainer.swap_ema()?;
    }

    // A loadable checkpoint directory: the weights (as the input stored
    // them) and the side files.
    let mut tensors = unused;
    {
        let data = varmap
            .data()
            .lock()
            .expect("the VarMap lock is never poisoned");
        tensors.extend(data.iter().map(|(k, v)| (k.clone(), v.as_tensor().clone())));
    }
    pi05::load::save_in_layout(&layout, &tensors, &out.join(pi05::MODEL_FILE))?;
    copy_side_files(dir, ckpt.tokenizer.as_deref(), out)?;
    let losses = trainer.losses();
    let tail = &losses[losses.len().saturating_sub(100)..];
    let summary = serde_json::json!({
        "model": dir,
        "dataset": dataset,
        "labels": labels.map(PathBuf::from),
        "frames": n,
        "steps": trainer.step_count(),
        "expert_only": pcfg.train_expert_only,
        "image_padding": pad.name(),
        "label_dropout": dropout,
        "first_loss": losses.first(),
        "final_loss_mean_last_100": tail.iter().sum::<f64>() / tail.len().max(1) as f64,
    });
    write_json(&out.join("finetune.json"), &summary)?;
    Ok(FinetuneDone {
        steps: trainer.step_count(),
        frames: n,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn out_may_not_be_or_lie_inside_an_input() {
        let tmp = tempfile::tempdir().unwrap();
        let model = tmp.path().join("model");
        let data = tmp.path().join("data");
        std::fs::create_dir_all(&model).unwrap();
        std::fs::create_dir_all(&data).unwrap();
        let inputs = [("checkpoint", model.as_path()), ("dataset", data.as_path())];
        let refused = |out: &Path| refuse_overwriting_inputs(out, &inputs).is_err();
        assert!(refused(&model), "the checkpoint itself");
        assert!(refused(&model.join("tuned")), "a new directory inside it");
        assert!(refused(&data.join("a/b")), "deep inside the dataset");
        assert!(refused(&tmp.path().join("x/../model")), "through ..");
        #[cfg(unix)]
        {
            let link = tmp.path().join("link");
            std::os::unix::fs::symlink(&model, &link).unwrap();
            assert!(refused(&link), "through a symbolic link");
        }
        assert!(!refused(&tmp.path().join("tuned")), "a sibling is fine");
        assert!(
            !refused(&tmp.path().join("model-tuned")),
            "a name prefix is not a parent"
        );
        let e = refuse_overwriting_inputs(&model, &inputs).unwrap_err();
        assert!(e.to_string().contains("input checkpoint"), "{e}");
    }
}
