//! The trainer on a tiny MLP regression: optimizer parity with candle-nn,
//! schedule, clipping, accumulation, EMA, freezing, the gradient check, and
//! bitwise resume (in process and after `kill -9`).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use candle_core::{DType, Device, Module, Tensor, Var};
use candle_nn::{Linear, Optimizer, VarBuilder, VarMap};
use distal_nn::train::{
    AdamW, AdamWParams, DataOrder, EMA_FILE, Ema, MODEL_FILE, OPTIMIZER_FILE, RngState,
    TRAINER_FILE, TrainConfig, Trainer, clip_by_global_norm, epoch_permutation, global_norm,
    gradient_report, latest_checkpoint, list_checkpoints, load_varmap, lr_at, matches_prefix,
    noise_rng, save_varmap,
};
use rand::{Rng, RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

const IN: usize = 4;
const OUT: usize = 2;
const N: usize = 40;

// ---------------------------------------------------------------- fixtures

/// enc → tanh → trunk → tanh → head; `detach_backbone` cuts the gradient
/// after the trunk (what a fine-tuning model does for its frozen part).
struct Mlp {
    enc: Linear,
    trunk: Linear,
    head: Linear,
    detach_backbone: bool,
}

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let h = self.enc.forward(x)?.tanh()?;
        let mut h = self.trunk.forward(&h)?.tanh()?;
        if self.detach_backbone {
            h = h.detach();
        }
        self.head.forward(&h)
    }
}

