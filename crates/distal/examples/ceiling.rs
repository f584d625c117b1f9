//! Diagnostic: how well can behaviour cloning do on a task when perception
//! is solved? An MLP reads the proprioception, the ground-truth scene layout
//! and the instruction's index, and regresses the expert's next
//! `HORIZON`-action chunk (MSE); it then runs closed loop, executing
//! `EXECUTE` actions of each chunk, on demonstration seeds and on new seeds.
//! No images are rendered, so it runs in seconds to minutes.
//!
//! `ceiling experts TASK [EPISODES]`: the scripted expert's success and
//! episode lengths on clean seeds.
//! `ceiling bc TASK DEMOS STEPS WIDTH [EPISODES [ROUNDS [PER_ROUND]]]`: the
//! state-based ceiling, then ROUNDS of DAgger (PER_ROUND policy rollouts
//! labelled by the expert, aggregated, training continued).
//!
//! candle's threads follow RAYON_NUM_THREADS (the documented runs used 1). `CEILING_TRACE=1`
//! prints where each failed episode ended (object 0 against goal 0);
//! `CEILING_TRACE_SEED=S` prints episode S step by step, the policy's
//! action beside the expert's on the same state.
use anyhow::{Context, Result, bail};
use candle_core::{DType, Device, Tensor};
use candle_nn::{AdamW, Linear, Module, Optimizer, ParamsAdamW, VarBuilder, VarMap, linear};
use distal_sim::world::TABLE_HALF;
use distal_sim::{ACTION_DIM, Env, EnvConfig, LAYOUT_DIM, STATE_DIM, TaskKind, Variant};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

const HORIZON: usize = 8;
const EXECUTE: usize = 2;
/// Seeds of demonstrations start here; evaluation's new seeds at `NEW_SEEDS`.
const DEMO_SEEDS: u64 = 1000;
const NEW_SEEDS: u64 = 500_000;

fn env_cfg() -> EnvConfig {
    distal_sim::record::recording_config(16, 16)
}

struct Mlp {
    layers: Vec<Linear>,
}

impl Mlp {
    fn new(vb: VarBuilder, input: usize, width: usize, output: usize) -> Result<Self> {
        let dims = [input, width, width, width, output];
        let layers = dims
            .windows(2)
            .enumerate()
            .map(|(i, w)| linear(w[0], w[1], vb.pp(format!("l{i}"))))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Self { layers })
    }

    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let mut h = x.clone();
        for (i, l) in self.layers.iter().enumerate() {
            h = l.forward(&h)?;
            if i + 1 < self.layers.len() {
                h = h.relu()?;
            }
        }
        Ok(h)
    }
}

/// The MLP's input: proprioception, layout, and a one-hot instruction index.
fn features(env: &Env, instructions: &[String]) -> Vec<f32> {
    let mut f = env.state().to_vec();
    f.extend(env.scene_layout());
    let i = instructions
        .iter()
        .position(|s| s == env.instruction())
        .unwrap_or(0);
    f.extend((0..instructions.len()).map(|j| if j == i { 1.0 } else { 0.0 }));
    f
}

fn experts(task: TaskKind, episodes: usize) {
    let mut lengths = Vec::new();
    let mut ok = 0;
    for s in 0..episodes as u64 {
        let mut env = Env::new(Variant::clean(task), DEMO_SEEDS + s, env_cfg());
        while !env.done() {
            let a = env.expert_action();
            env.step(&a);
        }
        if env.success() {
            ok += 1;
            lengths.push(env.steps());
        }
    }
    lengths.sort_unstable();
    let q = |p: f64| {
        lengths
            .get(((lengths.len() as f64 - 1.0) * p) as usize)
            .copied()
    };
    let max = Env::new(Variant::clean(task), 0, env_cfg()).max_steps();
    println!(
        "{task}: expert {ok}/{episodes}; successful lengths p50 {:?} p90 {:?} max {:?} of {max}",
        q(0.5),
        q(0.9),
        lengths.last()
    );
}

