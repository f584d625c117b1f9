//! `distal embed`: pi0.5 features of every frame of a LeRobot dataset, the
//! inputs of the kNN reward and the detectors.

use std::io::Read;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use candle_core::{Device, Tensor};
use clap::{Args, ValueEnum};
use distal_data::Dataset;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use sha2::{Digest, Sha256};

use super::policy::ModelArgs;
use crate::progress;
use distal::pipeline::pi05_inputs::{Pi05Features, embed_frames};

/// Which features (`--features`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum FeatureKind {
    /// SigLIP final-LayerNorm tokens mean-pooled over all patches of all
    /// present cameras (pre-LM, 1152-d for So400m).
    Siglip,
    /// PaliGemma LM outputs mean-pooled over the valid prefix tokens
    /// (images and prompt; 2048-d for Gemma 2B).
    PostLm,
}

impl From<FeatureKind> for Pi05Features {
    fn from(k: FeatureKind) -> Self {
        match k {
            FeatureKind::Siglip => Self::Siglip,
            FeatureKind::PostLm => Self::PostLm,
        }
    }
}

/// Embed the frames of a dataset with a pi0.5 checkpoint.
///
/// Writes E.safetensors with `features` (N, d) float32, `index` and
/// `episode_index` (N,) int64 (the frames embedded, in order). Results are
/// cached by content hash (of the weights, config, tokenizer, the dataset's
/// metadata and data files, the feature kind, prompt settings, image
/// padding and frame selection) under --cache-dir; a hit copies the cached
/// file.
#[derive(Args, Debug)]
#[command(after_help = "Examples:\n  \
    distal embed --model pi05_libero --dataset libero_train --features siglip --out train.safetensors\n  \
    distal embed --model ckpt --dataset deploy --features post-lm --max-frames 50000 --out deploy.safetensors")]
pub struct EmbedArgs {
    #[command(flatten)]
    pub model: ModelArgs,
    /// The LeRobot dataset (v3.0 or v2.1).
    #[arg(long, value_name = "PATH")]
    pub dataset: PathBuf,
    /// Which features.
    #[arg(long, value_enum, default_value = "siglip")]
    pub features: FeatureKind,
    /// Output file (written atomically).
    #[arg(long, value_name = "E.safetensors")]
    pub out: PathBuf,
    /// Frames per forward pass.
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    /// Embed at most this many frames, a seeded uniform subsample (the
    /// paper's reference set: 50000, seed 0), kept in frame order.
    #[arg(long, value_name = "N")]
    pub max_frames: Option<usize>,
    /// Seed of the subsample.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Cache directory [default: a .distal-embed-cache beside --out].
    #[arg(long, value_name = "DIR")]
    pub cache_dir: Option<PathBuf>,
    /// Recompute even on a cache hit.
    #[arg(long)]
    pub no_cache: bool,
}

fn hash_file(h: &mut Sha256, path: &Path) -> Result<()> {
    let mut f = std::fs::File::open(path).with_context(|| path.display().to_string())?;
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f
            .read(&mut buf)
            .with_context(|| path.display().to_string())?;
        if n == 0 {
            return Ok(());
        }
        h.update(&buf[..n]);
    }
}

fn hash_tree(h: &mut Sha256, dir: &Path, exts: &[&str]) -> Result<()> {
    let mut files = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).with_context(|| d.display().to_string())? {
            let p = e?.path();
            if p.is_dir() {
                stack.push(p);
            } else if exts.iter().any(|x| p.extension().is_some_and(|e| e == *x)) {
                files.push(p);
            }
        }
    }
    files.sort();
    for f in files {
        h.update(
            f.strip_prefix(dir)
                .unwrap_or(&f)
                .to_string_lossy()
                .as_bytes(),
        );
        hash_file(h, &f)?;
    }
    Ok(())
}

