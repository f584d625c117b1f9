//! Expert-only fine-tuning with the frozen prefix computed once per frame
//! and prompt (`PolicyTrainConfig::prefix_cache`) trains the same weights
//! as recomputing the prefix every step, with and without advantage labels
//! and their dropout, and with several flow samples: the per-step losses
//! agree to 1e-5 relative, the weights to 1% of their update (Adam
//! normalises gradients, so f32 rounding of the prefix, computed in other
//! batches, moves near-zero gradients' updates the most).

use candle_core::Device;
use candle_nn::VarMap;
use distal::experiment::ExperimentConfig;
use distal::pipeline::frames::FrameStore;
use distal::pipeline::policy_train::{
    Conditioning, PolicyTrainConfig, PrefixCacheMode, TokenCache, train_policy,
};
use distal::pipeline::recording::record_demos;
use distal_data::Dataset;
use distal_nn::mini_pi05::MiniPi05;
use distal_nn::tokenizer::WordTokenizer;
use distal_nn::train::TrainConfig;

fn weights(vm: &VarMap) -> Vec<(String, Vec<f32>)> {
    let data = vm.data().lock().unwrap();
    let mut out: Vec<(String, Vec<f32>)> = data
        .iter()
        .map(|(k, v)| {
            (
                k.clone(),
                v.as_tensor()
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap(),
            )
        })
        .collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

#[test]
fn the_cached_prefix_trains_the_same_expert() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = ExperimentConfig::tiny();
    let data = tmp.path().join("demos");
    record_demos(
        &cfg.task_kinds().unwrap(),
        2,
        3,
        distal_sim::record::recording_config(cfg.image_size, cfg.image_size),
        &data,
    )
    .unwrap();
    let store = FrameStore::load_cameras(&Dataset::open(&data).unwrap(), 1).unwrap();
    let tok = WordTokenizer::build(
        store.episodes.iter().map(|e| e.instruction.as_str()),
        cfg.prompt_len().unwrap(),
    );
    let mut pcfg = cfg.policy_config(tok.len(), tok.max_len);
    pcfg.state_dim = distal_sim::STATE_DIM;
    pcfg.cameras = 1;
    let base_vm = VarMap::new();
    let base = MiniPi05::new(&base_vm, &pcfg, 5, &Device::Cpu).unwrap();
    let cache = TokenCache::build(&base, &store, &|_| {}).unwrap();
    let frames: Vec<usize> = (0..store.len()).step_by(2).collect();
    let labels: Vec<bool> = (0..store.len()).map(|f| f % 3 == 0).collect();
    for (what, cond, samples) in [
        ("no labels", Conditioning::None, 1),
        (
            "labels, dropout 0.3",
            Conditioning::Advantage {
                labels: labels.clone(),
                dropout: 0.3,
            },
            1,
        ),
        (
            "labels, dropout 0.3, 3 flow samples",
            Conditioning::Advantage {
                labels: labels.clone(),
                dropout: 0.3,
            },
            3,
        ),
    ] {
        let run = |prefix_cache: PrefixCacheMode| {
            let tcfg = PolicyTrainConfig {
                train: TrainConfig {
                    steps: 6,
                    batch_size: 8,
                    lr: 1e-3,
                    warmup_steps: 1,
                    shards: 2,
                    seed: 9,
                    ..TrainConfig::default()
                },
                expert_only: true,
                flow_samples: samples,
                prefix_cache,
            };
            let (vm, losses) = train_policy(
                &store,
                &frames,
                &tok,
                &pcfg,
                &tcfg,
                Some(&base_vm),
                &cond,
                Some(&cache),
                &mut |_| {},
            )
            .unwrap();
            (weights(&vm), losses)
        };
        let (cached, lc) = run(PrefixCacheMode::Always);
        let (fresh, lf) = run(PrefixCacheMode::Never);
        for (a, b) in lc.iter().zip(&lf) {
            assert!(
                (a - b).abs() <= 1e-5 * b.abs().max(1e-3),
                "{what}: losses {lc:?} vs {lf:?}"
            );
        }
        let mut moved = false;
        let base_w = weights(&base_vm);
        let mut worst = 0f32;
        for (((name, a), (_, b)), (_, w0)) in cached.iter().zip(&fresh).zip(&base_w) {
            // The prefix is computed in other batches, so it differs at f32
            // rounding; Adam normalises the gradients, so measure the
            // weights' difference against the size of their update.
            let update = b
                .iter()
                .zip(w0)
                .fold(0f32, |m, (x, y)| m.max((x - y).abs()));
            let err = a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs()));
            if update > 0.0 {
                worst = worst.max(err / update);
            }
            assert!(
                err <= 1e-2 * update.max(1e-6),
                "{what} {name}: max error {err} against an update of {update}"
            );
            moved |= a != w0;
        }
        eprintln!("{what}: worst error / update {worst:.2e}");
        assert!(moved, "the fine-tune changed nothing");
    }
}
