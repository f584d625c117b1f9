//! Shared test data: a small dataset with every dtype the writer takes.
#![allow(dead_code)]

use distal_data::{DatasetWriter, FeatureSpec, Frame, RgbImage, VideoBackend, WriterOptions};
use std::path::Path;

/// The video decoders this build has for a fixture (`av1` in its name:
/// AV1): the native one (for AV1 only without the `ffmpeg` feature), and
/// FFmpeg's with the feature.
pub fn video_backends(fixture: &str) -> Vec<VideoBackend> {
    let mut b = Vec::new();
    if VideoBackend::NATIVE_AV1 || !fixture.contains("av1") {
        b.push(VideoBackend::Native);
    }
    if VideoBackend::FFMPEG_BUILT {
        b.push(VideoBackend::Ffmpeg);
    }
    b
}

/// Copies the directory tree `from` to `to` (for broken copies of fixtures).
pub fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let t = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &t);
        } else {
            std::fs::copy(e.path(), t).unwrap();
        }
    }
}

pub const H: u32 = 12;
pub const W: u32 = 16;

pub fn features() -> Vec<FeatureSpec> {
    vec![
        FeatureSpec::float32("observation.state", 4).with_names(&["x", "y", "z", "w"]),
        FeatureSpec::image("observation.images.cam", H as usize, W as usize),
        FeatureSpec::float32("action", 2),
        FeatureSpec::float64("observation.f64", 3),
        FeatureSpec::int64("observation.counter", 2),
        FeatureSpec::string("observation.note"),
        FeatureSpec::float32("next.reward", 1),
        FeatureSpec::bool("next.done", 1),
        FeatureSpec::bool("next.success", 1),
    ]
}

pub fn image(ep: usize, fr: usize) -> RgbImage {
    let mut d = Vec::with_capacity((W * H * 3) as usize);
    for y in 0..H as usize {
        for x in 0..W as usize {
            d.push(((x * 13 + ep * 50 + fr * 7) % 256) as u8);
            d.push(((y * 17 + fr * 31) % 256) as u8);
            d.push(((x * y + ep * 3 + fr) * 5 % 256) as u8);
        }
    }
    RgbImage::new(W, H, d).unwrap()
}

pub fn state(ep: usize, fr: usize) -> [f32; 4] {
    let t = fr as f32;
    [
        ep as f32 + 0.25 * t,
        -t / 3.0,
        (t * 0.7).sin(),
        1e-3 * (ep * fr) as f32,
    ]
}

pub fn frame(ep: usize, fr: usize, len: usize) -> Frame {
    let last = fr + 1 == len;
    Frame::new()
        .with("observation.state", state(ep, fr))
        .with("observation.images.cam", image(ep, fr))
        .with("action", [(fr as f32).cos(), ep as f32 - 1.5])
        .with(
            "observation.f64",
            [
                fr as f64 * 1e-9,
                std::f64::consts::PI * ep as f64,
                -(fr as f64),
            ],
        )
        .with("observation.counter", [fr as i64 * 1000, -(ep as i64)])
        .with("observation.note", format!("ep{ep}-fr{fr}-ü"))
        .with("next.reward", if last { 1.0f32 } else { 0.0 })
        .with("next.done", last)
        .with("next.success", last && ep.is_multiple_of(2))
}

/// Episode plan: (length, per-frame task override).
pub fn plan() -> Vec<(usize, Vec<Option<&'static str>>)> {
    vec![
        (5, vec![None; 5]),
        (1, vec![None]),
        (
            7,
            vec![
                None,
                None,
                Some("stack the cups"),
                Some("stack the cups"),
                None,
                None,
                None,
            ],
        ),
        (3, vec![None; 3]),
    ]
}

pub const TASKS: [&str; 4] = [
    "push the block",
    "pick the cube",
    "push the block",
    "pick the cube",
];

/// Write the standard dataset; extras for episodes 0 and 2.
pub fn write(root: &Path, options: WriterOptions) -> distal_data::Result<()> {
    let mut w = DatasetWriter::create_with(root, 15, Some("distal_test"), features(), options)?;
    for (ep, (len, tasks)) in plan().into_iter().enumerate() {
        for (fr, t) in tasks.iter().enumerate().take(len) {
            let mut f = frame(ep, fr, len);
            if let Some(t) = t {
                f = f.with_task(*t);
            }
            w.add_frame(f)?;
        }
        if ep.is_multiple_of(2) {
            w.save_episode_with_extra(
                TASKS[ep],
                serde_json::json!({"success": true, "variant": format!("push_block/camera/{ep}"), "hidden": {"friction": 0.4}}),
            )?;
        } else {
            w.save_episode(TASKS[ep])?;
        }
    }
    w.finish()?;
    Ok(())
}
