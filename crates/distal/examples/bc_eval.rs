//! Diagnostic: BC once (or load), then closed-loop success on training seeds
//! vs new seeds, for several replan intervals.
//! `bc_eval TASK DEMOS STEPS CAMS WEIGHTS_DIR`
mod common;
use distal::pipeline::policy_train::PolicyFiles;
use distal::pipeline::rollout::obs_batch;
use distal::pipeline::{frames::FrameStore, rollout::*};
use distal_nn::mini_pi05::PolicyConfig;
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
        let mut store = FrameStore::load_cameras(&distal_data::Dataset::open(&root)?, cams)?;
        let perception = std::env::var("PERCEPTION")
            .ok()
            .and_then(|v| v.parse::<f64>().ok());
        if perception.is_some() {
            store.replay_layouts()?;
        }
        let tok = WordTokenizer::build(
            store.episodes.iter().map(|e| e.instruction.as_str()),
            WordTokenizer::prompt_len_for(store.episodes.iter().map(|e| e.instruction.as_str())),
        );
        let pcfg = PolicyConfig {
            vocab_size: tok.len(),
            max_prompt_len: tok.max_len,
            cameras: cams,
            perception_dim: if perception.is_some() {
                distal_sim::LAYOUT_DIM
            } else {
                0
            },
            perception_weight: perception.unwrap_or(1.0),
            ..PolicyConfig::default()
        };
        let init = match std::env::var("PRETRAIN")
            .ok()
            .and_then(|v| v.parse::<usize>().ok())
        {
            Some(psteps) => {
                let env_n = |k: &str, d: usize| {
                    std::env::var(k)
                        .ok()
                        .and_then(|v| v.parse().ok())
                        .unwrap_or(d)
                };
                let pc = distal::pipeline::perception::PerceptionConfig {
                    train: TrainConfig {
                        steps: psteps,
                        ..distal::pipeline::perception::PerceptionConfig::default().train
                    },
                    episodes_per_task: env_n("PEPS", 200),
                    stride: env_n("PSTRIDE", 3),
                    ..Default::default()
                };
                let t0 = std::time::Instant::now();
                let data = distal::pipeline::perception::render_data(&[task], 64, &pc, &|_| {})?;
                let (vm, losses) =
                    distal::pipeline::perception::pretrain_tower(&data, &pcfg, &pc, &mut |s| {
                        if s.step % 250 == 0 {
                            eprintln!("pretrain step {} loss {:.4}", s.step, s.loss);
                        }
                    })?;
                println!(
                    "pretrained on {} frames in {:.0} s, final loss {:.4}",
                    data.len(),
                    t0.elapsed().as_secs_f64(),
                    losses.last().copied().unwrap_or(f64::NAN)
                );
                Some(vm)
            }
            None => None,
        };
        let vm = common::train_bc(&store, &tok, &pcfg, steps, init.as_ref())?;
        std::fs::create_dir_all(&wdir)?;
        PolicyFiles::save(&wdir, &vm, &pcfg, &tok)?;
    }
    let (_, policy, tok) = PolicyFiles::load(&wdir)?;
    if policy.config().perception_dim > 0 {
        // Perception accuracy on expert frames of new and of training seeds.
        for (name, base) in [("train", 1000u64), ("new", 50_000)] {
            let dev = candle_core::Device::Cpu;
            let (mut err, mut var, mut n) = (0f64, 0f64, 0usize);
            for s in 0..10 {
                let mut env = Env::new(Variant::clean(task), base + s, cfg);
                let (mut obs, mut lay) = (vec![], vec![]);
                while !env.done() {
                    obs.push(env.observe());
                    lay.push(env.scene_layout());
                    let a = env.expert_action();
                    env.step(&a);
                }
                let refs: Vec<&distal_sim::Observation> = obs.iter().collect();
                let p: Vec<String> = vec![env.instruction().to_string(); refs.len()];
                let ob = obs_batch(&refs, policy.config().cameras, &p, &tok, &dev)?;
                let toks = policy.image_tokens(ob.images.as_ref().unwrap())?;
                let pred = policy.perceive(&toks)?.unwrap().to_vec2::<f32>()?;
                for (pr, l) in pred.iter().zip(&lay) {
                    for k in [0usize, 1] {
                        err += f64::from(pr[k] - l[k]).powi(2);
                        var += f64::from(l[k]).powi(2);
                        n += 1;
                    }
                }
            }
            println!(
                "perception object xy on {name} seeds: MSE {:.4} vs E[x²] {:.4}",
                err / n as f64,
                var / n as f64
            );
        }
    }
    for (name, base) in [("train seeds", 1000u64), ("new seeds", 50_000)] {
        for replan in [2usize, 4] {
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
