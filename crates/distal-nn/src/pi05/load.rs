//! Loading pi0.5 weights: LeRobot naming (`model.paligemma_with_expert…`)
//! or openpi-pytorch naming (the same without `model.`), f32 or bf16
//! safetensors, with `lm_head.weight` standing in for the tied
//! `embed_tokens`; and saving them back in the layout they were read in
//! ([`Layout`], [`save_in_layout`]).
//!
//! Every tensor the network asks for must be in the file with its shape,
//! and every tensor in the file must be used (or be one of the known unused
//! ones, see [`IGNORED`]); otherwise the error lists the names.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use candle_core::{DType, Device, Shape, Tensor, Var};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder, VarMap};

use super::config::Pi05Config;
use super::model::Pi05;
use super::{Result, format_err};
use crate::image::Padding;

/// Tensors a checkpoint may hold that pi0.5 does not use: the expert's
/// `lm_head` (the expert never predicts tokens).
pub const IGNORED: [&str; 1] = ["paligemma_with_expert.gemma_expert.lm_head.weight"];

const LM_HEAD: &str = "paligemma_with_expert.paligemma.lm_head.weight";
const EMBED: &str = "paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight";

/// Which naming a checkpoint uses, and with it which stack wrote it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Naming {
    /// LeRobot: every name starts with `model.`.
    LeRobot,
    /// openpi pytorch: no `model.` prefix.
    Openpi,
}

impl Naming {
    /// The image padding of the stack that writes this naming, which its
    /// checkpoints saw in training: LeRobot's (-3) for LeRobot's names,
    /// openpi's (-1) for openpi's (see [`Padding`]).
    pub fn image_padding(self) -> Padding {
        match self {
            Self::LeRobot => Padding::LeRobot,
            Self::Openpi => Padding::Openpi,
        }
    }
}

/// One tensor of a checkpoint file, as the file stores it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FileTensor {
    /// Its name in the file.
    pub name: String,
    /// The (normalised) name it is read into, a key of
    /// [`Weights::tensors`]: LeRobot's `model.` removed, the tied
    /// `lm_head` read into `embed_tokens`.
    pub key: String,
    /// Its dtype in the file.
    pub dtype: DType,
    /// Its shape.
    pub dims: Vec<usize>,
}

/// How a checkpoint file stores its tensors: each one's name, dtype and
/// shape, and the file's metadata; [`save_in_layout`] writes a checkpoint
/// the same way (so that LeRobot loads a fine-tuned LeRobot checkpoint as
/// it loads its own).
#[derive(Debug, Clone, PartialEq)]
pub struct Layout {
    /// The naming.
    pub naming: Naming,
    /// The file's tensors, sorted by name.
    pub tensors: Vec<FileTensor>,
    /// The file's `__metadata__` (LeRobot's records the tied tensors).
    pub metadata: Option<HashMap<String, String>>,
}

/// The tensors of a checkpoint under openpi-pytorch names.
#[derive(Debug)]
pub struct Weights {
    /// Where they came from.
    pub path: PathBuf,
    /// The naming found.
    pub naming: Naming,
    /// Tensors by (normalised) name.
    pub tensors: HashMap<String, Tensor>,
    /// Dtypes found in the file, with counts.
    pub dtypes: BTreeMap<String, usize>,
    /// How the file stores them.
    pub layout: Layout,
}