/// The cache key: every input that changes the features.
fn cache_key(a: &EmbedArgs, frames: &[usize]) -> Result<String> {
    let mut h = Sha256::new();
    // v2: non-square cameras are padded as the checkpoint's stack pads them
    // (`--image-padding auto`), no longer always as openpi does.
    h.update(b"distal-embed-v2\0");
    for f in ["config.json", "model.safetensors", "sizes.json"] {
        let p = a.model.model.join(f);
        if p.is_file() {
            h.update(f.as_bytes());
            hash_file(&mut h, &p)?;
        }
    }
    if a.features == FeatureKind::PostLm {
        let tok = a.model.checkpoint().tokenizer_path();
        if tok.is_file() {
            hash_file(&mut h, &tok)?;
        }
        hash_tree(&mut h, &a.model.model, &["json", "safetensors"])?;
        h.update(format!("{:?}", a.model.prompt_format).as_bytes());
    }
    // The dataset's content: metadata and the tabular data (videos are
    // addressed by the metadata that names them).
    hash_tree(
        &mut h,
        &a.dataset.join("meta"),
        &["json", "jsonl", "parquet"],
    )?;
    hash_tree(&mut h, &a.dataset.join("data"), &["parquet"])?;
    h.update(
        format!(
            "{:?}|{}|{:?}|{:?}",
            a.features, a.model.dtype, a.model.cameras, a.model.image_padding
        )
        .as_bytes(),
    );
    if a.model.device.is_gpu() {
        // GPU kernels round differently from the CPU's (CPU keys are as
        // before the `--device` option).
        h.update(b"|cuda");
    }
    for f in frames {
        h.update(f.to_le_bytes());
    }
    Ok(h.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

/// Runs `distal embed`.
pub fn run(a: &EmbedArgs) -> Result<()> {
    if a.batch == 0 {
        bail!("--batch must be positive");
    }
    // A missing GPU fails here, before the hashing and the dataset.
    let device = a.model.device()?;
    let ds = Dataset::open(&a.dataset)?;
    let n = ds.num_frames();
    let mut frames: Vec<usize> = (0..n).collect();
    if let Some(m) = a.max_frames
        && m < n
    {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(a.seed);
        frames.shuffle(&mut rng);
        frames.truncate(m);
        frames.sort_unstable();
    }
    if frames.is_empty() {
        bail!("{}: the dataset has no frames", a.dataset.display());
    }
    let cache_dir = a.cache_dir.clone().unwrap_or_else(|| {
        a.out
            .parent()
            .unwrap_or(Path::new("."))
            .join(".distal-embed-cache")
    });
    let key = {
        let sp = progress::spinner("hashing inputs");
        let k = cache_key(a, &frames)?;
        sp.finish_and_clear();
        k
    };
    let cached = cache_dir.join(format!("{key}.safetensors"));
    if !a.no_cache && cached.is_file() {
        let bytes = std::fs::read(&cached).with_context(|| cached.display().to_string())?;
        distal_core::atomic::write(&a.out, &bytes)?;
        eprintln!("cache hit: {} → {}", cached.display(), a.out.display());
        return Ok(());
    }

    let pb = progress::bar(frames.len() as u64, "embedding");
    let e = embed_frames(
        &a.model.checkpoint(),
        &device,
        &ds,
        &frames,
        a.features.into(),
        a.batch,
        &|n| pb.set_position(n as u64),
    )?;
    pb.finish_and_clear();
    let (feats, dim, index, episodes) = (e.features, e.dim, e.index, e.episode_index);

    let cpu = Device::Cpu;
    let rows = index.len();
    let tensors = [
        ("features", Tensor::from_vec(feats, (rows, dim), &cpu)?),
        ("index", Tensor::from_vec(index, rows, &cpu)?),
        ("episode_index", Tensor::from_vec(episodes, rows, &cpu)?),
    ];
    let pending = distal_core::atomic::PendingFile::new(&a.out)?;
    candle_core::safetensors::save(
        &tensors.iter().map(|(k, v)| (*k, v.clone())).collect(),
        pending.path(),
    )
    .with_context(|| a.out.display().to_string())?;
    let bytes = std::fs::read(pending.path()).map_err(|e| pending.error(e))?;
    pending.commit()?;
    if !a.no_cache {
        std::fs::create_dir_all(&cache_dir).with_context(|| cache_dir.display().to_string())?;
        distal_core::atomic::write(&cached, &bytes)?;
    }
    eprintln!(
        "embedded {rows} frames ({dim}-d {:?} features) → {}",
        a.features,
        a.out.display()
    );
    Ok(())
}