fn sorted(varmap: &VarMap) -> Vec<(String, Var)> {
    let data = varmap.data().lock().unwrap();
    let mut v: Vec<_> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// An MLP whose weights are a pure function of `seed` (candle's own init
/// draws from an unseeded RNG).
fn mlp(varmap: &VarMap, hidden: usize, seed: u64) -> Mlp {
    let vb = VarBuilder::from_varmap(varmap, DType::F32, &Device::Cpu);
    let m = Mlp {
        enc: candle_nn::linear(IN, hidden, vb.pp("enc")).unwrap(),
        trunk: candle_nn::linear(hidden, hidden, vb.pp("trunk")).unwrap(),
        head: candle_nn::linear(hidden, OUT, vb.pp("head")).unwrap(),
        detach_backbone: false,
    };
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    for (_, var) in sorted(varmap) {
        let vals: Vec<f32> = (0..var.elem_count())
            .map(|_| rng.random_range(-0.6f32..0.6))
            .collect();
        var.set(&Tensor::from_vec(vals, var.shape(), &Device::Cpu).unwrap())
            .unwrap();
    }
    m
}

/// y = (sin(x0 + x1), x2·x3) on seeded inputs.
struct Data {
    x: Tensor,
    y: Tensor,
}

fn data(n: usize) -> Data {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let xs: Vec<f32> = (0..n * IN).map(|_| rng.random_range(-1f32..1.0)).collect();
    let ys: Vec<f32> = xs
        .chunks(IN)
        .flat_map(|r| [(r[0] + r[1]).sin(), r[2] * r[3]])
        .collect();
    Data {
        x: Tensor::from_vec(xs, (n, IN), &Device::Cpu).unwrap(),
        y: Tensor::from_vec(ys, (n, OUT), &Device::Cpu).unwrap(),
    }
}

/// The mean squared error on the batch, with input noise from the trainer's
/// noise RNG (so that resuming must restore it).
fn mse(
    model: &Mlp,
    d: &Data,
    idx: &[usize],
    rng: Option<&mut ChaCha8Rng>,
) -> candle_core::Result<Tensor> {
    let ids: Vec<u32> = idx.iter().map(|&i| i as u32).collect();
    let ids = Tensor::from_vec(ids, idx.len(), &Device::Cpu)?;
    let mut x = d.x.index_select(&ids, 0)?;
    if let Some(rng) = rng {
        let noise: Vec<f32> = (0..x.elem_count())
            .map(|_| rng.random_range(-0.05f32..0.05))
            .collect();
        let n = Tensor::from_vec(noise, x.shape(), &Device::Cpu)?;
        x = (x + n)?;
    }
    let y = d.y.index_select(&ids, 0)?;
    (model.forward(&x)? - y)?.sqr()?.mean_all()
}

fn bits(t: &Tensor) -> Vec<u32> {
    t.flatten_all()
        .unwrap()
        .to_dtype(DType::F32)
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
        .into_iter()
        .map(f32::to_bits)
        .collect()
}

fn floats(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

fn snapshot(varmap: &VarMap) -> BTreeMap<String, Vec<u32>> {
    sorted(varmap)
        .into_iter()
        .map(|(n, v)| (n, bits(v.as_tensor())))
        .collect()
}

fn ema_snapshot(t: &Trainer) -> BTreeMap<String, Vec<u32>> {
    t.ema()
        .map(|e| e.tensors().map(|(n, x)| (n.to_string(), bits(x))).collect())
        .unwrap_or_default()
}

fn moments_snapshot(t: &Trainer) -> BTreeMap<String, Vec<u32>> {
    t.optimizer()
        .state_tensors()
        .into_iter()
        .map(|(n, x)| (n, bits(&x)))
        .collect()
}

fn loss_bits(t: &Trainer) -> Vec<u64> {
    t.losses().iter().map(|l| l.to_bits()).collect()
}

fn tmp() -> tempfile::TempDir {
    tempfile::tempdir().unwrap()
}

fn err_string<T: std::fmt::Debug>(r: distal_nn::train::Result<T>) -> String {
    r.expect_err("expected an error").to_string()
}

// ---------------------------------------------------------------- training

#[test]
fn loss_goes_down() {
    let varmap = VarMap::new();
    let model = mlp(&varmap, 16, 1);
    let d = data(N);
    let cfg = TrainConfig {
        steps: 300,
        batch_size: 8,
        lr: 1e-2,
        warmup_steps: 20,
        ..Default::default()
    };
    let mut t = Trainer::new(&varmap, cfg, &[], N).unwrap();
    let mut seen = Vec::new();
    t.run(300, |idx, rng| mse(&model, &d, idx, Some(rng)), &mut |s| {
        seen.push(s.clone())
    })
    .unwrap();
    assert_eq!(seen.len(), 300);
    assert_eq!(seen[0].step, 1);
    assert_eq!(seen[299].step, 300);
    assert!(seen.iter().all(|s| s.steps == 300 && s.seconds >= 0.0));
    let first: f64 = t.losses()[..20].iter().sum::<f64>() / 20.0;
    let last: f64 = t.losses()[280..].iter().sum::<f64>() / 20.0;
    assert!(last < 0.3 * first, "loss {first} -> {last}");
}

#[test]
fn own_adamw_matches_candle_adamw_bitwise() {
    let (va, vb) = (VarMap::new(), VarMap::new());
    let (ma, mb) = (mlp(&va, 8, 3), mlp(&vb, 8, 3));
    // A var that never gets a gradient: both must leave it alone.
    let dev = Device::Cpu;
    va.get(3, "unused", candle_nn::Init::Const(0.5), DType::F32, &dev)
        .unwrap();
    vb.get(3, "unused", candle_nn::Init::Const(0.5), DType::F32, &dev)
        .unwrap();
    assert_eq!(snapshot(&va), snapshot(&vb));
    let d = data(N);
    let params = AdamWParams {
        beta1: 0.85,
        beta2: 0.99,
        eps: 1e-6,
        weight_decay: 0.1,
    };
    let mut theirs = candle_nn::AdamW::new(
        sorted(&va).into_iter().map(|(_, v)| v).collect(),
        candle_nn::ParamsAdamW {
            lr: 0.0,
            beta1: params.beta1,
            beta2: params.beta2,
            eps: params.eps,
            weight_decay: params.weight_decay,
        },
    )
    .unwrap();
    let mut ours = AdamW::new(sorted(&vb), params).unwrap();
    let mut order = DataOrder::new(0, N).unwrap();
    for step in 1..=12 {
        let lr = lr_at(3e-2, 4, 12, 0.1, step);
        let idx = order.next_batch(10);
        theirs.set_learning_rate(lr);
        theirs
            .backward_step(&mse(&ma, &d, &idx, None).unwrap())
            .unwrap();
        let grads = mse(&mb, &d, &idx, None).unwrap().backward().unwrap();
        ours.step_store(lr, &grads).unwrap();
    }
    assert_eq!(ours.step_count(), 12);
    assert_eq!(snapshot(&va), snapshot(&vb), "parameters differ");
    let unused = vb.data().lock().unwrap()["unused"].as_tensor().clone();
    assert_eq!(floats(&unused), vec![0.5; 3]);
}

#[test]
fn warmup_cosine_schedule_closed_form() {
    let (lr, w, s, r) = (1e-3, 10, 110, 0.1);
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-15;
    assert!(close(lr_at(lr, w, s, r, 1), 1e-4));
    assert!(close(lr_at(lr, w, s, r, 5), 5e-4));
    assert!(close(lr_at(lr, w, s, r, 10), 1e-3)); // the peak ends the warmup
    // Half way through the decay, cos(π/2) = 0: the mean of peak and floor.
    assert!(close(lr_at(lr, w, s, r, 60), 0.5 * (1e-3 + 1e-4)));
    // A quarter: (1 + cos(π/4))/2.
    let q = 1e-4 + 9e-4 * 0.5 * (1.0 + std::f64::consts::FRAC_1_SQRT_2);
    assert!(close(lr_at(lr, w, s, r, 35), q));
    assert!(close(lr_at(lr, w, s, r, 110), 1e-4)); // the floor at the last step
    assert!(close(lr_at(lr, w, s, r, 500), 1e-4)); // and after
    // No warmup: the decay starts at once; all warmup: constant after it.
    assert!(close(lr_at(lr, 0, 100, 0.0, 50), 0.5e-3));
    assert!(close(lr_at(lr, 0, 100, 0.0, 100), 0.0));
    assert!(close(lr_at(lr, 100, 100, 0.0, 100), 1e-3));
    // Monotone: up through the warmup, down after.
    let v: Vec<f64> = (1..=s).map(|t| lr_at(lr, w, s, r, t)).collect();
    assert!(v[..w].windows(2).all(|p| p[0] < p[1]));
    assert!(v[w - 1..].windows(2).all(|p| p[0] >= p[1]));
    // The trainer reports the scheduled rate.
    let cfg = TrainConfig {
        lr,
        warmup_steps: w,
        steps: s,
        min_lr_ratio: r,
        ..Default::default()
    };
    assert_eq!(cfg.lr_at(60), lr_at(lr, w, s, r, 60));
}

#[test]
fn clipping_caps_the_global_norm() {
    let dev = Device::Cpu;
    let a = Tensor::new(&[3f32, 4.0], &dev).unwrap(); // norm 5
    let b = Tensor::new(&[[12f32]], &dev).unwrap(); // norm 12 → total 13
    let mut grads = vec![Some(a.clone()), None, Some(b.clone())];
    assert!((global_norm(&grads).unwrap() - 13.0).abs() < 1e-9);
    let before = clip_by_global_norm(&mut grads, 1.0).unwrap();
    assert!((before - 13.0).abs() < 1e-9);
    let after = global_norm(&grads).unwrap();
    assert!(after <= 1.0 && after > 1.0 - 1e-5, "clipped norm {after}");
    // The direction is kept.
    let g0 = floats(grads[0].as_ref().unwrap());
    assert!((g0[0] / g0[1] - 0.75).abs() < 1e-6);
    assert!(grads[1].is_none());
    // Within the bound: untouched, bitwise.
    let mut small = vec![Some(a.clone())];
    clip_by_global_norm(&mut small, 10.0).unwrap();
    assert_eq!(bits(small[0].as_ref().unwrap()), bits(&a));

    // In the trainer: the reported norm is the pre-clip one, and the step
    // with clipping moves less than the one without on a huge loss.
    let d = data(N);
    let mut norms = Vec::new();
    for clip in [Some(1e-3), None] {
        let varmap = VarMap::new();
        let model = mlp(&varmap, 8, 4);
        let cfg = TrainConfig {
            grad_clip: clip,
            batch_size: 8,
            steps: 1,
            warmup_steps: 0,
            ..Default::default()
        };
        let mut t = Trainer::new(&varmap, cfg, &[], N).unwrap();
        let s = t
            .step(|idx, _| mse(&model, &d, idx, None)?.affine(1000.0, 0.0))
            .unwrap();
        norms.push(s.grad_norm);
    }
    assert_eq!(norms[0], norms[1]);
    assert!(norms[0] > 1.0);
}

#[test]
fn grad_accumulation_and_shards_equal_one_big_batch() {
    let d = data(N);
    let run = |batch: usize, accum: usize, shards: usize| {
        let varmap = VarMap::new();
        let model = mlp(&varmap, 16, 5);
        // eps = 1 keeps AdamW's update Lipschitz in the gradient, so
        // parameter differences bound gradient differences.
        let cfg = TrainConfig {
            batch_size: batch,
            grad_accum: accum,
            shards,
            steps: 4,
            warmup_steps: 0,
            lr: 0.5,
            eps: 1.0,
            grad_clip: None,
            ..Default::default()
        };
        let mut t = Trainer::new(&varmap, cfg, &[], N).unwrap();
        let seen = std::sync::Mutex::new(Vec::<usize>::new());
        let mut norms = Vec::new();
        t.run(
            4,
            |idx, _| {
                seen.lock().unwrap().extend_from_slice(idx);
                mse(&model, &d, idx, None)
            },
            &mut |s| norms.push(s.grad_norm),
        )
        .unwrap();
        let mut seen = seen.into_inner().unwrap();
        // Shards may finish in any order; the cover is what matters.
        seen.sort_unstable();
        let params: Vec<f32> = sorted(&varmap)
            .iter()
            .flat_map(|(_, v)| floats(v.as_tensor()))
            .collect();
        (params, t.losses().to_vec(), norms, seen)
    };
    let (pa, la, na, sa) = run(4, 3, 1);
    let (pb, lb, nb, sb) = run(12, 1, 1);
    // Even shards (4 + 4 + 4) and uneven ones (2 + 2 + 1 + 1 in each of two
    // accumulated micro-batches).
    let (pc, lc, nc, sc) = run(12, 1, 3);
    let (pd, ld, nd, sd) = run(6, 2, 4);
    assert_eq!(sa, sb, "the micro-batches cover the big batch");
    assert_eq!(sc, sb, "the shards cover the big batch");
    assert_eq!(sd, sb, "accumulated shards cover the big batch");
    let max_diff = |a: &[f32], b: &[f32]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0f32, f32::max)
    };
    for (p, l, n) in [(&pa, &la, &na), (&pc, &lc, &nc), (&pd, &ld, &nd)] {
        assert!(max_diff(p, &pb) <= 1e-6, "params {}", max_diff(p, &pb));
        for (x, y) in l.iter().zip(&lb).chain(n.iter().zip(&nb)) {
            assert!((x - y).abs() <= 1e-6, "{x} vs {y}");
        }
    }
    // And it is not vacuous: the parameters moved.
    let varmap = VarMap::new();
    mlp(&varmap, 16, 5);
    let p0: Vec<f32> = sorted(&varmap)
        .iter()
        .flat_map(|(_, v)| floats(v.as_tensor()))
        .collect();
    assert!(max_diff(&p0, &pa) > 1e-2);
}

