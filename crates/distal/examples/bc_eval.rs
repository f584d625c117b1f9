//! Diagnostic: BC once (or load), then closed-loop success on training seeds
//! vs new seeds, for several replan intervals.
//! `bc_eval TASK DEMOS STEPS CAMS WEIGHTS_DIR`
use distal::experiment::PolicyFiles;
use distal::pipeline::{frames::FrameStore, policy_train::*, rollout::*};
use distal_nn::policy::PolicyConfig;
use distal_nn::tokenizer::WordTokenizer;
use distal_nn::train::TrainConfig;
use distal_sim::{Env, TaskKind, Variant, record};

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().skip(1).collect();
    let task: TaskKind = a[0].parse().map_err(|e: String| anyhow::anyhow!(e))?;
    let (demos, steps, cams): (usize, usize, usize) = (a[1].parse()?, a[2].parse()?, a[3].parse()?);
    let wdir = std::path::PathBuf::from(&a[4]);
    let cfg = record::recording_config(64, 64);
    if !wdir.join("policy.safetensors").exists() {
        let dir = tempfile::tempdir()?;
        let root = dir.path().join("demos");
        let mut w = distal_data::DatasetWriter::create(
            &root,
            record::FPS,
            Some("sim"),
            record::features(&cfg),
        )?;
        let (mut kept, mut seed) = (0, 0);
        while kept < demos {
            let mut env = Env::new(Variant::clean(task), 1000 + seed, cfg);
            seed += 1;
            let (_, ok) =
                record::record_episode(&mut w, &mut env, |_, e| e.expert_action(), |s| s.success)?;
            if ok {
                kept += 1;
            }
        }
        w.finish()?;
        let store = FrameStore::load_cameras(&distal_data::Dataset::open(&root)?, cams)?;
        let tok = WordTokenizer::build(store.episodes.iter().map(|e| e.instruction.as_str()), 16);
        let pcfg = PolicyConfig {
            vocab_size: tok.len(),
            cameras: cams,
            ..PolicyConfig::default()
        };
        let tcfg = PolicyTrainConfig {
            train: TrainConfig {
                steps,
                batch_size: 32,
                lr: 3e-3,
                warmup_steps: steps / 20,
                ..TrainConfig::default()
            },
            expert_only: false,
        };
        let frames: Vec<usize> = (0..store.len()).collect();
        let t0 = std::time::Instant::now();
        let (vm, _) = train_policy(
            &store,
            &frames,
            &tok,
            &pcfg,
            &tcfg,
            None,
            &Conditioning::None,
            None,
            &mut |s| {
                if s.step % 250 == 0 {
                    eprintln!("step {} loss {:.4}", s.step, s.loss);
                }
            },
        )?;
        println!(
            "trained {} frames {steps} steps in {:.0}s",
            store.len(),
            t0.elapsed().as_secs_f64()
        );
        std::fs::create_dir_all(&wdir)?;
        PolicyFiles::save(&wdir, &vm, &pcfg, &tok)?;
    }
    let (_, policy, tok) = PolicyFiles::load(&wdir)?;
    for (name, base) in [("train seeds", 1000u64), ("new seeds", 50_000)] {
        for replan in [1usize, 2, 4, 8] {
            let eps: Vec<(Variant, u64)> =
                (0..30).map(|s| (Variant::clean(task), base + s)).collect();
            let rc = RolloutConfig {
                replan,
                ..RolloutConfig::default()
            };
            let res = run_episodes(&policy, &tok, &eps, cfg, &rc, false, |_| Ok(()), &|_| {})?;
            let ok = res.iter().filter(|r| r.success).count();
            let mean_steps = res.iter().map(|r| r.steps).sum::<usize>() as f64 / res.len() as f64;
            println!("{name:<12} replan {replan}: {ok}/30 (mean steps {mean_steps:.0})");
        }
    }
    Ok(())
}
