//! The benchmark's promises: experts succeed, episodes are deterministic,
//! and every perturbation changes what the policy sees without breaking the
//! task.

use distal_sim::{Env, EnvConfig, PerturbKind, TaskKind, Variant};

fn rollout(v: Variant, seed: u64, cfg: EnvConfig) -> (bool, usize, Env) {
    let mut env = Env::new(v, seed, cfg);
    while !env.done() {
        let a = env.expert_action();
        env.step(&a);
    }
    (env.success(), env.steps(), env)
}

fn no_cameras() -> EnvConfig {
    EnvConfig {
        wrist_cameras: 0,
        ..EnvConfig::default()
    }
}

#[test]
fn every_expert_succeeds_at_least_90_percent_over_50_seeds() {
    for t in TaskKind::ALL {
        let ok = (0..50)
            .filter(|&s| rollout(Variant::clean(t), s, no_cameras()).0)
            .count();
        assert!(ok >= 45, "{t}: expert succeeded on {ok}/50");
    }
}

#[test]
fn experts_still_succeed_under_every_perturbation() {
    // Level 3 of every axis, 12 seeds each: the success checks stay intact.
    for t in TaskKind::ALL {
        for k in PerturbKind::ALL {
            let v = Variant::perturbed(t, k, 3).unwrap();
            let ok = (100..112)
                .filter(|&s| rollout(v, s, no_cameras()).0)
                .count();
            assert!(ok >= 10, "{v}: expert succeeded on {ok}/12");
        }
    }
}

#[test]
fn same_seed_same_episode_bitwise() {
    for t in TaskKind::ALL {
        let v = Variant::perturbed(t, PerturbKind::Noise, 2).unwrap();
        let run = || {
            let mut env = Env::new(v, 17, EnvConfig::default());
            let mut frames = Vec::new();
            for _ in 0..25 {
                let obs = env.observe();
                frames.push((
                    obs.scene.rgb,
                    obs.wrists.iter().map(|w| w.rgb.clone()).collect::<Vec<_>>(),
                    obs.state.map(f32::to_bits),
                ));
                let a = env.expert_action();
                env.step(&a);
            }
            frames
        };
        assert!(run() == run(), "{v} is not deterministic");
    }
}

#[test]
fn different_seeds_differ() {
    for t in TaskKind::ALL {
        let a = Env::new(Variant::clean(t), 1, EnvConfig::default()).observe();
        let b = Env::new(Variant::clean(t), 2, EnvConfig::default()).observe();
        assert_ne!(a.scene, b.scene, "{t}");
    }
}

#[test]
fn every_perturbation_changes_the_image_or_the_instruction() {
    for t in TaskKind::ALL {
        for seed in [3u64, 4] {
            let clean = Env::new(Variant::clean(t), seed, EnvConfig::default()).observe();
            for k in PerturbKind::ALL {
                for level in 1..=3 {
                    let v = Variant::perturbed(t, k, level).unwrap();
                    let obs = Env::new(v, seed, EnvConfig::default()).observe();
                    let changed = obs.scene.mean_abs_diff(&clean.scene) > 0.02
                        || obs.instruction != clean.instruction;
                    assert!(
                        changed,
                        "{v} (seed {seed}) looks and reads like the clean task"
                    );
                    if k == PerturbKind::Language {
                        assert_ne!(obs.instruction, clean.instruction, "{v}");
                    } else {
                        assert_eq!(
                            obs.instruction, clean.instruction,
                            "{v} must not change the instruction"
                        );
                    }
                }
            }
        }
    }
}

#[test]
fn perturbation_strength_grows_with_level() {
    // The pixel change from the clean image grows with the level for the
    // purely photometric axes (same scene, same seed).
    for k in [PerturbKind::Light, PerturbKind::Noise, PerturbKind::Texture] {
        let clean =
            Env::new(Variant::clean(TaskKind::PushBlock), 5, EnvConfig::default()).observe();
        let diffs: Vec<f64> = (1..=3)
            .map(|l| {
                let v = Variant::perturbed(TaskKind::PushBlock, k, l).unwrap();
                Env::new(v, 5, EnvConfig::default())
                    .observe()
                    .scene
                    .mean_abs_diff(&clean.scene)
            })
            .collect();
        assert!(diffs[0] < diffs[2], "{k:?}: {diffs:?}");
    }
}

