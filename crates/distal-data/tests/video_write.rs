//! distal's writer with `WriterOptions::video`: image features stored as
//! AV1 / H.264 mp4 (one per camera, many episodes each, rolled over by
//! size), read back by distal's decoder. LeRobot loading these is checked
//! by `tools/fixtures/gen_lerobot_video.py check-video`. Encoding needs
//! the `ffmpeg` feature (tests/video_backends.rs checks the error without
//! it); the frames are read back with every decoder.
#![cfg(feature = "ffmpeg")]

use distal_data::{
    Dataset, DatasetWriter, Dtype, FeatureSpec, Frame, RgbImage, VideoBackend, VideoCodec,
    WriterOptions,
};

const H: usize = 32;
const W: usize = 48;

fn image(ep: usize, fr: usize) -> RgbImage {
    let mut d = Vec::with_capacity(W * H * 3);
    for y in 0..H {
        for x in 0..W {
            d.push((128.0 + 100.0 * ((x as f64 + 2.0 * fr as f64) / 7.0 + ep as f64).sin()) as u8);
            d.push((128.0 + 100.0 * ((y as f64 - fr as f64) / 6.0).cos()) as u8);
            d.push((40 + 3 * (x + y) + 10 * ep).min(255) as u8);
        }
    }
    RgbImage::new(W as u32, H as u32, d).unwrap()
}

fn mae(a: &RgbImage, b: &RgbImage) -> f64 {
    let s: u64 = a
        .as_bytes()
        .iter()
        .zip(b.as_bytes())
        .map(|(&x, &y)| (x as i64 - y as i64).unsigned_abs())
        .sum();
    s as f64 / a.as_bytes().len() as f64
}

fn write(codec: VideoCodec, root: &std::path::Path, video_mb: Option<f64>) -> Vec<usize> {
    let lens = vec![6, 9, 5];
    let mut w = DatasetWriter::create_with(
        root,
        15,
        None,
        vec![
            FeatureSpec::float32("observation.state", 2),
            FeatureSpec::image("observation.images.cam", H, W),
        ],
        WriterOptions {
            video: Some(codec),
            ..Default::default()
        },
    )
    .unwrap();
    if let Some(mb) = video_mb {
        w.set_video_files_size_in_mb(mb).unwrap();
    }
    for (ep, &n) in lens.iter().enumerate() {
        for fr in 0..n {
            w.add_frame(
                Frame::new()
                    .with("observation.state", [ep as f32, fr as f32])
                    .with("observation.images.cam", image(ep, fr)),
            )
            .unwrap();
        }
        w.save_episode("task").unwrap();
    }
    w.finish().unwrap();
    lens
}

fn check(codec: VideoCodec, video_mb: Option<f64>) {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("ds");
    let lens = write(codec, &root, video_mb);
    let ds = Dataset::open(&root).unwrap();
    let cam = ds.feature("observation.images.cam").unwrap();
    assert_eq!(cam.dtype, Dtype::Video);
    let info = &cam.extra.iter().find(|(k, _)| k == "info").unwrap().1;
    assert_eq!(info["video.codec"], codec.info_name());
    assert_eq!(info["video.height"], H);
    assert!(ds.info().video_path.is_some());
    // Video stats are LeRobot's image stats of the frames before encoding.
    let st = &ds.stats().unwrap()["observation.images.cam"];
    assert_eq!(st.shape, vec![3, 1, 1]);
    let f = ds.read_frames(0..ds.num_frames(), None).unwrap();
    let imgs = f
        .column("observation.images.cam")
        .unwrap()
        .as_images()
        .unwrap();
    let mut worst = 0.0f64;
    let mut g = 0;
    for (ep, &n) in lens.iter().enumerate() {
        for fr in 0..n {
            assert_eq!(
                &f.column("observation.state").unwrap().as_f32().unwrap()[2 * g..2 * g + 2],
                &[ep as f32, fr as f32]
            );
            worst = worst.max(mae(&imgs[g], &image(ep, fr)));
            g += 1;
        }
    }
    eprintln!("{codec:?}: worst MAE vs the originals {worst:.2}");
    assert!(worst <= 8.0, "{codec:?}: MAE {worst}");
    // The native decoder reads what FFmpeg wrote as FFmpeg does (H.264:
    // builds with the feature leave its AV1 decoder out).
    if VideoBackend::NATIVE_AV1 || codec == VideoCodec::H264 {
        let native = Dataset::open(&root)
            .unwrap()
            .with_video_backend(VideoBackend::Native)
            .read_frames(0..ds.num_frames(), Some(&["observation.images.cam"]))
            .unwrap();
        let native = native
            .column("observation.images.cam")
            .unwrap()
            .as_images()
            .unwrap();
        for (i, (a, b)) in native.iter().zip(imgs).enumerate() {
            let e = mae(a, b);
            assert!(e <= 1.0, "{codec:?} frame {i}: native vs FFmpeg MAE {e}");
        }
    }
    // Episodes after the first start later in a shared file, or at 0 in
    // a new one after a rollover.
    let files: std::collections::BTreeSet<_> = (0..3)
        .map(|e| ds.video_file("observation.images.cam", e).unwrap())
        .collect();
    match video_mb {
        None => {
            assert_eq!(files.len(), 1);
            let t: Vec<f64> = ds
                .episodes()
                .iter()
                .map(|e| e.videos["observation.images.cam"].from_timestamp)
                .collect();
            assert_eq!(t, vec![0.0, 6.0 / 15.0, 1.0]);
        }
        Some(_) => assert_eq!(files.len(), 3, "{files:?}"),
    }
}

#[test]
fn av1_roundtrip() {
    check(VideoCodec::Av1, None);
}

#[test]
fn h264_roundtrip() {
    check(VideoCodec::H264, None);
}

#[test]
fn h264_rollover() {
    check(VideoCodec::H264, Some(0.0003));
}

#[test]
fn video_dtype_is_declared_as_image() {
    let tmp = tempfile::tempdir().unwrap();
    let e = DatasetWriter::create(
        tmp.path().join("x"),
        10,
        None,
        vec![FeatureSpec::new("cam", Dtype::Video, vec![8, 8, 3])],
    )
    .unwrap_err();
    assert!(e.to_string().contains("WriterOptions::video"), "{e}");
}
