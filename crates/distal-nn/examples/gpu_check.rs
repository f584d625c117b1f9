//! The GPU check of issue 19, which `tools/gpu/check.sh` runs on a GPU
//! machine (build it with `--features cuda`; see tools/gpu/README.md):
//!
//! 1. **parity:** the tiny LeRobot pi0.5 and the paper's value net
//!    (committed fixtures) on the device against the CPU and against the
//!    PyTorch references, in f32 and bf16;
//! 2. **pi05_latency:** full-size pi0.5 (`tools/bench/pi05_full`: the
//!    pi05_libero sizes) with random weights, bf16, 2 cameras at 224², 10
//!    Euler steps, action
//!    horizons 10 and 50, batch 1 and the CFG batch of 2: p50/p99 over
//!    `--runs` samples after warm-up;
//! 3. **embed:** SigLIP So400m features (`distal embed`'s pre-LM features)
//!    of 2-camera frames in batches of 64, frames/s;
//! 4. **value_train_step:** the paper's value net (SigLIP So400m +
//!    Gemma3-270M), batch 32: forward, cross-entropy, backward, AdamW;
//! 5. **pi05_finetune_step:** full-size pi0.5 expert-only fine-tune step
//!    (f32 parameters, bf16 compute), batch 32, horizon 50.
//!
//! Each section's figures (or its error) go into `--out` (JSON, rewritten
//! atomically after every section, so a timeout keeps what was done), with
//! each section's start and end time for matching against a memory log.
//!
//! ```text
//! gpu_check [--device cuda:0] [--out gpu_figures.json]
//!           [--fixtures crates/distal-nn/tests/fixtures] [--runs 50]
//!           [--sections parity,pi05_latency,embed,value_train_step,pi05_finetune_step]
//!           [--quick]
//! ```
//!
//! `--quick` uses tiny sizes everywhere (a CPU dry run of the whole
//! program: `gpu_check --device cpu --quick`).

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::time::{Instant, SystemTime, UNIX_EPOCH};

use candle_core::{DType, Device, Result, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use distal_nn::device::{DeviceSpec, describe};
use distal_nn::flow::SampleOpts;
use distal_nn::obs::ObsBatch;
use distal_nn::pi05::{self, Pi05, Pi05Config, Pi05Obs, Weights};
use distal_nn::train::{AdamW, AdamWParams};
use distal_nn::traits::ValueModel;
use distal_nn::value_vlm::{VlmValueConfig, VlmValueNet};
use serde_json::{Value, json};

struct Args {
    device: DeviceSpec,
    out: PathBuf,
    fixtures: PathBuf,
    runs: usize,
    sections: Vec<String>,
    quick: bool,
}

const SECTIONS: [&str; 5] = [
    "parity",
    "pi05_latency",
    "embed",
    "value_train_step",
    "pi05_finetune_step",
];

fn args() -> std::result::Result<Args, String> {
    let mut a = Args {
        device: DeviceSpec::Cuda(0),
        out: PathBuf::from("gpu_figures.json"),
        fixtures: PathBuf::from("crates/distal-nn/tests/fixtures"),
        runs: 50,
        sections: SECTIONS.iter().map(|s| s.to_string()).collect(),
        quick: false,
    };
    let mut it = std::env::args().skip(1);
    while let Some(k) = it.next() {
        let mut val = || it.next().ok_or(format!("{k} needs a value"));
        match k.as_str() {
            "--device" => a.device = val()?.parse().map_err(|e| format!("{e}"))?,
            "--out" => a.out = PathBuf::from(val()?),
            "--fixtures" => a.fixtures = PathBuf::from(val()?),
            "--runs" => {
                a.runs = val()?
                    .parse()
                    .map_err(|_| "--runs takes a positive integer".to_string())?;
                if a.runs == 0 {
                    return Err("--runs takes a positive integer".into());
                }
            }
            "--sections" => {
                a.sections = val()?.split(',').map(|s| s.trim().to_string()).collect();
                if let Some(bad) = a.sections.iter().find(|s| !SECTIONS.contains(&s.as_str())) {
                    return Err(format!("unknown section {bad:?} (known: {SECTIONS:?})"));
                }
            }
            "--quick" => a.quick = true,
            "-h" | "--help" => {
                println!(
                    "gpu_check [--device cuda:0] [--out FILE] [--fixtures DIR] [--runs N] \
                     [--sections {}] [--quick]",
                    SECTIONS.join(",")
                );
                std::process::exit(0);
            }
            other => return Err(format!("unknown argument {other:?} (see --help)")),
        }
    }
    Ok(a)
}

fn train_err(e: distal_nn::train::Error) -> candle_core::Error {
    candle_core::Error::Msg(e.to_string())
}

fn now_ms() -> u128 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_millis())
        .unwrap_or(0)
}

