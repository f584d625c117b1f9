//! The video decoders. Every decoder of the build decodes the
//! LeRobot-written fixtures to exactly PyAV's frames (the `*.rgb`
//! references): the native one (pure Rust demuxing, rav1d, OpenH264) in
//! the default build, FFmpeg's with the `ffmpeg` feature, so the two agree
//! on AV1, which the feature build cannot decode natively (it leaves rav1d
//! out); there the native decoder's H.264 frames and times are also
//! compared with FFmpeg's directly. Without the feature, FFmpeg-only work
//! (its decoder, encoding video) fails with an error that names the
//! feature, before writing anything.

use std::path::{Path, PathBuf};

use distal_data::{Dataset, RgbImage, VideoBackend, decode_all_frames_with, decode_frames_with};

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

fn walk(d: &Path, out: &mut Vec<PathBuf>) {
    let mut entries: Vec<PathBuf> = std::fs::read_dir(d)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    entries.sort();
    for p in entries {
        if p.is_dir() {
            walk(&p, out);
        } else if p.extension().is_some_and(|e| e == "mp4") {
            out.push(p);
        }
    }
}

/// Every mp4 of the LeRobot-written fixtures (AV1 and H.264, v3.0 and v2.1).
fn fixture_mp4s() -> Vec<PathBuf> {
    let mut out = Vec::new();
    for name in [
        "lerobot_v30_av1",
        "lerobot_v30_h264",
        "lerobot_v21_av1",
        "lerobot_v21_h264",
    ] {
        walk(&fixtures().join(name).join("videos"), &mut out);
    }
    assert_eq!(out.len(), 2 + 2 + 6 + 6, "{out:?}");
    out
}

/// (mean, max) absolute difference of two frames.
#[cfg_attr(not(feature = "ffmpeg"), allow(dead_code))]
fn diff(a: &RgbImage, b: &RgbImage) -> (f64, u8) {
    assert_eq!((a.width(), a.height()), (b.width(), b.height()));
    let (mut sum, mut max) = (0u64, 0u8);
    for (&x, &y) in a.as_bytes().iter().zip(b.as_bytes()) {
        let d = x.abs_diff(y);
        sum += u64::from(d);
        max = max.max(d);
    }
    (sum as f64 / a.as_bytes().len() as f64, max)
}

/// Whether this build's native decoder reads this mp4's codec.
fn native_reads(mp4: &Path) -> bool {
    VideoBackend::NATIVE_AV1 || !mp4.to_string_lossy().contains("_av1")
}

#[test]
fn native_decodes_every_frame_of_the_fixtures() {
    // v3.0: one mp4 per camera holds all 16 frames of the 3 episodes.
    for name in ["lerobot_v30_av1", "lerobot_v30_h264"] {
        let ds = Dataset::open(fixtures().join(name)).unwrap();
        let mp4 = ds.video_file("observation.images.top", 0).unwrap();
        if !native_reads(&mp4) {
            // The feature build says why, naming the file.
            let e = decode_all_frames_with(&mp4, 1, VideoBackend::Native).unwrap_err();
            let m = e.to_string();
            assert!(
                m.contains("file-000.mp4") && m.contains("`ffmpeg` feature"),
                "{m}"
            );
            continue;
        }
        let n = decode_all_frames_with(&mp4, 1, VideoBackend::Native).unwrap();
        assert_eq!(n as usize, ds.num_frames(), "{name}");
        // Presentation times 0, 1/fps, 2/fps, ... as FFmpeg reports them.
        let frames = decode_frames_with(&mp4, VideoBackend::Native).unwrap();
        let fps = f64::from(ds.info().fps);
        for (i, (t, _)) in frames.iter().enumerate() {
            assert!((t - i as f64 / fps).abs() < 1e-6, "{name} frame {i} at {t}");
        }
        // Any thread count gives the same frames.
        for threads in [0, 2] {
            let r = decode_all_frames_with(&mp4, threads, VideoBackend::Native).unwrap();
            assert_eq!(r as usize, frames.len());
        }
    }
}

