//! Runs the expert on one episode, prints events, saves a contact sheet PNG.
//! `cargo run --release -p distal-sim --example debug_episode -- VARIANT SEED OUT.png [every]`
use distal_sim::{Env, EnvConfig, Variant};

fn main() {
    let a: Vec<String> = std::env::args().skip(1).collect();
    let v: Variant = a[0].parse().unwrap();
    let seed: u64 = a[1].parse().unwrap();
    let every: usize = a.get(3).and_then(|s| s.parse().ok()).unwrap_or(5);
    let cfg = EnvConfig {
        image_size: 128,
        wrist_cameras: 0,
        ..EnvConfig::default()
    };
    let mut env = Env::new(v, seed, cfg);
    println!("{} | hidden {}", env.instruction(), env.hidden());
    let mut frames = vec![env.observe().scene];
    while !env.done() {
        let act = env.expert_action();
        let info = env.step(&act);
        if !info.events.is_empty() {
            println!("step {:3}: {:?}", env.steps(), info.events);
        }
        if env.steps().is_multiple_of(every) || env.done() {
            frames.push(env.observe().scene);
        }
    }
    println!("success {} after {} steps", env.success(), env.steps());
    let cols = 8usize;
    let s = 128usize;
    let rows = frames.len().div_ceil(cols);
    let mut pm = tiny_skia::Pixmap::new((cols * s) as u32, (rows * s) as u32).unwrap();
    let data = pm.data_mut();
    for (k, f) in frames.iter().enumerate() {
        let (r, c) = (k / cols, k % cols);
        for y in 0..s {
            for x in 0..s {
                let src = (y * s + x) * 3;
                let dst = (((r * s + y) * cols * s) + c * s + x) * 4;
                data[dst..dst + 3].copy_from_slice(&f.rgb[src..src + 3]);
                data[dst + 3] = 255;
            }
        }
    }
    pm.save_png(&a[2]).unwrap();
}