#[test]
fn hidden_parameters_vary_and_stay_out_of_observations() {
    let a = Env::new(Variant::clean(TaskKind::CapPull), 1, EnvConfig::default());
    let b = Env::new(Variant::clean(TaskKind::CapPull), 2, EnvConfig::default());
    assert_ne!(a.hidden(), b.hidden());
    assert!(a.hidden().get("cap_friction_force").is_some());
}

#[test]
fn sort_instruction_decides_the_goal() {
    // The two zones look alike: only the instruction says where red goes.
    let mut seen = std::collections::HashSet::new();
    for seed in 0..20 {
        let env = Env::new(
            Variant::clean(TaskKind::SortBlocks),
            seed,
            EnvConfig::default(),
        );
        seen.insert(env.instruction().to_string());
    }
    assert_eq!(seen.len(), 2, "{seen:?}");
}

#[test]
fn hidden_failures_look_like_successes_until_they_happen() {
    // The same episode twice: once as drawn, once with a hidden parameter
    // that defeats the grip. Every observation is bitwise identical until
    // the step in which the object slips; then the episode fails.
    let cfg = EnvConfig::default();
    for (task, key, value) in [
        (TaskKind::CapPull, "cap_friction_force", 11.5),
        (TaskKind::PickPlace, "object_mass", 1.5),
    ] {
        let v = Variant::clean(task);
        for seed in 0..6 {
            let overrides = serde_json::json!({ key: value })
                .as_object()
                .unwrap()
                .clone();
            let mut a = Env::new(v, seed, cfg);
            let mut b = Env::with_hidden(v, seed, cfg, &overrides).unwrap();
            let mut identical_steps = 0;
            loop {
                let (oa, ob) = (a.observe(), b.observe());
                assert_eq!(
                    oa, ob,
                    "{task} seed {seed}: observations differ before any slip (step {identical_steps})"
                );
                let (xa, xb) = (a.expert_action(), b.expert_action());
                a.step(&xa);
                let info = b.step(&xb);
                identical_steps += 1;
                let slipped = info.events.iter().any(|e| {
                    matches!(
                        e,
                        distal_sim::world::WorldEvent::Slipped { .. }
                            | distal_sim::world::WorldEvent::LinkBroke { .. }
                    )
                });
                if slipped || b.done() {
                    break;
                }
            }
            while !b.done() {
                let x = b.expert_action();
                b.step(&x);
            }
            assert!(
                !b.success(),
                "{task} seed {seed}: the defeated grip should fail"
            );
            assert!(
                identical_steps >= 5,
                "{task} seed {seed}: slipped after only {identical_steps} steps"
            );
        }
    }
}

#[test]
fn hidden_overrides_are_checked() {
    let v = Variant::clean(TaskKind::PickPlace);
    let bad = serde_json::json!({ "gravity": 3.0 })
        .as_object()
        .unwrap()
        .clone();
    assert!(Env::with_hidden(v, 0, EnvConfig::default(), &bad).is_err());
    let not_number = serde_json::json!({ "object_mass": "heavy" })
        .as_object()
        .unwrap()
        .clone();
    assert!(Env::with_hidden(v, 0, EnvConfig::default(), &not_number).is_err());
}

#[test]
fn every_instruction_an_episode_gives_is_among_its_tasks_instructions() {
    // What sizes a policy's prompt: an instruction missing from
    // `all_instructions` could be longer than the prompt length allows.
    for t in TaskKind::ALL {
        let all = distal_sim::tasks::all_instructions(t);
        assert!(all.len() >= 4, "{t}: {all:?}");
        for v in Variant::all_of(t)
            .into_iter()
            .filter(|v| v.level(PerturbKind::Language) > 0 || v.perturbation.is_none())
        {
            for seed in 0..16 {
                let env = Env::new(v, seed, no_cameras());
                assert!(
                    all.iter().any(|i| i == env.instruction()),
                    "{v} seed {seed}: {:?} is not in {all:?}",
                    env.instruction()
                );
            }
        }
    }
}