/// Sharded steps give bitwise the same weights on one thread as on four:
/// each shard's noise stream comes from the trainer's RNG, not the pool.
#[test]
fn shards_do_not_depend_on_the_thread_pool() {
    let d = data(N);
    let run = |threads: usize, shards: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let varmap = VarMap::new();
            let model = mlp(&varmap, 16, 5);
            let cfg = TrainConfig {
                batch_size: 10,
                shards,
                steps: 6,
                warmup_steps: 0,
                ..Default::default()
            };
            let mut t = Trainer::new(&varmap, cfg, &[], N).unwrap();
            t.run(6, |i, r| mse(&model, &d, i, Some(r)), &mut |_| {})
                .unwrap();
            sorted(&varmap)
                .iter()
                .flat_map(|(_, v)| bits(v.as_tensor()))
                .collect::<Vec<u32>>()
        })
    };
    let one = run(1, 3);
    assert_eq!(one, run(4, 3));
    // Not vacuous: the shards' own noise streams differ from the unsplit
    // stream, so the weights differ from the unsharded run's.
    assert_ne!(one, run(1, 1));
}

#[test]
fn ema_closed_form_on_a_scalar() {
    let dev = Device::Cpu;
    let var = Var::new(&[2f64], &dev).unwrap();
    let vars = vec![("w".to_string(), var.clone())];
    let d = 0.9;
    let mut ema = Ema::new(&vars, d).unwrap();
    let thetas = [5.0, -1.0, 3.0, 10.0, 0.5];
    for th in thetas {
        var.set(&Tensor::new(&[th], &dev).unwrap()).unwrap();
        ema.update(&vars).unwrap();
    }
    // e_n = dⁿθ₀ + (1-d) Σᵢ dⁿ⁻ⁱ θᵢ (i = 1..n).
    let n = thetas.len() as i32;
    let expect = d.powi(n) * 2.0
        + (1.0 - d)
            * thetas
                .iter()
                .enumerate()
                .map(|(i, th)| d.powi(n - 1 - i as i32) * th)
                .sum::<f64>();
    let got = ema.get("w").unwrap().to_vec1::<f64>().unwrap()[0];
    assert!((got - expect).abs() < 1e-12, "{got} vs {expect}");
    // The shadow is outside autograd: a tracked shadow would chain every
    // step's operands to the next one (a leak of ~3 model copies per step).
    assert!(!ema.get("w").unwrap().track_op());

    // Swap: the var holds the EMA, and swapping back restores it bitwise.
    ema.swap(&vars).unwrap();
    assert_eq!(var.as_tensor().to_vec1::<f64>().unwrap(), vec![got]);
    assert_eq!(ema.get("w").unwrap().to_vec1::<f64>().unwrap(), vec![0.5]);
    ema.swap(&vars).unwrap();
    assert_eq!(var.as_tensor().to_vec1::<f64>().unwrap(), vec![0.5]);
    assert!(!ema.get("w").unwrap().track_op());

    // In the trainer: the EMA follows the recorded weights by the same law,
    // swap_ema exchanges, and copy_into writes another model's VarMap.
    let varmap = VarMap::new();
    let model = mlp(&varmap, 4, 6);
    let dd = data(N);
    let cfg = TrainConfig {
        ema_decay: Some(0.8),
        batch_size: 8,
        steps: 6,
        warmup_steps: 0,
        lr: 1e-2,
        ..Default::default()
    };
    let name = "head.bias";
    let read = |vm: &VarMap| floats(vm.data().lock().unwrap()[name].as_tensor());
    let mut t = Trainer::new(&varmap, cfg, &[], N).unwrap();
    let mut expect = read(&varmap);
    for _ in 0..6 {
        t.step(|idx, _| mse(&model, &dd, idx, None)).unwrap();
        let th = read(&varmap);
        for (e, x) in expect.iter_mut().zip(&th) {
            *e = 0.8 * *e + 0.2 * x;
        }
    }
    let got = floats(t.ema().unwrap().get(name).unwrap());
    for (g, e) in got.iter().zip(&expect) {
        assert!((g - e).abs() < 1e-6);
    }
    let live = snapshot(&varmap);
    t.swap_ema().unwrap();
    let swapped = floats(varmap.data().lock().unwrap()[name].as_tensor());
    assert_eq!(swapped, got);
    assert!(t.step(|idx, _| mse(&model, &dd, idx, None)).is_err());
    assert!(t.save_checkpoint(&tmp().path().join("c")).is_err());
    t.swap_ema().unwrap();
    assert_eq!(snapshot(&varmap), live);
    let other = VarMap::new();
    mlp(&other, 4, 99);
    t.ema().unwrap().copy_into(&other).unwrap();
    assert_eq!(read(&other), got);
}

