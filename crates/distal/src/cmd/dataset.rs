//! `distal dataset`: look at LeRobot datasets (v3.0 and v2.1).

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use distal_data::Dataset;

use crate::progress;

/// LeRobot datasets (codebase v3.0 and v2.1; images in parquet or mp4 video).
#[derive(Subcommand, Debug)]
pub enum DatasetCommand {
    /// Print a dataset's features, cameras, episodes and success rate per task.
    ///
    /// Success per episode comes from the first that exists: a `next.success`
    /// or `success` column (an episode succeeded if any frame is true); an
    /// episode-level `success` field (episode metadata, or distal's
    /// meta/distal_episodes.jsonl); the --success-file mapping. Without any,
    /// the success column reads "n/a" and the reason is printed.
    #[command(after_help = "Examples:\n  \
        distal dataset info runs/x/deploy\n  \
        distal dataset info ~/lerobot/pusht --success-file labels.csv\n  \
        distal dataset info runs/x/deploy --json")]
    Info(InfoArgs),
    /// Decode an episode's camera frames and write them as PNGs.
    ///
    /// Writes DIR/<camera>/frame_NNNNNN.png for each camera (all of them, or
    /// those named by --camera), decoding mp4 videos at the frames'
    /// timestamps exactly as LeRobot looks them up.
    #[command(after_help = "Examples:\n  \
        distal dataset frames runs/x/deploy --episode 3 --out /tmp/ep3\n  \
        distal dataset frames data/pusht --episode 0 --out /tmp/ep0 --camera observation.image")]
    Frames(FramesArgs),
    /// Frames/s of distal's video decoder on an mp4 (decode + RGB conversion).
    ///
    /// Decodes every frame of FILE --repeat times with --decoder-threads
    /// threads and prints one JSON line: {"frames": …, "seconds": …, "fps": …,
    /// "decoder": …}.
    #[command(after_help = "Examples:\n  \
        distal dataset bench-decode videos/observation.images.top/chunk-000/file-000.mp4 --decoder-threads 1\n  \
        distal dataset bench-decode file-000.mp4 --decoder native   # the pure-Rust decoder in an FFmpeg build")]
    BenchDecode(BenchDecodeArgs),
}

/// Arguments of `distal dataset info`.
#[derive(Args, Debug)]
pub struct InfoArgs {
    /// The dataset root (the directory holding meta/ and data/).
    pub path: PathBuf,
    /// Success mapping (JSON {"episode": bool} / list, or CSV with
    /// episode_index,success columns), used when the dataset has no labels.
    #[arg(long, value_name = "FILE")]
    pub success_file: Option<PathBuf>,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
}

/// Arguments of `distal dataset frames`.
#[derive(Args, Debug)]
pub struct FramesArgs {
    /// The dataset root.
    pub path: PathBuf,
    /// The episode index.
    #[arg(long, value_name = "E")]
    pub episode: usize,
    /// Output directory (created; existing PNGs of the same names are replaced).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Only these cameras (repeatable; default: all).
    #[arg(long, value_name = "KEY")]
    pub camera: Vec<String>,
}

/// Arguments of `distal dataset bench-decode`.
#[derive(Args, Debug)]
pub struct BenchDecodeArgs {
    /// An mp4 file.
    pub file: PathBuf,
    /// Decoder threads (0: the decoder's choice; the native H.264 decoder
    /// uses one).
    #[arg(long, default_value_t = 1)]
    pub decoder_threads: usize,
    /// Which decoder: native (pure Rust: AV1 and H.264), ffmpeg (the system
    /// FFmpeg; only in a build with `--features ffmpeg`), or auto (ffmpeg
    /// when built in, else native).
    #[arg(long, default_value = "auto", value_name = "auto|native|ffmpeg")]
    pub decoder: distal_data::VideoBackend,
    /// Decode the whole file this many times.
    #[arg(long, default_value_t = 3)]
    pub repeat: usize,
}

pub fn run(cmd: &DatasetCommand) -> Result<()> {
    match cmd {
        DatasetCommand::Info(a) => info(a),
        DatasetCommand::Frames(a) => frames(a),
        DatasetCommand::BenchDecode(a) => bench_decode(a),
    }
}