/// Every decoder of the build gives exactly PyAV's frames (the fixtures'
/// `*.rgb` references, LeRobot's frame lookup) for every camera of every
/// video fixture.
#[test]
fn every_decoder_gives_exactly_pyavs_frames() {
    const CAMS: [&str; 2] = ["observation.images.top", "observation.images.wrist"];
    let mut checked = 0;
    for name in [
        "lerobot_v30_av1",
        "lerobot_v30_h264",
        "lerobot_v21_av1",
        "lerobot_v21_h264",
    ] {
        let mut backends = vec![];
        if VideoBackend::NATIVE_AV1 || !name.contains("av1") {
            backends.push(VideoBackend::Native);
        }
        if VideoBackend::FFMPEG_BUILT {
            backends.push(VideoBackend::Ffmpeg);
        }
        for b in backends {
            let ds = Dataset::open(fixtures().join(name))
                .unwrap()
                .with_video_backend(b);
            for cam in CAMS {
                let refs = std::fs::read(fixtures().join(format!("{name}.{cam}.rgb"))).unwrap();
                let f = ds.read_frames(0..ds.num_frames(), Some(&[cam])).unwrap();
                let got: Vec<u8> = f
                    .column(cam)
                    .unwrap()
                    .as_images()
                    .unwrap()
                    .iter()
                    .flat_map(|i| i.as_bytes().to_vec())
                    .collect();
                let differ = got.iter().zip(&refs).filter(|(a, b)| a != b).count();
                assert_eq!(got.len(), refs.len(), "{name} {cam} ({})", b.name());
                assert_eq!(
                    differ,
                    0,
                    "{name} {cam} ({}): bytes unlike PyAV's",
                    b.name()
                );
                checked += 1;
            }
        }
    }
    let per_decoder = if VideoBackend::FFMPEG_BUILT { 4 + 8 } else { 8 };
    assert_eq!(checked, per_decoder);
}

#[test]
fn backend_names_parse_and_resolve() {
    assert_eq!("native".parse::<VideoBackend>(), Ok(VideoBackend::Native));
    assert_eq!("FFmpeg".parse::<VideoBackend>(), Ok(VideoBackend::Ffmpeg));
    assert_eq!("auto".parse::<VideoBackend>(), Ok(VideoBackend::Auto));
    assert!("dav1d".parse::<VideoBackend>().is_err());
    let auto = VideoBackend::Auto.resolve();
    assert_eq!(auto == VideoBackend::Ffmpeg, VideoBackend::FFMPEG_BUILT);
    assert_eq!(VideoBackend::Native.resolve(), VideoBackend::Native);
}

#[cfg(feature = "ffmpeg")]
#[test]
fn native_decodes_as_ffmpeg() {
    let (mut worst_mean, mut worst_max, mut frames) = (0f64, 0u8, 0usize);
    for mp4 in fixture_mp4s() {
        if !native_reads(&mp4) {
            continue;
        }
        let native = decode_frames_with(&mp4, VideoBackend::Native).unwrap();
        let ff = decode_frames_with(&mp4, VideoBackend::Ffmpeg).unwrap();
        let name = mp4.strip_prefix(fixtures()).unwrap().display().to_string();
        assert_eq!(native.len(), ff.len(), "{name}: frame count");
        for (i, ((tn, a), (tf, b))) in native.iter().zip(&ff).enumerate() {
            assert!(
                (tn - tf).abs() < 1e-9,
                "{name} frame {i}: {tn} s vs FFmpeg {tf} s"
            );
            let (mean, max) = diff(a, b);
            assert!(mean <= 1.0, "{name} frame {i}: MAE {mean} vs FFmpeg");
            worst_mean = worst_mean.max(mean);
            worst_max = worst_max.max(max);
            frames += 1;
        }
    }
    eprintln!(
        "native vs FFmpeg over {frames} frames: worst MAE {worst_mean:.4}, \
         largest difference {worst_max}"
    );
    // Both H.264 decoders follow the standard bit-exactly and the RGB
    // conversion is libswscale's arithmetic: the frames are identical.
    assert_eq!(worst_max, 0, "native and FFmpeg frames differ");
}

#[cfg(not(feature = "ffmpeg"))]
#[test]
fn ffmpeg_only_work_names_the_feature() {
    use distal_data::{DatasetWriter, FeatureSpec, VideoCodec, WriterOptions};
    let mp4 = &fixture_mp4s()[0];
    let e = decode_all_frames_with(mp4, 1, VideoBackend::Ffmpeg).unwrap_err();
    assert!(matches!(e, distal_data::Error::Usage(_)), "{e:?}");
    assert!(e.to_string().contains("`ffmpeg` feature"), "{e}");
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("ds");
    for codec in [VideoCodec::Av1, VideoCodec::H264] {
        let e = DatasetWriter::create_with(
            &root,
            15,
            None,
            vec![FeatureSpec::image("observation.images.cam", 32, 32)],
            WriterOptions {
                video: Some(codec),
                ..Default::default()
            },
        )
        .unwrap_err();
        let m = e.to_string();
        assert!(
            m.contains("`ffmpeg` feature") && m.contains(codec.info_name()),
            "{m}"
        );
        assert!(!root.exists(), "nothing written");
        assert_eq!(std::fs::read_dir(tmp.path()).unwrap().count(), 0);
    }
}