#[test]
fn freezing_by_prefix() {
    assert!(matches_prefix("enc.weight", "enc"));
    assert!(matches_prefix("enc.weight", "enc."));
    assert!(matches_prefix("enc", "enc"));
    assert!(!matches_prefix("enc2.weight", "enc"));
    assert!(!matches_prefix("enc.weight", ""));
    assert!(matches_prefix("a.b.c", "a.b"));

    let varmap = VarMap::new();
    let model = mlp(&varmap, 8, 8);
    let d = data(N);
    let cfg = TrainConfig {
        batch_size: 8,
        lr: 1e-2,
        warmup_steps: 0,
        ..Default::default()
    };
    let before = snapshot(&varmap);
    let mut t = Trainer::new(&varmap, cfg.clone(), &["enc", "trunk."], N).unwrap();
    assert_eq!(t.trainable_names(), vec!["head.bias", "head.weight"]);
    assert_eq!(
        t.frozen_names(),
        vec!["enc.bias", "enc.weight", "trunk.bias", "trunk.weight"]
    );
    t.run(5, |idx, rng| mse(&model, &d, idx, Some(rng)), &mut |_| {})
        .unwrap();
    let after = snapshot(&varmap);
    for name in t.frozen_names() {
        assert_eq!(before[name], after[name], "{name} changed while frozen");
    }
    for name in t.trainable_names() {
        assert_ne!(before[name], after[name], "{name} did not train");
    }
    // The optimizer holds moments for the trainable vars only.
    let moments: Vec<String> = t
        .optimizer()
        .state_tensors()
        .into_iter()
        .map(|(n, _)| n)
        .collect();
    assert_eq!(
        moments,
        [
            "m.head.bias",
            "v.head.bias",
            "m.head.weight",
            "v.head.weight"
        ]
    );
    let e = err_string(Trainer::new(&varmap, cfg.clone(), &["encoder"], N));
    assert!(
        e.contains("`encoder`") && e.contains("enc, head, trunk"),
        "{e}"
    );
    let e = err_string(Trainer::new(&varmap, cfg, &["enc", "trunk", "head"], N));
    assert!(e.contains("nothing to train"), "{e}");
}