/// Relative error `max|a − b| / max|b|`.
fn rel(a: &Tensor, b: &Tensor) -> Result<f64> {
    let a = a.to_device(&Device::Cpu)?.to_dtype(DType::F32)?;
    let b = b.to_device(&Device::Cpu)?.to_dtype(DType::F32)?;
    if a.dims() != b.dims() {
        candle_core::bail!("shapes differ: {:?} against {:?}", a.dims(), b.dims());
    }
    let d = (&a - &b)?.abs()?.max_all()?.to_scalar::<f32>()? as f64;
    let s = b.abs()?.max_all()?.to_scalar::<f32>()? as f64;
    Ok(d / s.max(1e-12))
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

/// Times `f` `runs` times after `warm` warm-up calls (each call ends with
/// the device synchronised): p50, p99, mean and min in ms.
fn time(
    dev: &Device,
    warm: usize,
    runs: usize,
    mut f: impl FnMut() -> Result<()>,
) -> Result<Value> {
    for _ in 0..warm {
        f()?;
        dev.synchronize()?;
    }
    let mut ms = Vec::with_capacity(runs);
    for _ in 0..runs {
        let t0 = Instant::now();
        f()?;
        dev.synchronize()?;
        ms.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    let mean = ms.iter().sum::<f64>() / ms.len() as f64;
    ms.sort_by(f64::total_cmp);
    Ok(json!({
        "p50_ms": percentile(&ms, 0.5),
        "p99_ms": percentile(&ms, 0.99),
        "mean_ms": mean,
        "min_ms": ms[0],
        "runs": runs,
    }))
}

// ------------------------------------------------------------------ parity

fn load_map(path: &Path, dev: &Device) -> Result<HashMap<String, Tensor>> {
    candle_core::safetensors::load(path, dev)
        .map_err(|e| candle_core::Error::Msg(format!("{}: {e}", path.display())))
}

fn pi05_obs(inp: &HashMap<String, Tensor>, branch: &str, dev: &Device) -> Result<Pi05Obs> {
    let get = |k: &str| -> Result<Tensor> {
        inp.get(k)
            .ok_or_else(|| candle_core::Error::Msg(format!("inputs.safetensors has no {k}")))?
            .to_device(dev)
    };
    let slots = (0..)
        .take_while(|i| inp.contains_key(&format!("image_{i}")))
        .count();
    let images: Vec<Tensor> = (0..slots)
        .map(|i| get(&format!("image_{i}")))
        .collect::<Result<_>>()?;
    let masks: Vec<Tensor> = (0..slots)
        .map(|i| get(&format!("image_mask_{i}")))
        .collect::<Result<_>>()?;
    Ok(Pi05Obs {
        images: Tensor::stack(&images, 1)?,
        image_masks: Tensor::stack(&masks, 1)?,
        tokens: get(&format!("tokens_{branch}"))?.to_dtype(DType::U32)?,
        token_mask: get(&format!("mask_{branch}"))?,
    })
}

/// pi0.5's outputs at the fixture's inputs: SigLIP tokens of slot 0, the
/// post-LM features, the velocity, 10-step conditional actions and the
/// training loss.
fn pi05_outputs(
    m: &Pi05,
    inp: &HashMap<String, Tensor>,
    dev: &Device,
) -> Result<Vec<(String, Tensor)>> {
    let get = |k: &str| -> Result<Tensor> {
        inp.get(k)
            .ok_or_else(|| candle_core::Error::Msg(format!("inputs.safetensors has no {k}")))?
            .to_device(dev)
    };
    let cfg = m.config().clone();
    let uncond = pi05_obs(inp, "uncond", dev)?;
    let cond = pi05_obs(inp, "cond", dev)?;
    let cache = m.prefix(&uncond)?;
    Ok(vec![
        ("siglip_tokens_0".into(), m.siglip_tokens(&get("image_0")?)?),
        ("post_lm_pooled".into(), m.post_lm_features(&uncond)?),
        (
            "velocity".into(),
            m.velocity(&cache, &get("x_t")?, &get("t")?)?,
        ),
        (
            "actions_cond".into(),
            m.sample_actions(&cond, &get("noise")?, &SampleOpts::conditional(10))?,
        ),
        (
            "loss".into(),
            m.loss(
                &cond,
                &get("actions")?,
                &get("train_noise")?,
                &get("train_time")?,
                Some(cfg.action_dim),
            )?
            .reshape(1)?,
        ),
    ])
}

fn parity(a: &Args, dev: &Device) -> Result<Value> {
    let cpu = Device::Cpu;
    let mut out = serde_json::Map::new();

    // pi0.5, LeRobot's tiny random checkpoint.
    let dir = a.fixtures.join("pi05");
    let sizes = pi05::read_sizes(&dir)
        .map_err(|e| candle_core::Error::Msg(e.to_string()))?
        .ok_or_else(|| candle_core::Error::Msg(format!("{}: no sizes.json", dir.display())))?;
    let cfg = Pi05Config::from_lerobot_json(&dir.join("lerobot/config.json"), Some(&sizes))
        .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
    let weights = dir.join("lerobot/model.safetensors");
    let inp = load_map(&dir.join("inputs.safetensors"), &cpu)?;
    let reference = load_map(&dir.join("outputs.safetensors"), &cpu)?;
    let build = |d: &Device, dt: DType| -> Result<Pi05> {
        let w = Weights::read(&weights, d).map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        pi05::load::build(&w, &cfg, dt, d).map_err(|e| candle_core::Error::Msg(e.to_string()))
    };
    let on_cpu = pi05_outputs(&build(&cpu, DType::F32)?, &inp, &cpu)?;
    let mut pass = true;
    let mut worst_f32: f64 = 0.0;
    let mut p = serde_json::Map::new();
    for dt in [DType::F32, DType::BF16] {
        let got = pi05_outputs(&build(dev, dt)?, &inp, dev)?;
        let mut rows = serde_json::Map::new();
        for ((name, g), (_, c)) in got.iter().zip(&on_cpu) {
            let vs_cpu = rel(g, c)?;
            let vs_ref = match reference.get(name) {
                Some(r) => json!(rel(g, r)?),
                None => Value::Null,
            };
            if dt == DType::F32 {
                worst_f32 = worst_f32.max(vs_cpu);
                pass &= vs_cpu <= 1e-4;
            }
            rows.insert(
                name.clone(),
                json!({"vs_cpu_f32": vs_cpu, "vs_lerobot": vs_ref}),
            );
        }
        p.insert(format!("{dt:?}").to_lowercase(), Value::Object(rows));
    }
    out.insert("pi05_tiny".into(), Value::Object(p));

    // The paper's value net, tiny, against the PyTorch reference.
    let g = a.fixtures.join("gemma3");
    let vcfg: VlmValueConfig = serde_json::from_str(
        &std::fs::read_to_string(g.join("value_config.json"))
            .map_err(|e| candle_core::Error::Msg(format!("{}: {e}", g.display())))?,
    )
    .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
    let io = load_map(&g.join("value_io.safetensors"), &cpu)?;
    let value_logits = |d: &Device, dt: DType| -> Result<Tensor> {
        let vb = VarBuilder::from_tensors(
            load_map(&g.join("value_model.safetensors"), d)?,
            DType::F32,
            d,
        );
        let net = VlmValueNet::from_vb(&vb, &vcfg)?.with_dtype(dt);
        let obs = ObsBatch {
            images: Some(io["images"].to_device(d)?),
            image_tokens: None,
            state: io["state"].to_device(d)?,
            tokens: io["tokens"].to_device(d)?,
            token_mask: io["token_mask"].to_device(d)?,
        };
        net.logits(&obs)
    };
    let cpu_logits = value_logits(&cpu, DType::F32)?;
    let mut v = serde_json::Map::new();
    for dt in [DType::F32, DType::BF16] {
        let l = value_logits(dev, dt)?;
        let vs_cpu = rel(&l, &cpu_logits)?;
        if dt == DType::F32 {
            worst_f32 = worst_f32.max(vs_cpu);
            pass &= vs_cpu <= 1e-4;
        }
        v.insert(
            format!("{dt:?}").to_lowercase(),
            json!({"logits": {"vs_cpu_f32": vs_cpu, "vs_pytorch": rel(&l, &io["logits"])?}}),
        );
    }
    out.insert("value_tiny".into(), Value::Object(v));
    out.insert("f32_worst_vs_cpu".into(), json!(worst_f32));
    out.insert("f32_within_1e-4".into(), json!(pass));
    Ok(Value::Object(out))
}

// --------------------------------------------------------------- full size

/// pi0.5 at `cfg`'s sizes with random weights: built in f32 on the device
/// (candle's CUDA random fill has no bf16), then cast.
fn random_pi05(cfg: &Pi05Config, dtype: DType, dev: &Device) -> Result<(Pi05, VarMap)> {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, dev);
    let m = Pi05::new(&vb, cfg)?;
    if dtype == DType::F32 {
        return Ok((m, vm));
    }
    let cast: HashMap<String, Tensor> = vm
        .data()
        .lock()
        .expect("a fresh VarMap")
        .iter()
        .map(|(k, v)| Ok((k.clone(), v.as_tensor().to_dtype(dtype)?)))
        .collect::<Result<_>>()?;
    drop(m);
    let m = Pi05::new(&VarBuilder::from_tensors(cast, dtype, dev), cfg)?;
    Ok((m, VarMap::new()))
}

/// The full-size config (tools/bench/pi05_full: pi05_libero's sizes, the
/// base and left-wrist cameras at 224², 200 prompt tokens), or with
/// `--quick` the tiny parity checkpoint's, at action horizon `horizon`.
fn full_config(quick: bool, horizon: usize) -> Result<Pi05Config> {
    let msg = |e: pi05::Error| candle_core::Error::Msg(e.to_string());
    let mut cfg = if quick {
        let dir = PathBuf::from("crates/distal-nn/tests/fixtures/pi05");
        let sizes = pi05::read_sizes(&dir)
            .map_err(msg)?
            .ok_or_else(|| candle_core::Error::Msg("no tiny sizes.json".into()))?;
        Pi05Config::from_lerobot_json(&dir.join("lerobot/config.json"), Some(&sizes))
            .map_err(msg)?
    } else {
        Pi05Config::from_lerobot_json(Path::new("tools/bench/pi05_full/config.json"), None)
            .map_err(msg)?
    };
    cfg.chunk_size = horizon;
    Ok(cfg)
}

fn pi05_latency(a: &Args, dev: &Device) -> Result<Value> {
    let mut rows = Vec::new();
    let base = full_config(a.quick, 50)?;
    let (model, _) = random_pi05(&base, DType::BF16, dev)?;
    let views = 2.min(base.image_keys.len());
    for horizon in [10, 50] {
        let mut cfg = base.clone();
        cfg.chunk_size = horizon;
        let obs = Pi05Obs::synthetic(&cfg, 1, views, dev)?;
        let noise = Tensor::randn(0f32, 1.0, (1, horizon, cfg.max_action_dim), dev)?;
        for guided in [false, true] {
            let opts = SampleOpts {
                uncond: guided.then_some(&obs),
                guidance: 1.5,
                ..SampleOpts::conditional(10)
            };
            let t = time(dev, 3, a.runs, || {
                model
                    .sample_actions(&obs, &noise, &opts)?
                    .to_device(&Device::Cpu)?;
                Ok(())
            })?;
            rows.push(json!({
                "horizon": horizon,
                "batch": if guided { 2 } else { 1 },
                "cfg": guided,
                "euler_steps": 10,
                "timing": t,
            }));
        }
    }
    Ok(json!({
        "dtype": "bf16",
        "views": views,
        "image_size": base.vision.image_size,
        "prefix_len": base.prefix_len(),
        "rows": rows,
    }))
}

fn embed(a: &Args, dev: &Device) -> Result<Value> {
    let cfg = full_config(a.quick, 10)?;
    let (model, _) = random_pi05(&cfg, DType::BF16, dev)?;
    let views = 2.min(cfg.image_keys.len());
    let batch = 64;
    let size = cfg.vision.image_size;
    let images = Tensor::rand(-1f32, 1.0, (batch, views, 3, size, size), dev)?;
    let t = time(dev, 2, a.runs.min(20), || {
        model
            .siglip_features(&images, None)?
            .to_device(&Device::Cpu)?;
        Ok(())
    })?;
    let p50 = t["p50_ms"].as_f64().unwrap_or(f64::NAN);
    Ok(json!({
        "dtype": "bf16",
        "batch_frames": batch,
        "cameras": views,
        "image_size": size,
        "frames_per_s": batch as f64 / (p50 / 1e3),
        "images_per_s": (batch * views) as f64 / (p50 / 1e3),
        "timing": t,
    }))
}

fn value_train_step(a: &Args, dev: &Device) -> Result<Value> {
    let mut out = serde_json::Map::new();
    let cfg = if a.quick {
        let g = a.fixtures.join("gemma3/value_config.json");
        serde_json::from_str(
            &std::fs::read_to_string(&g)
                .map_err(|e| candle_core::Error::Msg(format!("{}: {e}", g.display())))?,
        )
        .map_err(|e| candle_core::Error::Msg(e.to_string()))?
    } else {
        VlmValueConfig::default()
    };
    let b = 32;
    for dt in [DType::BF16, DType::F32] {
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, dev);
        let net = VlmValueNet::from_vb(&vb, &cfg)?.with_dtype(dt);
        let s = cfg.vision.image_size;
        let obs = ObsBatch {
            images: Some(Tensor::rand(-1f32, 1.0, (b, cfg.cameras, 3, s, s), dev)?),
            image_tokens: None,
            state: Tensor::randn(0f32, 1.0, (b, cfg.state_dim), dev)?,
            tokens: Tensor::zeros((b, cfg.max_prompt_len), DType::U32, dev)?,
            token_mask: Tensor::ones((b, cfg.max_prompt_len), DType::U8, dev)?,
        };
        let returns: Vec<f64> = (0..b).map(|i| -(i as f64) / b as f64).collect();
        let targets = net.targets(&returns, distal_core::bins::TargetKind::HlGauss)?;
        let vars: Vec<(String, Var)> = vm
            .data()
            .lock()
            .expect("fresh")
            .iter()
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        let params: usize = vars.iter().map(|(_, v)| v.elem_count()).sum();
        let mut opt = AdamW::new(vars, AdamWParams::default()).map_err(train_err)?;
        let t = time(dev, 2, a.runs.min(10), || {
            let loss = net.loss(&obs, &targets)?;
            let grads = loss.backward()?;
            opt.step_store(1e-5, &grads).map_err(train_err)
        })?;
        out.insert(
            format!("{dt:?}").to_lowercase(),
            json!({"batch": b, "parameters": params, "timing": t}),
        );
    }
    Ok(Value::Object(out))
}