impl Weights {
    /// Reads a safetensors file (f32, bf16 or f16 tensors, possibly mixed)
    /// onto `device`, normalising LeRobot names to openpi's and `lm_head`
    /// to `embed_tokens`.
    pub fn read(path: &Path, device: &Device) -> Result<Self> {
        if !path.is_file() {
            return Err(format_err(path, "file", "not found"));
        }
        let bytes = std::fs::read(path).map_err(super::io_err(path))?;
        let bad = |e: String| format_err(path, "safetensors", e);
        let (_, meta) =
            safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| bad(e.to_string()))?;
        let metadata = meta.metadata().clone();
        let raw = candle_core::safetensors::load_buffer(&bytes, device)
            .map_err(|e| bad(e.to_string()))?;
        drop(bytes);
        let mut w = Self::from_tensors(raw, path)?;
        w.layout.metadata = metadata;
        Ok(w)
    }

    /// [`Self::read`] on tensors already in memory (`path` names them in
    /// errors; the layout has no metadata).
    pub fn from_tensors(raw: HashMap<String, Tensor>, path: &Path) -> Result<Self> {
        if raw.is_empty() {
            return Err(format_err(path, "tensors", "the file holds no tensors"));
        }
        let prefixed = raw.keys().filter(|k| k.starts_with("model.")).count();
        let naming = if prefixed == raw.len() {
            Naming::LeRobot
        } else if prefixed == 0 {
            Naming::Openpi
        } else {
            return Err(format_err(
                path,
                "tensors",
                format!(
                    "mixed naming: {prefixed} of {} names start with `model.` (LeRobot) and the rest do not (openpi)",
                    raw.len()
                ),
            ));
        };
        let mut dtypes = BTreeMap::new();
        let mut tensors = HashMap::with_capacity(raw.len());
        let mut files = Vec::with_capacity(raw.len());
        for (k, v) in raw {
            *dtypes.entry(format!("{:?}", v.dtype())).or_insert(0) += 1;
            let name = match naming {
                Naming::LeRobot => k["model.".len()..].to_string(),
                Naming::Openpi => k.clone(),
            };
            files.push(FileTensor {
                key: if name == LM_HEAD {
                    EMBED.to_string()
                } else {
                    name.clone()
                },
                name: k,
                dtype: v.dtype(),
                dims: v.dims().to_vec(),
            });
            tensors.insert(name, v);
        }
        files.sort_by(|a, b| a.name.cmp(&b.name));
        // The LM's input embedding is tied to its output head; checkpoints
        // store one or the other (or both, equal).
        if let Some(head) = tensors.remove(LM_HEAD) {
            tensors.entry(EMBED.to_string()).or_insert(head);
        }
        Ok(Self {
            path: path.to_path_buf(),
            naming,
            tensors,
            dtypes,
            layout: Layout {
                naming,
                tensors: files,
                metadata: None,
            },
        })
    }
}

/// Writes `tensors` (by normalised name, as [`Weights::tensors`] and a
/// [`build_trainable`] `VarMap` hold them) to the safetensors file `path`
/// in `layout`: every tensor of the layout under its name in the file, in
/// its dtype and shape (a tied `lm_head` from `embed_tokens`), with the
/// layout's metadata, and nothing else. Written atomically (a temporary
/// beside `path`, renamed into place).
pub fn save_in_layout(
    layout: &Layout,
    tensors: &HashMap<String, Tensor>,
    path: &Path,
) -> Result<()> {
    let mut out: Vec<(String, Tensor)> = Vec::with_capacity(layout.tensors.len());
    let mut missing = Vec::new();
    for f in &layout.tensors {
        let Some(t) = tensors.get(&f.key) else {
            missing.push(f.key.clone());
            continue;
        };
        if t.dims() != f.dims.as_slice() {
            return Err(format_err(
                path,
                &f.name,
                format!("shape {:?}, the layout's is {:?}", t.dims(), f.dims),
            ));
        }
        let t = t
            .to_dtype(f.dtype)
            .and_then(|t| t.to_device(&Device::Cpu))
            .map_err(|e| format_err(path, &f.name, e.to_string()))?;
        out.push((f.name.clone(), t));
    }
    if !missing.is_empty() {
        return Err(format_err(
            path,
            "tensors",
            format!(
                "{} tensor(s) of the layout not given: {}",
                missing.len(),
                list(&missing)
            ),
        ));
    }
    let bytes = safetensors::tensor::serialize(
        out.iter().map(|(n, t)| (n.as_str(), t)),
        layout.metadata.clone(),
    )
    .map_err(|e| format_err(path, "safetensors", e.to_string()))?;
    let core = |e: distal_core::Error| match e {
        distal_core::Error::Io { path, source } => super::Error::Io { path, source },
        other => format_err(path, "file", other.to_string()),
    };
    let io = super::io_err(path);
    let pending = distal_core::atomic::PendingFile::new(path).map_err(core)?;
    let mut f = pending.create().map_err(core)?;
    f.write_all(&bytes)
        .and_then(|()| f.sync_all())
        .map_err(io)?;
    drop(f);
    pending.commit().map_err(core)
}

/// Serves a checkpoint's tensors to the network's constructor and records
/// what was asked for, what was missing and what had the wrong shape.
struct Checked<'a> {
    tensors: &'a HashMap<String, Tensor>,
    log: Arc<Mutex<Log>>,
}

#[derive(Default)]
struct Log {
    used: HashSet<String>,
    missing: Vec<String>,
    bad_shape: Vec<String>,
}

impl SimpleBackend for Checked<'_> {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _h: Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let mut log = self.log.lock().expect("the log lock is never poisoned");
        match self.tensors.get(name) {
            Some(t) if t.shape() == &s => {
                log.used.insert(name.to_string());
                t.to_dtype(dtype)?.to_device(dev)
            }
            Some(t) => {
                log.bad_shape.push(format!(
                    "{name}: {:?} in the file, {:?} expected",
                    t.dims(),
                    s.dims()
                ));
                log.used.insert(name.to_string());
                placeholder(&s, dtype, dev)
            }
            None => {
                log.missing.push(format!("{name} {:?}", s.dims()));
                placeholder(&s, dtype, dev)
            }
        }
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        match self.tensors.get(name) {
            Some(t) => t.to_dtype(dtype)?.to_device(dev),
            None => candle_core::bail!("{name}: not in the checkpoint"),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
    }
}