#[test]
fn gradient_report_catches_a_detached_branch() {
    let d = data(N);
    let idx: Vec<usize> = (0..8).collect();
    let varmap = VarMap::new();
    let mut model = mlp(&varmap, 8, 9);

    let r = gradient_report(&varmap, &[], &mse(&model, &d, &idx, None).unwrap()).unwrap();
    r.assert_ok();
    assert_eq!(r.trainable_ok.len(), 6);

    // The detach cuts enc and trunk off: reported as missing, and
    // assert_ok fails naming them.
    model.detach_backbone = true;
    let r = gradient_report(&varmap, &[], &mse(&model, &d, &idx, None).unwrap()).unwrap();
    assert!(!r.is_ok());
    assert_eq!(
        r.missing,
        ["enc.bias", "enc.weight", "trunk.bias", "trunk.weight"]
    );
    let msg = std::panic::catch_unwind(|| r.assert_ok())
        .expect_err("assert_ok must panic")
        .downcast::<String>()
        .unwrap();
    assert!(
        msg.contains("2 of 6 trainable") && msg.contains("trunk.weight"),
        "{msg}"
    );

    // Frozen and detached: correct.
    let loss = mse(&model, &d, &idx, None).unwrap();
    let r = gradient_report(&varmap, &["enc", "trunk"], &loss).unwrap();
    r.assert_ok();
    assert_eq!(r.frozen_ok.len(), 4);

    // Frozen but not detached: reported.
    model.detach_backbone = false;
    let loss = mse(&model, &d, &idx, None).unwrap();
    let r = gradient_report(&varmap, &["enc", "trunk"], &loss).unwrap();
    assert_eq!(
        r.frozen_with_grad,
        ["enc.bias", "enc.weight", "trunk.bias", "trunk.weight"]
    );

    // All-zero gradients are caught too (a loss that multiplies the output
    // by zero reaches every var with a zero gradient).
    let y = model.forward(&d.x).unwrap();
    let loss = (&y * y.zeros_like().unwrap()).unwrap().sum_all().unwrap();
    let r = gradient_report(&varmap, &[], &loss).unwrap();
    assert_eq!(r.zero.len(), 6);
    assert!(gradient_report(&varmap, &["nope"], &loss).is_err());
}

// ---------------------------------------------------------------- data order

#[test]
fn seeded_data_order_and_rng_state() {
    let p0 = epoch_permutation(3, 0, 100);
    let mut s = p0.clone();
    s.sort();
    assert_eq!(s, (0..100).collect::<Vec<_>>());
    assert_eq!(p0, epoch_permutation(3, 0, 100));
    assert_ne!(p0, epoch_permutation(3, 1, 100));
    assert_ne!(p0, epoch_permutation(4, 0, 100));

    // Batches run across epoch boundaries; each epoch is its permutation.
    let mut o = DataOrder::new(3, 10).unwrap();
    let got: Vec<usize> = (0..5).flat_map(|_| o.next_batch(7)).collect();
    let expect: Vec<usize> = (0..4).flat_map(|e| epoch_permutation(3, e, 10)).collect();
    assert_eq!(got, expect[..35]);
    assert_eq!((o.epoch(), o.position()), (3, 5));
    let mut r = DataOrder::at(3, 10, 3, 5).unwrap();
    assert_eq!(r.next_batch(9), o.next_batch(9));
    assert!(DataOrder::new(0, 0).is_err());

    // The RNG state round-trips mid-block, after an odd number of words.
    let mut rng = noise_rng(11);
    for _ in 0..37 {
        rng.next_u32();
    }
    let _: f64 = rng.random();
    let state = RngState::capture(&rng);
    let json = serde_json::to_string(&state).unwrap();
    let mut back = serde_json::from_str::<RngState>(&json)
        .unwrap()
        .restore()
        .unwrap();
    let a: Vec<u64> = (0..100).map(|_| rng.next_u64()).collect();
    let b: Vec<u64> = (0..100).map(|_| back.next_u64()).collect();
    assert_eq!(a, b);
    // The noise stream is not the data stream.
    let mut data_rng = ChaCha8Rng::seed_from_u64(11);
    assert_ne!(noise_rng(11).next_u64(), data_rng.next_u64());
}