fn pi05_finetune_step(a: &Args, dev: &Device) -> Result<Value> {
    let mut cfg = full_config(a.quick, 50)?;
    cfg.train_expert_only = true;
    let vm = VarMap::new();
    let _ = Pi05::new(&VarBuilder::from_varmap(&vm, DType::F32, dev), &cfg)?;
    // As `pi05::load::build_trainable`: the frozen backbone through
    // detached views (no autograd graph through the prefix).
    let (mut views, mut trainable) = (HashMap::new(), Vec::new());
    let mut frozen = 0usize;
    for (k, v) in vm.data().lock().expect("fresh").iter() {
        if k.starts_with(pi05::model::BACKBONE_PREFIX) {
            frozen += v.elem_count();
            views.insert(k.clone(), v.as_tensor().detach());
        } else {
            views.insert(k.clone(), v.as_tensor().clone());
            trainable.push((k.clone(), v.clone()));
        }
    }
    let params: usize = trainable.iter().map(|(_, v)| v.elem_count()).sum();
    let model =
        Pi05::new(&VarBuilder::from_tensors(views, DType::F32, dev), &cfg)?.with_dtype(DType::BF16);
    let mut opt = AdamW::new(trainable, AdamWParams::default()).map_err(train_err)?;
    let b = 32;
    let views_n = 2.min(cfg.image_keys.len());
    let obs = Pi05Obs::synthetic(&cfg, b, views_n, dev)?;
    let actions = Tensor::randn(0f32, 1.0, (b, cfg.chunk_size, cfg.max_action_dim), dev)?;
    let noise = Tensor::randn(0f32, 1.0, (b, cfg.chunk_size, cfg.max_action_dim), dev)?;
    let tt = Tensor::rand(0.001f32, 1.0, b, dev)?;
    let t = time(dev, 2, a.runs.min(10), || {
        let loss = model.loss(&obs, &actions, &noise, &tt, Some(cfg.action_dim))?;
        let grads = loss.backward()?;
        opt.step_store(5e-5, &grads).map_err(train_err)
    })?;
    Ok(json!({
        "batch": b,
        "horizon": cfg.chunk_size,
        "parameters_trained": params,
        "parameters_frozen": frozen,
        "dtype": "bf16 compute, f32 parameters and AdamW state",
        "timing": t,
    }))
}

