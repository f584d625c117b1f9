//! Write a small dataset with distal-data, plus the values it holds as
//! plain JSON, for `tools/fixtures/check_lerobot_roundtrip.py check DIR`
//! to load through LeRobot and compare.
//!
//! Run: `cargo run -p distal-data --release --example write_check_dataset -- DIR [MB [CHUNKS]]`
//! (writes `DIR/dataset/` and `DIR/expected.json`; DIR must not hold a
//! dataset already; MB and CHUNKS set `data_files_size_in_mb` and
//! `chunks_size`, to exercise file rollover).

use distal_data::{DatasetWriter, FeatureSpec, Frame, RgbImage, WriterOptions};
use serde_json::json;

const H: u32 = 24;
const W: u32 = 32;
const FPS: u32 = 20;

fn image(ep: usize, fr: usize) -> RgbImage {
    let mut d = Vec::with_capacity((W * H * 3) as usize);
    for y in 0..H as usize {
        for x in 0..W as usize {
            d.push(((x * 9 + ep * 60 + fr * 5) % 256) as u8);
            d.push(((y * 11 + fr * 23) % 256) as u8);
            d.push(((x * y * 3 + ep * 17 + fr * 29) % 256) as u8);
        }
    }
    RgbImage::new(W, H, d).expect("sizes match")
}

/// (length, default task, a per-frame task override from frame k on)
type Episode = (usize, &'static str, Option<(usize, &'static str)>);

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let dir = std::path::PathBuf::from(
        std::env::args()
            .nth(1)
            .ok_or("usage: write_check_dataset DIR")?,
    );
    std::fs::create_dir_all(&dir)?;
    let root = dir.join("dataset");
    let features = vec![
        FeatureSpec::float32("observation.state", 3).with_names(&["x", "y", "theta"]),
        FeatureSpec::image("observation.images.top", H as usize, W as usize),
        FeatureSpec::float32("action", 2).with_names(&["vx", "vy"]),
        FeatureSpec::float64("observation.f64", 2),
        FeatureSpec::int64("observation.counter", 2),
        FeatureSpec::string("observation.note"),
        FeatureSpec::float32("next.reward", 1),
        FeatureSpec::bool("next.done", 1),
        FeatureSpec::bool("next.success", 1),
    ];
    // Optional: a small data_files_size_in_mb and chunks_size, to check
    // that LeRobot follows distal's file rollover.
    let mut opts = WriterOptions::default();
    if let Some(mb) = std::env::args().nth(2) {
        opts.data_files_size_in_mb = mb.parse()?;
    }
    if let Some(c) = std::env::args().nth(3) {
        opts.chunks_size = c.parse()?;
    }
    let mut w = DatasetWriter::create_with(&root, FPS, Some("distal_tabletop"), features, opts)?;
    // (length, default task, per-frame override from frame k on)
    let plan: [Episode; 4] = [
        (6, "push the block to the goal", None),
        (1, "pick up the cube", None),
        (9, "push the block to the goal", Some((4, "stack the cups"))),
        (130, "pick up the cube", None), // > 100 frames: LeRobot samples images for stats
    ];
    let mut frames = Vec::new();
    let mut episodes = Vec::new();
    let mut index = 0usize;
    for (ep, (len, task, over)) in plan.iter().enumerate() {
        for fr in 0..*len {
            let t = fr as f32;
            let state = [ep as f32 + 0.1 * t, (0.3 * t).sin(), -t / 7.0];
            let action = [(0.2 * t).cos(), 0.5 - ep as f32];
            let f64s = [fr as f64 / 3.0, -1e-7 * ep as f64];
            let counter = [fr as i64, 1_000_000_007 * ep as i64];
            let note = format!("ep{ep} frame{fr} ✓");
            let last = fr + 1 == *len;
            let reward = if last { 1.0f32 } else { -0.01 };
            let success = last && ep != 1;
            let img = image(ep, fr);
            let frame_task = match over {
                Some((k, t2)) if fr >= *k => *t2,
                _ => *task,
            };
            let mut frame = Frame::new()
                .with("observation.state", state)
                .with("observation.images.top", img.clone())
                .with("action", action)
                .with("observation.f64", f64s)
                .with("observation.counter", counter)
                .with("observation.note", note.as_str())
                .with("next.reward", reward)
                .with("next.done", last)
                .with("next.success", success);
            if frame_task != *task {
                frame = frame.with_task(frame_task);
            }
            w.add_frame(frame)?;
            frames.push(json!({
                "index": index,
                "episode_index": ep,
                "frame_index": fr,
                "timestamp": (fr as f64 / FPS as f64) as f32,
                "task": frame_task,
                "observation.state": state,
                "action": action,
                "observation.f64": f64s,
                "observation.counter": counter,
                "observation.note": note,
                "next.reward": reward,
                "next.done": last,
                "next.success": success,
                "observation.images.top": hex(img.as_bytes()),
            }));
            index += 1;
        }
        let extra = json!({"success": ep != 1, "variant": format!("push_block/camera/{ep}"), "hidden": {"friction": 0.4 + ep as f64 / 10.0}});
        w.save_episode_with_extra(task, extra.clone())?;
        episodes.push(json!({"length": len, "extra": extra}));
    }
    w.finish()?;
    let expected = json!({
        "fps": FPS,
        "robot_type": "distal_tabletop",
        "frames": frames,
        "episodes": episodes,
    });
    std::fs::write(dir.join("expected.json"), serde_json::to_string(&expected)?)?;
    println!(
        "wrote {} and {}",
        root.display(),
        dir.join("expected.json").display()
    );
    Ok(())
}