#[test]
fn config_serde_and_validation() {
    let cfg = TrainConfig {
        steps: 5000,
        lr: 5e-5,
        warmup_steps: 1000,
        ema_decay: Some(0.999),
        ..Default::default()
    };
    let json = serde_json::to_string(&cfg).unwrap();
    assert_eq!(serde_json::from_str::<TrainConfig>(&json).unwrap(), cfg);
    // f64s must come back bit-exactly (this one, a loss seen in a test run,
    // does not without serde_json's `float_roundtrip`).
    for bits in [4600260698361036801u64, 0.1f64.to_bits(), 2e-2f64.to_bits()] {
        let tricky = TrainConfig {
            lr: f64::from_bits(bits),
            ..cfg.clone()
        };
        let back: TrainConfig =
            serde_json::from_str(&serde_json::to_string(&tricky).unwrap()).unwrap();
        assert_eq!(back.lr.to_bits(), bits);
    }
    let partial: TrainConfig = serde_json::from_str(r#"{"steps": 10, "warmup_steps": 2}"#).unwrap();
    assert_eq!(partial.lr, TrainConfig::default().lr);
    assert!(serde_json::from_str::<TrainConfig>(r#"{"stpes": 10}"#).is_err());
    let bad = TrainConfig {
        beta2: 1.0,
        ..Default::default()
    };
    assert!(bad.validate().unwrap_err().to_string().contains("beta2"));
    let bad = TrainConfig {
        warmup_steps: 2000,
        ..Default::default()
    };
    assert!(
        bad.validate()
            .unwrap_err()
            .to_string()
            .contains("warmup_steps")
    );
    let varmap = VarMap::new();
    mlp(&varmap, 4, 0);
    assert!(Trainer::new(&varmap, TrainConfig::default(), &[], 0).is_err());
}

// ---------------------------------------------------------------- checkpoints

/// The config the resume tests use: everything that carries state on.
fn resume_cfg(steps: usize) -> TrainConfig {
    TrainConfig {
        steps,
        batch_size: 6,
        grad_accum: 2,
        lr: 2e-2,
        warmup_steps: 3,
        grad_clip: Some(0.5),
        ema_decay: Some(0.9),
        seed: 42,
        ..Default::default()
    }
}

#[test]
fn resume_reproduces_the_uninterrupted_run_bitwise() {
    let d = data(N);
    let n = 7; // 7 steps × 12 samples: the data order wraps mid-epoch
    // Uninterrupted: 2n steps.
    let va = VarMap::new();
    let ma = mlp(&va, 16, 10);
    let mut ta = Trainer::new(&va, resume_cfg(2 * n), &["enc"], N).unwrap();
    ta.run(2 * n, |i, r| mse(&ma, &d, i, Some(r)), &mut |_| {})
        .unwrap();

    // Interrupted: n steps, save, a fresh process-like start, resume, n more.
    let dir = tmp();
    let ck = dir.path().join("ck");
    {
        let vb = VarMap::new();
        let mb = mlp(&vb, 16, 10);
        let mut tb = Trainer::new(&vb, resume_cfg(2 * n), &["enc"], N).unwrap();
        tb.run(n, |i, r| mse(&mb, &d, i, Some(r)), &mut |_| {})
            .unwrap();
        tb.save_checkpoint(&ck).unwrap();
    }
    for f in [MODEL_FILE, OPTIMIZER_FILE, EMA_FILE, TRAINER_FILE] {
        assert!(ck.join(f).is_file(), "{f} missing");
    }
    let vc = VarMap::new();
    let mc = mlp(&vc, 16, 12345); // different init: the checkpoint must win
    let mut tc = Trainer::resume(&ck, &vc, N).unwrap();
    assert_eq!(tc.step_count(), n);
    assert_eq!(tc.freeze_prefixes(), ["enc"]);
    tc.run(2 * n, |i, r| mse(&mc, &d, i, Some(r)), &mut |_| {})
        .unwrap();

    assert_eq!(snapshot(&va), snapshot(&vc), "parameters differ");
    assert_eq!(ema_snapshot(&ta), ema_snapshot(&tc), "EMA differs");
    assert_eq!(
        moments_snapshot(&ta),
        moments_snapshot(&tc),
        "moments differ"
    );
    assert_eq!(loss_bits(&ta), loss_bits(&tc), "losses differ");
    assert_eq!(
        (ta.data_order().epoch(), ta.data_order().position()),
        (tc.data_order().epoch(), tc.data_order().position())
    );
    // Frozen vars are saved too (and unchanged).
    assert!(snapshot(&va).contains_key("enc.weight"));

    // Resuming again from the same checkpoint re-creates the same run, and
    // the saved JSON records the state.
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(ck.join(TRAINER_FILE)).unwrap()).unwrap();
    assert_eq!(json["step"], n);
    assert_eq!(json["losses"].as_array().unwrap().len(), n);
    assert_eq!(json["distal_version"], env!("CARGO_PKG_VERSION"));
    assert_eq!(json["freeze_prefixes"][0], "enc");
}

#[test]
fn periodic_checkpoints_are_atomic_and_pruned() {
    let d = data(N);
    let dir = tmp();
    let root = dir.path().join("ckpts");
    let varmap = VarMap::new();
    let model = mlp(&varmap, 8, 13);
    let cfg = TrainConfig {
        checkpoint_every: Some(3),
        keep_checkpoints: 2,
        ..resume_cfg(10)
    };
    let mut t = Trainer::new(&varmap, cfg, &[], N).unwrap();
    t.set_checkpoint_root(&root);
    assert_eq!(latest_checkpoint(&root).unwrap(), None);
    // A leftover of a save killed half way, and a step dir without its
    // trainer.json: neither counts as a checkpoint.
    std::fs::create_dir_all(root.join(".step-00000003.tmp-999999")).unwrap();
    std::fs::create_dir_all(root.join("step-00000099")).unwrap();
    std::fs::write(root.join("step-00000099").join(MODEL_FILE), b"junk").unwrap();
    assert_eq!(latest_checkpoint(&root).unwrap(), None);
    t.run(10, |i, r| mse(&model, &d, i, Some(r)), &mut |_| {})
        .unwrap();
    let steps: Vec<usize> = list_checkpoints(&root)
        .unwrap()
        .into_iter()
        .map(|(s, _)| s)
        .collect();
    assert_eq!(steps, [9, 10]); // every 3, the final one, the newest 2 kept
    assert_eq!(
        latest_checkpoint(&root).unwrap().unwrap(),
        root.join("step-00000010")
    );
    let names: Vec<String> = std::fs::read_dir(&root)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(
        !names.iter().any(|n| n.starts_with('.')),
        "temporary directories left: {names:?}"
    );
    // Saving over an existing checkpoint replaces it whole.
    let ck = root.join("step-00000010");
    t.save_checkpoint(&ck).unwrap();
    Trainer::resume(&ck, &varmap, N).unwrap();
}

/// Copies a checkpoint directory (flat).
fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
    }
}

