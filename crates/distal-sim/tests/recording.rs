//! Recorded datasets round-trip through the LeRobot reader of distal-data.

use distal_data::Dataset;
use distal_sim::record::{self, EpisodeSummary};
use distal_sim::{Env, Variant};

#[test]
fn recorded_demos_read_back_identically() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("demos");
    let cfg = record::recording_config(32, 24);
    let mut writer = distal_data::DatasetWriter::create(
        &root,
        record::FPS,
        Some("distal_sim"),
        record::features(&cfg),
    )
    .unwrap();
    let variants: [Variant; 3] = [
        "push_block".parse().unwrap(),
        "cap_pull/light/2".parse().unwrap(),
        "push_block".parse().unwrap(),
    ];
    let mut summaries = Vec::new();
    for (i, v) in variants.iter().enumerate() {
        let mut env = Env::new(*v, 40 + i as u64, cfg);
        // The second push_block episode is discarded: only two are saved.
        let keep_it = i < 2;
        let (s, saved) = record::record_episode(
            &mut writer,
            &mut env,
            |_, env| env.expert_action(),
            |_| keep_it,
        )
        .unwrap();
        assert_eq!(saved, keep_it);
        summaries.push(s);
    }
    writer.finish().unwrap();

    let ds = Dataset::open(&root).unwrap();
    assert_eq!(ds.num_episodes(), 2);
    assert_eq!(ds.num_frames(), summaries[0].steps + summaries[1].steps);
    for (e, s) in summaries.iter().take(2).enumerate() {
        let extra: EpisodeSummary =
            serde_json::from_value(ds.episode_extra(e).unwrap().clone()).unwrap();
        assert_eq!(&extra, s);
        assert!(s.success, "{}: the expert succeeds on this seed", s.variant);
        let frames = ds.read_episode(e, None).unwrap();
        // Replaying the episode reproduces every recorded image, state and action.
        let mut env = Env::new(s.variant.parse().unwrap(), s.seed, cfg);
        let scene = frames.columns[record::SCENE_KEY].as_images().unwrap();
        let wrist = frames.columns[record::WRIST_KEYS[1]].as_images().unwrap();
        let state = frames.columns["observation.state"].as_f32().unwrap();
        let action = frames.columns["action"].as_f32().unwrap();
        let success = frames.columns["next.success"].as_bool().unwrap();
        for t in 0..s.steps {
            let obs = env.observe();
            assert_eq!(
                scene[t].as_bytes(),
                &obs.scene.rgb[..],
                "episode {e} frame {t}"
            );
            assert_eq!(
                wrist[t].as_bytes(),
                &obs.wrists[1].rgb[..],
                "episode {e} frame {t}"
            );
            assert_eq!(&state[t * 8..(t + 1) * 8], &obs.state[..]);
            let a = env.expert_action();
            assert_eq!(&action[t * 8..(t + 1) * 8], &a[..]);
            env.step(&a);
            assert_eq!(
                success[t],
                t + 1 == s.steps,
                "next.success only on the last frame"
            );
        }
    }
    assert_eq!(ds.tasks().len(), 2);
}