fn rollout(mlp: &Mlp, task: TaskKind, seed: u64, instructions: &[String]) -> Result<bool> {
    let mut env = Env::new(Variant::clean(task), seed, env_cfg());
    let trace = std::env::var("CEILING_TRACE_SEED").ok() == Some(seed.to_string());
    while !env.done() {
        let x = Tensor::from_vec(
            features(&env, instructions),
            (1, feature_dim(instructions)),
            &Device::Cpu,
        )?;
        let y: Vec<f32> = mlp.forward(&x)?.flatten_all()?.to_vec1()?;
        for c in 0..EXECUTE {
            let mut a = [0f32; ACTION_DIM];
            a.copy_from_slice(&y[c * ACTION_DIM..(c + 1) * ACTION_DIM]);
            if trace {
                let e = env.expert_action();
                let l = env.scene_layout().map(|v| v * TABLE_HALF);
                let h = env.world().effectors[0].pose;
                eprintln!(
                    "t {:3} hand ({:.3},{:.3}) obj ({:.3},{:.3}) goal ({:.3},{:.3}) policy ({:+.2},{:+.2}) expert ({:+.2},{:+.2})",
                    env.steps(),
                    h[0],
                    h[1],
                    l[0],
                    l[1],
                    l[6],
                    l[7],
                    a[0],
                    a[1],
                    e[0],
                    e[1]
                );
            }
            env.step(&a);
            if env.done() {
                break;
            }
        }
    }
    if std::env::var_os("CEILING_TRACE").is_some() && !env.success() {
        let l = env.scene_layout();
        let d = ((l[0] - l[6]).powi(2) + (l[1] - l[7]).powi(2)).sqrt() * TABLE_HALF;
        let w = env.world();
        eprintln!(
            "fail seed {seed}: {} steps, object 0 {:.3} m from goal 0, its speed {:.3}, hand at ({:.3}, {:.3})",
            env.steps(),
            d,
            w.object_speed(0),
            w.effectors[0].pose[0],
            w.effectors[0].pose[1]
        );
    }
    Ok(env.success())
}

fn feature_dim(instructions: &[String]) -> usize {
    STATE_DIM + LAYOUT_DIM + instructions.len()
}

/// Appends an episode's frames: features, and the chunk of the next
/// `HORIZON` expert labels (the last one repeated past the end).
fn push_chunks(
    xs: &mut Vec<f32>,
    ys: &mut Vec<f32>,
    fx: Vec<Vec<f32>>,
    acts: &[[f32; ACTION_DIM]],
) {
    for (t, f) in fx.into_iter().enumerate() {
        xs.extend(f);
        for h in 0..HORIZON {
            ys.extend_from_slice(&acts[(t + h).min(acts.len() - 1)]);
        }
    }
}

/// An episode's features, its expert labels, and whether it succeeded.
type Labelled = (Vec<Vec<f32>>, Vec<[f32; ACTION_DIM]>, bool);

/// Rolls the policy out on `seed`, labelling every visited state with the
/// expert's action (DAgger); the expert's own memory follows the visited
/// states. Returns the features, labels, and whether the policy succeeded.
fn dagger_episode(
    mlp: &Mlp,
    task: TaskKind,
    seed: u64,
    instructions: &[String],
) -> Result<Labelled> {
    let mut env = Env::new(Variant::clean(task), seed, env_cfg());
    let (mut fx, mut labels) = (Vec::new(), Vec::new());
    while !env.done() {
        let f = features(&env, instructions);
        let x = Tensor::from_vec(f.clone(), (1, f.len()), &Device::Cpu)?;
        let y: Vec<f32> = mlp.forward(&x)?.flatten_all()?.to_vec1()?;
        for c in 0..EXECUTE {
            fx.push(features(&env, instructions));
            labels.push(env.expert_action());
            let mut a = [0f32; ACTION_DIM];
            a.copy_from_slice(&y[c * ACTION_DIM..(c + 1) * ACTION_DIM]);
            env.step(&a);
            if env.done() {
                break;
            }
        }
    }
    Ok((fx, labels, env.success()))
}

fn train(
    mlp: &Mlp,
    vm: &VarMap,
    xs: &[f32],
    ys: &[f32],
    fd: usize,
    steps: usize,
    seed: u64,
) -> Result<f32> {
    let dev = Device::Cpu;
    let n = xs.len() / fd;
    let x_all = Tensor::from_slice(xs, (n, fd), &dev)?;
    let y_all = Tensor::from_slice(ys, (n, HORIZON * ACTION_DIM), &dev)?;
    let lr = 1e-3;
    let mut opt = AdamW::new(
        vm.all_vars(),
        ParamsAdamW {
            lr,
            weight_decay: 1e-4,
            ..ParamsAdamW::default()
        },
    )?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let batch = 256.min(n);
    let mut last = 0f32;
    for step in 0..steps {
        let idx: Vec<u32> = (0..batch).map(|_| rng.random_range(0..n as u32)).collect();
        let idx = Tensor::from_vec(idx, batch, &dev)?;
        let (x, y) = (x_all.index_select(&idx, 0)?, y_all.index_select(&idx, 0)?);
        let loss = (mlp.forward(&x)? - y)?.sqr()?.mean_all()?;
        let cos = 0.5 * (1.0 + (std::f64::consts::PI * step as f64 / steps as f64).cos());
        opt.set_learning_rate(lr * (0.05 + 0.95 * cos));
        opt.backward_step(&loss)?;
        if step % 500 == 0 || step + 1 == steps {
            last = loss.to_scalar()?;
            eprintln!("step {step} loss {last:.5}");
        }
    }
    Ok(last)
}

