//! Success rate of each task's scripted expert over seeds.
//! `cargo run --release -p distal-sim --example expert_rates -- [episodes] [variant...]`
use distal_sim::{Env, EnvConfig, TaskKind, Variant};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let n: u64 = args.first().and_then(|s| s.parse().ok()).unwrap_or(50);
    let variants: Vec<Variant> = if args.len() > 1 {
        args[1..].iter().map(|s| s.parse().unwrap()).collect()
    } else {
        TaskKind::ALL.iter().map(|&t| Variant::clean(t)).collect()
    };
    let cfg = EnvConfig {
        wrist_cameras: 0,
        ..EnvConfig::default()
    };
    for v in variants {
        let t0 = std::time::Instant::now();
        let (mut ok, mut steps, mut fails) = (0, 0, Vec::new());
        for seed in 0..n {
            let mut env = Env::new(v, seed, cfg);
            while !env.done() {
                let a = env.expert_action();
                env.step(&a);
            }
            if env.success() {
                ok += 1;
                steps += env.steps();
            } else {
                fails.push(seed);
            }
        }
        println!(
            "{v:<28} expert success {ok}/{n}  mean steps {:.0}  ({:.1}s)  failed seeds {:?}",
            steps as f64 / ok.max(1) as f64,
            t0.elapsed().as_secs_f64(),
            &fails[..fails.len().min(8)]
        );
    }
}