fn write(out: &Path, v: &Value) {
    let tmp = out.with_extension("json.tmp");
    let text = serde_json::to_string_pretty(v).unwrap_or_default() + "\n";
    if std::fs::write(&tmp, text)
        .and_then(|_| std::fs::rename(&tmp, out))
        .is_err()
    {
        eprintln!("gpu_check: cannot write {}", out.display());
    }
}

fn main() {
    let a = match args() {
        Ok(a) => a,
        Err(e) => {
            eprintln!("gpu_check: {e}");
            std::process::exit(2);
        }
    };
    let dev = match a.device.open() {
        Ok(d) => d,
        Err(e) => {
            eprintln!("gpu_check: {e}");
            std::process::exit(1);
        }
    };
    let mut report = BTreeMap::<String, Value>::new();
    report.insert("device".into(), json!(describe(&dev)));
    report.insert("quick".into(), json!(a.quick));
    report.insert("cuda_built".into(), json!(distal_nn::device::cuda_built()));
    let mut phases = Vec::new();
    let mut failed = false;
    for s in &a.sections {
        eprintln!("gpu_check: {s} …");
        let start = now_ms();
        let t0 = Instant::now();
        let r = match s.as_str() {
            "parity" => parity(&a, &dev),
            "pi05_latency" => pi05_latency(&a, &dev),
            "embed" => embed(&a, &dev),
            "value_train_step" => value_train_step(&a, &dev),
            "pi05_finetune_step" => pi05_finetune_step(&a, &dev),
            _ => unreachable!("sections are checked in args()"),
        };
        let secs = t0.elapsed().as_secs_f64();
        let v = match r {
            Ok(v) => v,
            Err(e) => {
                failed = true;
                eprintln!("gpu_check: {s} failed: {e}");
                json!({"error": e.to_string()})
            }
        };
        eprintln!("gpu_check: {s} done in {secs:.1} s");
        phases.push(
            json!({"section": s, "start_unix_ms": start, "end_unix_ms": now_ms(), "seconds": secs}),
        );
        report.insert(s.clone(), v);
        report.insert("phases".into(), json!(phases));
        write(&a.out, &json!(report));
    }
    eprintln!("gpu_check: wrote {}", a.out.display());
    if failed {
        std::process::exit(1);
    }
}