fn evaluate(
    mlp: &Mlp,
    task: TaskKind,
    demo_seeds: &[u64],
    episodes: usize,
    instructions: &[String],
    tag: &str,
) -> Result<()> {
    let mut on_demo = 0;
    for &s in demo_seeds.iter().take(episodes) {
        on_demo += usize::from(rollout(mlp, task, s, instructions)?);
    }
    let mut on_new = 0;
    for s in 0..episodes as u64 {
        on_new += usize::from(rollout(mlp, task, NEW_SEEDS + s, instructions)?);
    }
    println!(
        "{task}: {tag} demo seeds {on_demo}/{}, new seeds {on_new}/{episodes}",
        episodes.min(demo_seeds.len())
    );
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn bc(
    task: TaskKind,
    demos: usize,
    steps: usize,
    width: usize,
    episodes: usize,
    rounds: usize,
    per_round: usize,
) -> Result<()> {
    let instructions = distal_sim::tasks::all_instructions(task);
    let fd = feature_dim(&instructions);
    let (mut xs, mut ys) = (Vec::new(), Vec::new());
    let (mut kept, mut seed, mut demo_seeds) = (0, 0u64, Vec::new());
    let t0 = std::time::Instant::now();
    while kept < demos {
        let mut env = Env::new(Variant::clean(task), DEMO_SEEDS + seed, env_cfg());
        seed += 1;
        let (mut fx, mut acts) = (Vec::new(), Vec::new());
        while !env.done() {
            fx.push(features(&env, &instructions));
            let a = env.expert_action();
            acts.push(a);
            env.step(&a);
        }
        if !env.success() {
            continue;
        }
        kept += 1;
        demo_seeds.push(DEMO_SEEDS + seed - 1);
        push_chunks(&mut xs, &mut ys, fx, &acts);
    }
    let n = xs.len() / fd;
    println!(
        "{task}: {kept} demos, {n} frames ({:.1} s)",
        t0.elapsed().as_secs_f64()
    );
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let mlp = Mlp::new(
        VarBuilder::from_varmap(&vm, DType::F32, &dev),
        fd,
        width,
        HORIZON * ACTION_DIM,
    )?;
    let t1 = std::time::Instant::now();
    let last = train(&mlp, &vm, &xs, &ys, fd, steps, 0)?;
    println!(
        "{task}: {steps} steps, width {width}, final loss {last:.5} ({:.0} s)",
        t1.elapsed().as_secs_f64()
    );
    evaluate(&mlp, task, &demo_seeds, episodes, &instructions, "ceiling")?;
    for r in 0..rounds {
        let mut ok = 0;
        for i in 0..per_round as u64 {
            let s = 200_000 + (r * per_round) as u64 + i;
            let (fx, labels, success) = dagger_episode(&mlp, task, s, &instructions)?;
            ok += usize::from(success);
            push_chunks(&mut xs, &mut ys, fx, &labels);
        }
        let t = std::time::Instant::now();
        let last = train(&mlp, &vm, &xs, &ys, fd, steps, 1 + r as u64)?;
        println!(
            "{task}: DAgger round {} ({ok}/{per_round} of its rollouts succeeded), {} frames, loss {last:.5} ({:.0} s)",
            r + 1,
            xs.len() / fd,
            t.elapsed().as_secs_f64()
        );
        evaluate(
            &mlp,
            task,
            &demo_seeds,
            episodes,
            &instructions,
            &format!("round {}", r + 1),
        )?;
    }
    Ok(())
}

fn main() -> Result<()> {
    let a: Vec<String> = std::env::args().skip(1).collect();
    let task = |s: &str| -> Result<TaskKind> { s.parse().map_err(|e: String| anyhow::anyhow!(e)) };
    let num = |i: usize, default: usize| -> Result<usize> {
        a.get(i).map_or(Ok(default), |s| {
            s.parse().with_context(|| format!("argument {i}: {s}"))
        })
    };
    match a.first().map(String::as_str) {
        Some("experts") => {
            let tasks: Vec<TaskKind> = match a.get(1).map(String::as_str) {
                None | Some("all") => TaskKind::ALL.to_vec(),
                Some(t) => vec![task(t)?],
            };
            for t in tasks {
                experts(t, num(2, 50)?);
            }
        }
        Some("bc") => {
            let t = task(a.get(1).context("a task")?)?;
            bc(
                t,
                num(2, 100)?,
                num(3, 3000)?,
                num(4, 256)?,
                num(5, 30)?,
                num(6, 0)?,
                num(7, 100)?,
            )?;
        }
        _ => bail!(
            "usage: ceiling experts [TASK|all] [EPISODES] | ceiling bc TASK DEMOS STEPS WIDTH [EPISODES [ROUNDS [PER_ROUND]]]"
        ),
    }
    Ok(())
}
