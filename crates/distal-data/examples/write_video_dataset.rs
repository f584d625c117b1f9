//! Write a small dataset with video features (AV1 or H.264 mp4) with
//! distal-data, plus the values and original images as JSON, for
//! `tools/fixtures/gen_lerobot_video.py check-video DIR` to load through
//! LeRobot and compare.
//!
//! Run: `cargo run -p distal-data --release --features ffmpeg --example write_video_dataset -- DIR av1|h264 [VIDEO_MB]`
//! (encoding needs the `ffmpeg` feature; without it the example stops with
//! an error naming it)
//! (writes `DIR/dataset/` and `DIR/expected.json`; VIDEO_MB sets
//! `video_files_size_in_mb`, small to exercise mp4 rollover).

use distal_data::{DatasetWriter, FeatureSpec, Frame, RgbImage, VideoCodec, WriterOptions};
use serde_json::json;

const H: u32 = 32;
const W: u32 = 48;
const FPS: u32 = 15;
const CAMS: [&str; 2] = ["observation.images.top", "observation.images.wrist"];

/// Smooth content (video-codec friendly) that moves per frame.
fn image(cam: usize, ep: usize, fr: usize) -> RgbImage {
    let mut d = Vec::with_capacity((W * H * 3) as usize);
    for y in 0..H as usize {
        for x in 0..W as usize {
            let (xf, yf) = (x as f64, y as f64);
            d.push((128.0 + 100.0 * ((xf + 2.0 * fr as f64) / 7.0 + ep as f64).sin()) as u8);
            d.push((128.0 + 100.0 * ((yf - fr as f64) / 6.0 + cam as f64).cos()) as u8);
            d.push((40.0 + 3.0 * (xf + yf) + 10.0 * ep as f64).min(255.0) as u8);
        }
    }
    RgbImage::new(W, H, d).expect("sizes match")
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let usage = "usage: write_video_dataset DIR av1|h264 [VIDEO_MB]";
    let dir = std::path::PathBuf::from(args.next().ok_or(usage)?);
    let codec: VideoCodec = args.next().ok_or(usage)?.parse()?;
    std::fs::create_dir_all(&dir)?;
    let mut features = vec![FeatureSpec::float32("observation.state", 2)];
    for c in CAMS {
        features.push(FeatureSpec::image(c, H as usize, W as usize));
    }
    features.push(FeatureSpec::bool("next.success", 1));
    let opts = WriterOptions {
        video: Some(codec),
        ..WriterOptions::default()
    };
    let mut w = DatasetWriter::create_with(
        dir.join("dataset"),
        FPS,
        Some("distal_test"),
        features,
        opts,
    )?;
    if let Some(mb) = args.next() {
        // Through the info.json the writer copies from: a small limit rolls
        // the mp4 files over.
        w.set_video_files_size_in_mb(mb.parse()?)?;
    }
    let mut frames = Vec::new();
    let mut g = 0usize;
    for (ep, (n, task)) in [
        (6, "push the block"),
        (9, "pick the cube"),
        (5, "push the block"),
    ]
    .into_iter()
    .enumerate()
    {
        for fr in 0..n {
            let state = [ep as f32 + fr as f32 * 0.25, -(fr as f32)];
            let mut f = Frame::new()
                .with("observation.state", state)
                .with("next.success", fr == n - 1 && ep != 1);
            let mut rec = json!({
                "index": g, "episode_index": ep, "frame_index": fr, "task": task,
                "observation.state": state,
            });
            for (ci, c) in CAMS.iter().enumerate() {
                let img = image(ci, ep, fr);
                rec[*c] = json!(hex(img.as_bytes()));
                f = f.with(*c, img);
            }
            w.add_frame(f)?;
            frames.push(rec);
            g += 1;
        }
        w.save_episode(task)?;
    }
    w.finish()?;
    let exp = json!({
        "codec": format!("{codec:?}"),
        "cameras": CAMS,
        "fps": FPS,
        "frames": frames,
    });
    std::fs::write(dir.join("expected.json"), exp.to_string())?;
    println!("wrote {}", dir.join("dataset").display());
    Ok(())
}