fn open(path: &std::path::Path) -> Result<Dataset> {
    Dataset::open(path).with_context(|| format!("cannot open the dataset at {}", path.display()))
}

fn info(a: &InfoArgs) -> Result<()> {
    let ds = open(&a.path)?;
    let labels = ds.success_labels(a.success_file.as_deref());
    let variants = ds.variant_names()?;
    // Per task: episodes and successes (an episode counts for each of its tasks).
    let mut per_task: BTreeMap<&str, (usize, usize)> = BTreeMap::new();
    for (e, ep) in ds.episodes().iter().enumerate() {
        for t in &ep.tasks {
            let s = per_task.entry(t.as_str()).or_default();
            s.0 += 1;
            if let Ok(l) = &labels {
                s.1 += l.success[e] as usize;
            }
        }
    }
    let cameras: Vec<_> = ds
        .cameras()
        .into_iter()
        .map(|f| {
            let codec = f
                .extra
                .iter()
                .find(|(k, _)| k == "info")
                .and_then(|(_, v)| v.get("video.codec"))
                .and_then(|v| v.as_str())
                .map(str::to_string);
            (f.name.clone(), f.dtype.to_string(), f.shape.clone(), codec)
        })
        .collect();
    if a.json {
        let v = serde_json::json!({
            "root": ds.root(),
            "codebase_version": ds.info().codebase_version,
            "robot_type": ds.info().robot_type,
            "fps": ds.fps(),
            "episodes": ds.num_episodes(),
            "frames": ds.num_frames(),
            "features": ds.features().iter().map(|f| serde_json::json!({
                "name": f.name, "dtype": f.dtype.to_string(), "shape": f.shape,
            })).collect::<Vec<_>>(),
            "cameras": cameras.iter().map(|(n, d, s, c)| serde_json::json!({
                "name": n, "dtype": d, "shape": s, "codec": c,
            })).collect::<Vec<_>>(),
            "success_source": labels.as_ref().ok().map(|l| l.source.clone()),
            "success_error": labels.as_ref().err().map(|e| e.to_string()),
            "tasks": per_task.iter().map(|(t, (n, s))| serde_json::json!({
                "task": t, "episodes": n,
                "success_rate": labels.is_ok().then(|| *s as f64 / *n as f64),
            })).collect::<Vec<_>>(),
            "episode_table": ds.episodes().iter().enumerate().map(|(e, ep)| serde_json::json!({
                "episode_index": e, "length": ep.length, "tasks": ep.tasks,
                "success": labels.as_ref().ok().map(|l| l.success[e]),
                "variant": variants.as_ref().and_then(|v| v[e].clone()),
            })).collect::<Vec<_>>(),
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    let i = ds.info();
    println!("{}", ds.root().display());
    println!(
        "  LeRobot {}  robot {}  {} fps  {} episodes  {} frames  {} tasks",
        i.codebase_version,
        i.robot_type.as_deref().unwrap_or("-"),
        ds.fps(),
        ds.num_episodes(),
        ds.num_frames(),
        ds.tasks().len()
    );
    println!("features:");
    for f in ds.features() {
        let names = match &f.names {
            Some(serde_json::Value::Array(a)) if a.len() <= 8 => format!(
                "  {}",
                a.iter()
                    .map(|x| x.as_str().map_or_else(|| x.to_string(), str::to_string))
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
            _ => String::new(),
        };
        println!("  {:<36} {:<8} {:?}{names}", f.name, f.dtype, f.shape);
    }
    println!("cameras:");
    if cameras.is_empty() {
        println!("  (none)");
    }
    for (n, d, s, c) in &cameras {
        let how = match (d.as_str(), c) {
            ("video", Some(c)) => format!("video ({c} mp4)"),
            ("video", None) => "video (mp4)".to_string(),
            _ => "PNG/JPEG in parquet".to_string(),
        };
        println!("  {n:<36} {}x{}  {how}", s[1], s[0]);
    }
    match &labels {
        Ok(l) => println!("success: from {}", l.source),
        Err(e) => println!("success: n/a ({e})"),
    }
    println!("tasks:");
    for (t, (n, s)) in &per_task {
        let rate = if labels.is_ok() {
            format!("{:5.1}% ({s}/{n})", 100.0 * *s as f64 / *n as f64)
        } else {
            format!("  n/a ({n} episodes)")
        };
        println!("  {rate}  {t}");
    }
    println!("episodes:");
    println!(
        "  {:>6} {:>7} {:>8}  {:<20} tasks",
        "index", "frames", "success", "variant"
    );
    for (e, ep) in ds.episodes().iter().enumerate() {
        let s = match &labels {
            Ok(l) => if l.success[e] { "yes" } else { "no" }.to_string(),
            Err(_) => "n/a".into(),
        };
        let v = variants
            .as_ref()
            .and_then(|v| v[e].clone())
            .unwrap_or_else(|| "-".into());
        println!(
            "  {e:>6} {:>7} {s:>8}  {v:<20} {}",
            ep.length,
            ep.tasks.join(" | ")
        );
    }
    Ok(())
}

fn frames(a: &FramesArgs) -> Result<()> {
    let ds = open(&a.path)?;
    let all: Vec<String> = ds.cameras().iter().map(|f| f.name.clone()).collect();
    if all.is_empty() {
        bail!("{}: the dataset has no camera features", a.path.display());
    }
    let cams: Vec<String> = if a.camera.is_empty() {
        all.clone()
    } else {
        for c in &a.camera {
            if !all.contains(c) {
                bail!("no camera {c:?}; the cameras are: {}", all.join(", "));
            }
        }
        a.camera.clone()
    };
    let ep = ds.episode(a.episode)?.clone();
    let pb = progress::bar((ep.length * cams.len()) as u64, "frames");
    // On failure, what this run created is removed again (the PNGs it wrote,
    // then the directories it made, deepest first), so a failed run leaves
    // no partial output and no empty camera folders.
    let mut created_dirs: Vec<std::path::PathBuf> = Vec::new();
    let mut written_files: Vec<std::path::PathBuf> = Vec::new();
    let result = (|| -> Result<()> {
        for cam in &cams {
            let dir = a.out.join(cam);
            let mut missing: Vec<std::path::PathBuf> = dir
                .ancestors()
                .take_while(|d| !d.as_os_str().is_empty() && !d.exists())
                .map(|d| d.to_path_buf())
                .collect();
            missing.reverse();
            std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
            created_dirs.extend(missing);
            for batch in ds.stream_episode(a.episode, Some(&[cam.as_str()]), 32)? {
                let b = batch?;
                let imgs = b
                    .column(cam)
                    .and_then(|c| c.as_images())
                    .context("camera column")?;
                for (k, img) in imgs.iter().enumerate() {
                    let path = dir.join(format!("frame_{:06}.png", b.frame_index[k]));
                    let png = distal_data::encode_png(img)?;
                    distal_core::atomic::write(&path, &png)
                        .with_context(|| format!("writing {}", path.display()))?;
                    written_files.push(path);
                    pb.inc(1);
                }
            }
        }
        Ok(())
    })();
    if let Err(e) = result {
        pb.finish_and_clear();
        for f in written_files.iter().rev() {
            let _ = std::fs::remove_file(f);
        }
        for d in created_dirs.iter().rev() {
            let _ = std::fs::remove_dir(d);
        }
        return Err(e);
    }
    let written = written_files.len();
    pb.finish_and_clear();
    println!(
        "wrote {written} PNGs of episode {} ({} frames x {} camera(s)) under {}",
        a.episode,
        ep.length,
        cams.len(),
        a.out.display()
    );
    Ok(())
}

fn bench_decode(a: &BenchDecodeArgs) -> Result<()> {
    if a.repeat == 0 {
        bail!("--repeat must be positive");
    }
    let decode = || distal_data::decode_all_frames_with(&a.file, a.decoder_threads, a.decoder);
    // Warm-up (page cache, codec init), not timed.
    decode()?;
    let t = Instant::now();
    let mut frames = 0u64;
    for _ in 0..a.repeat {
        frames += decode()?;
    }
    let s = t.elapsed().as_secs_f64();
    println!(
        "{}",
        serde_json::json!({
            "file": a.file, "decoder_threads": a.decoder_threads, "repeat": a.repeat,
            "frames": frames, "seconds": s, "fps": frames as f64 / s,
            "decoder": a.decoder.name(),
        })
    );
    Ok(())
}