/// A zero-strided stand-in for a missing tensor, so that construction can go
/// on and every missing name be reported at once.
fn placeholder(s: &Shape, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
    Tensor::zeros((), dtype, dev)?.broadcast_as(s)
}

fn list(names: &[String]) -> String {
    const SHOW: usize = 20;
    let mut s = names
        .iter()
        .take(SHOW)
        .map(String::as_str)
        .collect::<Vec<_>>()
        .join(", ");
    if names.len() > SHOW {
        s.push_str(&format!(", … and {} more", names.len() - SHOW));
    }
    s
}

/// Builds the network over `tensors` in `dtype`, checking that every
/// parameter is there with its shape and every tensor is used.
fn build_over(
    tensors: &HashMap<String, Tensor>,
    path: &Path,
    cfg: &Pi05Config,
    dtype: DType,
    device: &Device,
) -> Result<Pi05> {
    let log = Arc::new(Mutex::new(Log::default()));
    let backend = Checked {
        tensors,
        log: log.clone(),
    };
    let vb = VarBuilder::from_backend(Box::new(backend), dtype, device.clone());
    let model = Pi05::new(&vb, cfg).map_err(|e| format_err(path, "model", e.to_string()))?;
    drop(vb);
    let log = log.lock().expect("the log lock is never poisoned");
    let mut unexpected: Vec<String> = tensors
        .keys()
        .filter(|k| !log.used.contains(*k) && !IGNORED.contains(&k.as_str()))
        .cloned()
        .collect();
    unexpected.sort();
    let mut problems = Vec::new();
    if !log.missing.is_empty() {
        problems.push(format!(
            "{} missing tensor(s): {}",
            log.missing.len(),
            list(&log.missing)
        ));
    }
    if !log.bad_shape.is_empty() {
        problems.push(format!(
            "{} tensor(s) of the wrong shape (is the config right for this checkpoint?): {}",
            log.bad_shape.len(),
            list(&log.bad_shape)
        ));
    }
    if !unexpected.is_empty() {
        problems.push(format!(
            "{} unexpected tensor(s): {}",
            unexpected.len(),
            list(&unexpected)
        ));
    }
    if !problems.is_empty() {
        return Err(format_err(path, "tensors", problems.join("; ")));
    }
    Ok(model)
}

/// Builds the network from `weights` for inference, computing in `dtype`
/// (the tensors are converted; the norms always compute in f32).
pub fn build(weights: &Weights, cfg: &Pi05Config, dtype: DType, device: &Device) -> Result<Pi05> {
    build_over(&weights.tensors, &weights.path, cfg, dtype, device)
}

/// Turns the used tensors of `weights` into f32 variables in a new
/// `VarMap` (under openpi-pytorch names) and builds the network over them,
/// so that the trainer updates the network's parameters in place. With
/// `cfg.train_expert_only` the frozen backbone's variables are read
/// through detached views, so no gradient graph is built through it.
pub fn build_trainable(
    weights: &Weights,
    cfg: &Pi05Config,
    device: &Device,
) -> Result<(Pi05, VarMap)> {
    let varmap = VarMap::new();
    let mut vars = HashMap::with_capacity(weights.tensors.len());
    {
        let mut data = varmap.data().lock().expect("a fresh VarMap");
        for (name, t) in &weights.tensors {
            if IGNORED.contains(&name.as_str()) {
                continue;
            }
            let t = t
                .to_dtype(DType::F32)
                .and_then(|t| t.to_device(device))
                .map_err(|e| format_err(&weights.path, name, e.to_string()))?;
            let var =
                Var::from_tensor(&t).map_err(|e| format_err(&weights.path, name, e.to_string()))?;
            // With `train_expert_only` the network reads the frozen
            // backbone through detached views of its variables (the same
            // storage): the prefix's forward then records no autograd
            // graph, so its activations are freed as it goes instead of
            // being held for a backward pass that never reaches them (at
            // full size and batch 32, tens of GB).
            let frozen = cfg.train_expert_only && name.starts_with(super::model::BACKBONE_PREFIX);
            let view = if frozen {
                var.as_tensor().detach()
            } else {
                var.as_tensor().clone()
            };
            vars.insert(name.clone(), view);
            data.insert(name.clone(), var);
        }
    }
    let model = build_over(&vars, &weights.path, cfg, DType::F32, device)?;
    Ok((model, varmap))
}
