//! Load test: many concurrent clients against an in-process server with the
//! constant policy, or against any openpi-protocol server at a URL; prints
//! errors, round-trip p50/p99 and throughput.
//!
//! ```text
//! cargo run -p distal-serve --release --example load -- \
//!     [ws://HOST:PORT] [CLIENTS] [REQUESTS] [libero|small] [COST_MS] [COST_PER_ITEM_MS]
//! ```
//! Defaults: an in-process server, 64 clients × 1000 requests of
//! LIBERO-shaped observations (two 224×224×3 uint8 images, 8 float32
//! state, a prompt) and a policy of no cost (with a cost, the constant
//! policy sleeps that long per call plus the per-item cost per batched item
//! beyond the first). With a URL first, the clients drive that server
//! instead and the costs are the server's own. Exits non-zero if any
//! request failed.

use std::time::Instant;

use distal_serve::codec::{Map, NdArray, Value, encode_map};
use distal_serve::policy::ConstantPolicy;
use distal_serve::{Client, ServeConfig, spawn};

fn obs(libero: bool) -> Map {
    let side = if libero { 224 } else { 8 };
    let mut m = Map::new();
    for k in ["observation/image", "observation/wrist_image"] {
        let img = NdArray::from_u8(vec![side, side, 3], vec![100; side * side * 3]).unwrap();
        m.insert(k, Value::Array(img));
    }
    let state = NdArray::from_f32(vec![8], &[0.25; 8]).unwrap();
    m.insert("observation/state", Value::Array(state));
    m.insert("prompt", Value::Str("pick up the black bowl".into()));
    m
}

fn main() {
    let mut args: Vec<String> = std::env::args().skip(1).collect();
    let external = match args.first() {
        Some(a) if a.starts_with("ws://") => Some(args.remove(0)),
        _ => None,
    };
    let clients: usize = args.first().map_or(64, |s| s.parse().expect("CLIENTS"));
    let requests: usize = args.get(1).map_or(1000, |s| s.parse().expect("REQUESTS"));
    let libero = args.get(2).is_none_or(|s| s == "libero");
    let cfg = ServeConfig {
        port: 0,
        max_batch: 64,
        ..ServeConfig::default()
    };
    let ms = |i: usize| {
        args.get(i)
            .map_or(0.0, |s| s.parse::<f64>().expect("COST_MS"))
    };
    let mut policy = ConstantPolicy::new(10, 7);
    policy.cost = std::time::Duration::from_secs_f64(ms(3) / 1e3);
    policy.cost_per_item = std::time::Duration::from_secs_f64(ms(4) / 1e3);
    let server = match external {
        Some(_) => None,
        None => Some(spawn(cfg, Box::new(policy), 2).expect("server")),
    };
    let url = external.unwrap_or_else(|| server.as_ref().expect("spawned").url());
    let bytes = encode_map(&obs(libero));
    println!(
        "{clients} clients × {requests} requests, {} bytes each, against {url}",
        bytes.len()
    );
    let t0 = Instant::now();
    let results: Vec<(Vec<f64>, usize)> = std::thread::scope(|s| {
        let hs: Vec<_> = (0..clients)
            .map(|_| {
                let (url, bytes) = (&url, &bytes);
                s.spawn(move || {
                    let mut lat = Vec::with_capacity(requests);
                    let mut errors = 0;
                    let mut c = match Client::connect(url, None) {
                        Ok(c) => c,
                        Err(e) => {
                            eprintln!("connect: {e}");
                            return (lat, requests);
                        }
                    };
                    for _ in 0..requests {
                        let t = Instant::now();
                        match c.infer_raw(bytes) {
                            Ok(r) if r.get("actions").is_some() => {
                                lat.push(t.elapsed().as_secs_f64() * 1e3)
                            }
                            Ok(_) => errors += 1,
                            Err(e) => {
                                eprintln!("request: {e}");
                                errors += 1;
                            }
                        }
                    }
                    c.close();
                    (lat, errors)
                })
            })
            .collect();
        hs.into_iter()
            .map(|h| h.join().expect("client thread"))
            .collect()
    });
    let wall = t0.elapsed().as_secs_f64();
    let errors: usize = results.iter().map(|r| r.1).sum();
    let mut lat: Vec<f64> = results.into_iter().flat_map(|r| r.0).collect();
    lat.sort_by(f64::total_cmp);
    let q = |p: f64| lat[((lat.len() - 1) as f64 * p).round() as usize];
    println!(
        "requests {} errors {errors} wall {wall:.1} s throughput {:.0} req/s p50 {:.2} ms p99 {:.2} ms",
        lat.len(),
        lat.len() as f64 / wall,
        q(0.5),
        q(0.99)
    );
    if let Some(server) = server {
        server.stop().expect("clean shutdown");
    }
    if errors > 0 {
        std::process::exit(1);
    }
}
