//! Diagnostic: BC with the scene layout (ground truth) appended to the
//! state. Tests whether BC fails for want of visual localisation.
//! `bc_priv TASK DEMOS STEPS CAMS PRIV(0|1)`
mod common;
use candle_core::{Device, Tensor};
use distal::pipeline::{frames::FrameStore, rollout::obs_batch};
use distal_core::EpisodeLayout;
use distal_nn::flow::SampleOpts;
use distal_nn::mini_pi05::{MiniPi05, PolicyConfig};
use distal_nn::tokenizer::{WordTokenizer, prompt};
use distal_sim::{Env, LAYOUT_DIM, Observation, TaskKind, Variant, record};
use rand::SeedableRng;

fn state_of(o: &Observation, env: &Env, private: bool) -> Vec<f32> {
    let mut s = o.state.to_vec();
    if private {
        s.extend(env.scene_layout());
    } else {
        s.extend([0f32; LAYOUT_DIM]);
    }
    s
}

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().skip(1).collect();
    let task: TaskKind = a[0].parse().map_err(|e: String| anyhow::anyhow!(e))?;
    let (demos, steps, cams): (usize, usize, usize) = (a[1].parse()?, a[2].parse()?, a[3].parse()?);
    let private = a[4] == "1";
    let cfg = record::recording_config(64, 64);
    let (mut images, mut state, mut action, mut lengths, mut episodes) =
        (vec![], vec![], vec![], vec![], vec![]);
    let (mut kept, mut seed) = (0, 0);
    while kept < demos {
        let mut env = Env::new(Variant::clean(task), 1000 + seed, cfg);
        seed += 1;
        let (mut im, mut st, mut ac) = (vec![], vec![], vec![]);
        while !env.done() {
            let o = env.observe();
            let act = env.expert_action();
            im.extend_from_slice(&o.scene.rgb);
            for w in o.wrists.iter().take(cams - 1) {
                im.extend_from_slice(&w.rgb);
            }
            st.extend(state_of(&o, &env, private));
            ac.extend_from_slice(&act);
            env.step(&act);
        }
        if env.success() {
            lengths.push(env.steps());
            episodes.push(record::summary(&env));
            images.extend(im);
            state.extend(st);
            action.extend(ac);
            kept += 1;
        }
    }
    let store = FrameStore {
        images,
        cameras: cams,
        size: 64,
        state,
        action,
        state_dim: 8 + LAYOUT_DIM,
        action_dim: 8,
        layout: EpisodeLayout::from_lengths(&lengths)?,
        episodes,
        layouts: None,
        privileged: false,
    };
    let tok = WordTokenizer::build(
        store.episodes.iter().map(|e| e.instruction.as_str()),
        WordTokenizer::prompt_len_for(store.episodes.iter().map(|e| e.instruction.as_str())),
    );
    let pcfg = PolicyConfig {
        vocab_size: tok.len(),
        max_prompt_len: tok.max_len,
        cameras: cams,
        state_dim: 8 + LAYOUT_DIM,
        ..PolicyConfig::default()
    };
    let vm = common::train_bc(&store, &tok, &pcfg, steps, None)?;
    let policy = MiniPi05::new(&vm, &pcfg, 0, &Device::Cpu)?;
    let dev = Device::Cpu;
    for (name, base) in [("train seeds", 1000u64), ("new seeds", 50_000)] {
        let mut ok = 0;
        for s in 0..20 {
            let mut env = Env::new(Variant::clean(task), base + s, cfg);
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(s);
            let mut queue = std::collections::VecDeque::new();
            while !env.done() {
                let o = env.observe();
                if queue.is_empty() {
                    let mut obs =
                        obs_batch(&[&o], cams, &[prompt(env.instruction(), None)], &tok, &dev)?;
                    obs.state =
                        Tensor::from_vec(state_of(&o, &env, private), (1, 8 + LAYOUT_DIM), &dev)?;
                    let noise = distal_nn::flow::sample_noise(&mut rng, 1, 8, 8, &dev)?;
                    let chunk = policy
                        .sample(&obs, &noise, &SampleOpts::conditional(10))?
                        .to_vec3::<f32>()?;
                    for st in chunk[0].iter().take(4) {
                        let mut act = [0f32; 8];
                        act.copy_from_slice(&st[..8]);
                        queue.push_back(act);
                    }
                }
                env.step(&queue.pop_front().unwrap());
            }
            ok += usize::from(env.success());
        }
        println!("{name}: {ok}/20");
    }
    Ok(())
}
