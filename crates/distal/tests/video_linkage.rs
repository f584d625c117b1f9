//! The default build needs no system FFmpeg (issue 22): without the
//! `ffmpeg` feature, neither the `distal` binary nor this test program
//! (which decodes the fixtures' AV1 and H.264 through distal-data) links
//! libavcodec, libavformat, libavutil or libswscale; with the feature,
//! both do. So the test fails wherever the claim does not hold.

#![cfg(target_os = "linux")]

use std::path::PathBuf;

use distal_data::VideoBackend;

const FFMPEG_LIBS: [&str; 4] = [
    "libavcodec.so",
    "libavformat.so",
    "libavutil.so",
    "libswscale.so",
];

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../distal-data/tests/fixtures")
        .join(name)
        .join("videos/observation.images.top/chunk-000/file-000.mp4")
}

#[test]
fn ffmpeg_is_linked_only_with_the_feature() {
    // Decode both codecs, so the video code is in this program and running.
    for name in ["lerobot_v30_av1", "lerobot_v30_h264"] {
        let n = distal_data::decode_all_frames(&fixture(name), 1).unwrap();
        assert_eq!(n, 16, "{name}");
    }
    let maps = std::fs::read_to_string("/proc/self/maps").expect("/proc/self/maps");
    let mapped: Vec<&str> = maps
        .lines()
        .filter_map(|l| l.split_whitespace().nth(5))
        .filter(|p| FFMPEG_LIBS.iter().any(|lib| p.contains(lib)))
        .collect();
    assert_eq!(
        !mapped.is_empty(),
        VideoBackend::FFMPEG_BUILT,
        "FFmpeg libraries mapped into this test program: {mapped:?} (ffmpeg feature: {})",
        VideoBackend::FFMPEG_BUILT
    );
    // The binary's dynamic section names every library it needs (ELF
    // DT_NEEDED strings such as "libavcodec.so.59").
    let bin = std::fs::read(env!("CARGO_BIN_EXE_distal")).unwrap();
    let needed: Vec<&str> = FFMPEG_LIBS
        .iter()
        .copied()
        .filter(|lib| bin.windows(lib.len()).any(|w| w == lib.as_bytes()))
        .collect();
    if VideoBackend::FFMPEG_BUILT {
        assert!(!needed.is_empty(), "an FFmpeg build of distal needs libav*");
    } else {
        assert!(
            needed.is_empty(),
            "the default distal binary needs {needed:?}"
        );
    }
}