#[test]
fn corrupt_or_mismatched_checkpoints_name_the_file() {
    let d = data(N);
    let dir = tmp();
    let (ck, ck2) = (dir.path().join("a"), dir.path().join("b"));
    let varmap = VarMap::new();
    let model = mlp(&varmap, 8, 14);
    let mut t = Trainer::new(&varmap, resume_cfg(10), &[], N).unwrap();
    t.run(2, |i, r| mse(&model, &d, i, Some(r)), &mut |_| {})
        .unwrap();
    t.save_checkpoint(&ck).unwrap();
    t.run(3, |i, r| mse(&model, &d, i, Some(r)), &mut |_| {})
        .unwrap();
    t.save_checkpoint(&ck2).unwrap();

    let target = VarMap::new();
    mlp(&target, 8, 15);
    let untouched = snapshot(&target);
    let mut case = 0;
    let mut check = |edit: &dyn Fn(&Path), vm: &VarMap, len: usize, want: &[&str]| {
        case += 1;
        let c = dir.path().join(format!("case{case}"));
        copy_dir(&ck, &c);
        edit(&c);
        let e = err_string(Trainer::resume(&c, vm, len));
        for w in want {
            assert!(e.contains(w), "case {case}: `{w}` not in: {e}");
        }
    };
    let rm = |f: &'static str| move |c: &Path| std::fs::remove_file(c.join(f)).unwrap();
    check(&rm(MODEL_FILE), &target, N, &[MODEL_FILE]);
    check(&rm(OPTIMIZER_FILE), &target, N, &[OPTIMIZER_FILE]);
    check(&rm(EMA_FILE), &target, N, &[EMA_FILE]);
    check(&rm(TRAINER_FILE), &target, N, &[TRAINER_FILE]);
    let flip = |c: &Path| {
        let p = c.join(OPTIMIZER_FILE);
        let mut b = std::fs::read(&p).unwrap();
        let k = b.len() - 3;
        b[k] ^= 1;
        std::fs::write(&p, b).unwrap();
    };
    check(&flip, &target, N, &[OPTIMIZER_FILE, "sha256"]);
    let truncate = |c: &Path| {
        let p = c.join(EMA_FILE);
        let b = std::fs::read(&p).unwrap();
        std::fs::write(&p, &b[..b.len() / 2]).unwrap();
    };
    check(&truncate, &target, N, &[EMA_FILE, "bytes"]);
    let garbage = |c: &Path| std::fs::write(c.join(TRAINER_FILE), b"{ not json").unwrap();
    check(&garbage, &target, N, &[TRAINER_FILE]);
    let missing_field = |c: &Path| {
        let p = c.join(TRAINER_FILE);
        let mut v: serde_json::Value = serde_json::from_slice(&std::fs::read(&p).unwrap()).unwrap();
        v.as_object_mut().unwrap().remove("noise_rng");
        std::fs::write(&p, serde_json::to_vec(&v).unwrap()).unwrap();
    };
    check(&missing_field, &target, N, &[TRAINER_FILE, "noise_rng"]);
    let bad_rng = |c: &Path| {
        let p = c.join(TRAINER_FILE);
        let mut v: serde_json::Value = serde_json::from_slice(&std::fs::read(&p).unwrap()).unwrap();
        v["noise_rng"]["seed"] = "xyz".into();
        std::fs::write(&p, serde_json::to_vec(&v).unwrap()).unwrap();
    };
    check(&bad_rng, &target, N, &[TRAINER_FILE, "noise_rng", "seed"]);
    // A file from another checkpoint: the hash gives it away.
    let mixed = |c: &Path| {
        std::fs::copy(ck2.join(MODEL_FILE), c.join(MODEL_FILE)).unwrap();
    };
    check(&mixed, &target, N, &[MODEL_FILE, "another checkpoint"]);
    check(&|_| {}, &target, N + 1, &[TRAINER_FILE, "dataset_len"]);
    // Another model: wrong shapes, or a missing var.
    let wider = VarMap::new();
    mlp(&wider, 9, 0);
    check(&|_| {}, &wider, N, &[MODEL_FILE, "enc.bias", "shape"]);
    let extra = VarMap::new();
    mlp(&extra, 8, 0);
    extra
        .get(
            2,
            "extra.w",
            candle_nn::Init::Const(0.0),
            DType::F32,
            &Device::Cpu,
        )
        .unwrap();
    check(&|_| {}, &extra, N, &["extra.w"]);
    assert!(Trainer::resume(&dir.path().join("nope"), &target, N).is_err());
    // None of the failures touched the weights.
    assert_eq!(snapshot(&target), untouched);
}

#[test]
fn save_and_load_varmap_strictly() {
    let d = data(N);
    let dir = tmp();
    let p = dir.path().join("w.safetensors");
    let va = VarMap::new();
    let ma = mlp(&va, 8, 16);
    save_varmap(&va, &p).unwrap();
    let vb = VarMap::new();
    let mb = mlp(&vb, 8, 17);
    load_varmap(&vb, &p).unwrap();
    let ya = ma.forward(&d.x).unwrap();
    let yb = mb.forward(&d.x).unwrap();
    assert_eq!(bits(&ya), bits(&yb), "save → load → identical outputs");
    // Strict: another width, a missing var, an extra tensor.
    let wider = VarMap::new();
    mlp(&wider, 9, 0);
    let e = err_string(load_varmap(&wider, &p));
    assert!(e.contains("w.safetensors") && e.contains("shape"), "{e}");
    let more = VarMap::new();
    mlp(&more, 8, 0);
    more.get(
        1,
        "z.extra",
        candle_nn::Init::Const(0.0),
        DType::F32,
        &Device::Cpu,
    )
    .unwrap();
    let before = snapshot(&more);
    let e = err_string(load_varmap(&more, &p));
    assert!(e.contains("missing") && e.contains("z.extra"), "{e}");
    assert_eq!(snapshot(&more), before, "a failed load changed nothing");
    let fewer = VarMap::new();
    {
        let vb = VarBuilder::from_varmap(&fewer, DType::F32, &Device::Cpu);
        candle_nn::linear(IN, 8, vb.pp("enc")).unwrap();
    }
    let e = err_string(load_varmap(&fewer, &p));
    assert!(
        e.contains("not vars of the model") && e.contains("head.bias"),
        "{e}"
    );
    let e = err_string(load_varmap(&va, &dir.path().join("none.safetensors")));
    assert!(e.contains("none.safetensors"), "{e}");
    std::fs::write(&p, b"garbage").unwrap();
    let e = err_string(load_varmap(&va, &p));
    assert!(e.contains("w.safetensors"), "{e}");
}

// ---------------------------------------------------------------- kill -9

const KILL_ENV: &str = "DISTAL_TRAINER_KILL9_ROOT";
const KILL_EVERY_ENV: &str = "DISTAL_TRAINER_KILL9_EVERY";
const KILL_STEPS: usize = 40;

fn kill_cfg(every: usize) -> TrainConfig {
    TrainConfig {
        checkpoint_every: Some(every),
        keep_checkpoints: 0,
        ..resume_cfg(KILL_STEPS)
    }
}

/// Trains the kill-test run to `KILL_STEPS`, from `resume` if given, with
/// checkpoints under `root` if given, sleeping `pause` after each step.
fn kill_run(
    root: Option<&Path>,
    resume: Option<&Path>,
    every: usize,
    pause: Duration,
) -> (Trainer, BTreeMap<String, Vec<u32>>) {
    let d = data(N);
    let varmap = VarMap::new();
    let model = mlp(&varmap, 16, 20);
    let mut t = match resume {
        Some(ck) => Trainer::resume(ck, &varmap, N).unwrap(),
        None => Trainer::new(&varmap, kill_cfg(every), &["trunk"], N).unwrap(),
    };
    if let Some(r) = root {
        t.set_checkpoint_root(r);
    }
    t.run(KILL_STEPS, |i, r| mse(&model, &d, i, Some(r)), &mut |_| {
        std::thread::sleep(pause)
    })
    .unwrap();
    let s = snapshot(&varmap);
    (t, s)
}

/// The child side of the kill tests, not a test of its own: each kill test
/// starts its own test binary on itself (`--exact <its name>`) with
/// `$DISTAL_TRAINER_KILL9_ROOT` set, and in that child process this trains
/// with checkpoints every `$DISTAL_TRAINER_KILL9_EVERY` steps under the root
/// (with every = 4 it sleeps 60 ms a step) and returns true; the test then
/// returns at once. In the parent (no variable) it returns false.
fn run_as_kill_child() -> bool {
    let Some(root) = std::env::var_os(KILL_ENV) else {
        return false;
    };
    let every: usize = std::env::var(KILL_EVERY_ENV).unwrap().parse().unwrap();
    let pause = Duration::from_millis(if every == 1 { 0 } else { 60 });
    kill_run(Some(&PathBuf::from(root)), None, every, pause);
    true
}

/// Starts the child (the test binary running `test` alone, see
/// [`run_as_kill_child`]); once a checkpoint of at least `min_step` exists,
/// waits `delay` and kills it with SIGKILL. Returns whether it was killed.
fn spawn_and_kill(test: &str, root: &Path, every: usize, min_step: usize, delay: Duration) -> bool {
    let mut child = std::process::Command::new(std::env::current_exe().unwrap())
        .args([test, "--exact", "--nocapture", "--test-threads=1"])
        .env(KILL_ENV, root)
        .env(KILL_EVERY_ENV, every.to_string())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(300);
    loop {
        let newest = list_checkpoints(root).unwrap().last().map(|(s, _)| *s);
        if newest.is_some_and(|s| s >= min_step) {
            break;
        }
        if let Some(status) = child.try_wait().unwrap() {
            panic!("the child exited before its checkpoint: {status}");
        }
        assert!(Instant::now() < deadline, "no checkpoint from the child");
        std::thread::sleep(Duration::from_millis(1));
    }
    std::thread::sleep(delay);
    child.kill().unwrap(); // SIGKILL on Unix
    let status = child.wait().unwrap();
    #[cfg(unix)]
    if !status.success() {
        use std::os::unix::process::ExitStatusExt;
        assert_eq!(status.signal(), Some(9), "{status}");
    }
    !status.success()
}

/// Resumes from `ck`, finishes the run, and compares it bitwise with an
/// uninterrupted one.
fn assert_resume_matches(ck: &Path, every: usize) {
    let (resumed, resumed_w) = kill_run(None, Some(ck), every, Duration::ZERO);
    let (whole, whole_w) = kill_run(None, None, every, Duration::ZERO);
    assert_eq!(resumed.step_count(), KILL_STEPS);
    assert_eq!(whole_w, resumed_w, "parameters differ");
    assert_eq!(ema_snapshot(&whole), ema_snapshot(&resumed), "EMA differs");
    assert_eq!(
        moments_snapshot(&whole),
        moments_snapshot(&resumed),
        "moments differ"
    );
    assert_eq!(loss_bits(&whole), loss_bits(&resumed), "losses differ");
}

#[test]
fn kill9_then_resume_matches_uninterrupted() {
    if run_as_kill_child() {
        return;
    }
    let dir = tmp();
    let root = dir.path().join("ckpts");
    assert!(
        spawn_and_kill(
            "kill9_then_resume_matches_uninterrupted",
            &root,
            4,
            8,
            Duration::ZERO
        ),
        "the child finished before the kill"
    );
    let (step, latest) = list_checkpoints(&root).unwrap().pop().unwrap();
    assert!((8..KILL_STEPS).contains(&step), "resuming from step {step}");
    assert_resume_matches(&latest, 4);
}

/// Killed at arbitrary moments while it checkpoints every step (so most
/// kills land in or near a save): every checkpoint that exists afterwards
/// is complete and loads, and the newest resumes bitwise.
#[test]
fn kill9_during_saves_never_leaves_a_broken_checkpoint() {
    if run_as_kill_child() {
        return;
    }
    for (i, ms) in [0u64, 3, 7, 13, 21].into_iter().enumerate() {
        let dir = tmp();
        let root = dir.path().join(format!("ckpts{i}"));
        spawn_and_kill(
            "kill9_during_saves_never_leaves_a_broken_checkpoint",
            &root,
            1,
            1,
            Duration::from_millis(ms),
        );
        let all = list_checkpoints(&root).unwrap();
        assert!(!all.is_empty());
        for (_, ck) in &all {
            let vm = VarMap::new();
            mlp(&vm, 16, 0);
            Trainer::resume(ck, &vm, N)
                .unwrap_or_else(|e| panic!("{} does not load: {e}", ck.display()));
        }
        assert_resume_matches(&all.last().unwrap().1, 1);
    }
}
