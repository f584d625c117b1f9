//! The server end to end through the Rust client and raw websockets:
//! protocol, bad input (each answered by a text frame and close 1011 while
//! another client keeps being served), disconnects, batching, overrides,
//! the API key, `/healthz`, graceful shutdown, and a real flow policy on
//! LIBERO-shaped observations.

use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

use candle_nn::VarMap;
use distal_nn::mini_pi05::{MiniPi05, PolicyConfig};
use distal_nn::tokenizer::{AdvantageLabel, WordTokenizer};
use distal_serve::codec::{self, Dtype, Map, NdArray, Value};
use distal_serve::mapping::{InputSpec, PolicyInput};
use distal_serve::policy::{Chunk, ConstantPolicy, FlowServePolicy, ServePolicy};
use distal_serve::{Client, ClientError, ServeConfig, spawn};
use tungstenite::Message;
use tungstenite::protocol::frame::coding::CloseCode;

fn cfg() -> ServeConfig {
    ServeConfig {
        port: 0,
        ..ServeConfig::default()
    }
}

/// Reads cameras 2 × 8 px, state 3; returns one row: the state, the CFG
/// weight, the label (0 none, 1 positive, 2 negative) and the first pixel.
struct Echo;

impl ServePolicy for Echo {
    fn input_spec(&self) -> Option<InputSpec> {
        Some(InputSpec {
            cameras: 2,
            image_size: 8,
            padding: distal_nn::image::Padding::Openpi,
            state_dim: 3,
        })
    }

    fn action_shape(&self) -> (usize, usize) {
        (1, 6)
    }

    fn infer(&mut self, batch: &[PolicyInput]) -> Result<Vec<Chunk>, String> {
        Ok(batch
            .iter()
            .map(|p| {
                let label = match p.cond.label {
                    None => 0.0,
                    Some(AdvantageLabel::Positive) => 1.0,
                    Some(AdvantageLabel::Negative) => 2.0,
                };
                let mut v = p.state.clone();
                v.extend([p.cond.cfg_weight as f32, label, p.images[0]]);
                Chunk {
                    horizon: 1,
                    dim: 6,
                    values: v,
                }
            })
            .collect())
    }
}

fn image(size: usize, value: u8) -> Value {
    Value::Array(NdArray::from_u8(vec![size, size, 3], vec![value; size * size * 3]).unwrap())
}

fn echo_obs() -> Map {
    let mut m = Map::new();
    m.insert("observation/image", image(8, 255));
    m.insert("observation/wrist_image", image(8, 0));
    m.insert(
        "observation/state",
        Value::Array(NdArray::from_f32(vec![3], &[1.0, 2.0, 3.0]).unwrap()),
    );
    m.insert("prompt", Value::Str("push the block".into()));
    m
}

fn libero_obs() -> Map {
    let mut m = Map::new();
    m.insert("observation/image", image(224, 128));
    m.insert("observation/wrist_image", image(224, 64));
    m.insert(
        "observation/state",
        Value::Array(NdArray::from_f32(vec![8], &[0.1; 8]).unwrap()),
    );
    m.insert("prompt", Value::Str("pick up the block".into()));
    m
}

fn actions(reply: &Map) -> Vec<f32> {
    reply
        .get("actions")
        .and_then(Value::as_array)
        .unwrap()
        .to_f32()
        .unwrap()
}

#[test]
fn metadata_reply_keys_and_timing() {
    let mut c = cfg();
    c.metadata
        .insert("policy".into(), toml::Value::String("zeros".into()));
    c.metadata
        .insert("action_horizon".into(), toml::Value::Integer(10));
    let h = spawn(
        c,
        Box::new(ConstantPolicy::parse("constant:10,7").unwrap()),
        2,
    )
    .unwrap();
    let mut client = Client::connect(&h.url(), None).unwrap();
    assert_eq!(
        client.metadata().get("policy"),
        Some(&Value::Str("zeros".into()))
    );
    assert_eq!(
        client.metadata().get("action_horizon"),
        Some(&Value::Int(10))
    );
    let r = client.infer(&libero_obs()).unwrap();
    let a = r.get("actions").and_then(Value::as_array).unwrap();
    assert_eq!(a.shape(), &[10, 7]);
    assert_eq!(a.dtype(), Dtype::F32);
    assert!(a.to_f32().unwrap().iter().all(|&v| v == 0.0));
    let st = r.get("server_timing").and_then(Value::as_map).unwrap();
    assert!(st.get("infer_ms").and_then(Value::as_f64).unwrap() >= 0.0);
    assert!(
        st.get("prev_total_ms").is_none(),
        "openpi omits it at first"
    );
    let pt = r.get("policy_timing").and_then(Value::as_map).unwrap();
    assert_eq!(pt.get("batch_size"), Some(&Value::Int(1)));
    let r = client.infer(&libero_obs()).unwrap();
    let st = r.get("server_timing").and_then(Value::as_map).unwrap();
    assert!(st.get("prev_total_ms").and_then(Value::as_f64).unwrap() > 0.0);
    // The constant policy accepts any map, as openpi's servers do.
    assert_eq!(client.infer(&Map::new()).unwrap().len(), 3);
    client.close();
}

#[test]
fn healthz_answers_200_ok() {
    let h = spawn(cfg(), Box::new(ConstantPolicy::new(1, 1)), 1).unwrap();
    let mut s = TcpStream::connect(h.addr()).unwrap();
    s.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        .unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).unwrap();
    assert!(out.starts_with("HTTP/1.1 200 OK\r\n"), "{out}");
    assert!(out.ends_with("\r\n\r\nOK\n"), "{out}");
    // The websocket still works after a health check.
    Client::connect(&h.url(), None).unwrap();
}

#[test]
fn api_key_is_checked() {
    let c = ServeConfig {
        api_key: Some("s3cret".into()),
        ..cfg()
    };
    let h = spawn(c, Box::new(ConstantPolicy::new(2, 2)), 1).unwrap();
    for bad in [None, Some("wrong"), Some("s3cre")] {
        match Client::connect(&h.url(), bad) {
            Err(ClientError::Ws(e)) => match *e {
                tungstenite::Error::Http(r) => assert_eq!(r.status(), 401),
                e => panic!("{bad:?}: {e}"),
            },
            Err(e) => panic!("{bad:?}: {e}"),
            Ok(_) => panic!("{bad:?} was let in"),
        }
    }
    let mut ok = Client::connect(&h.url(), Some("s3cret")).unwrap();
    assert_eq!(actions(&ok.infer(&Map::new()).unwrap()), vec![0.0; 4]);
}

/// Sends `payload` on a fresh raw connection and returns the text frame and
/// the close frame that follow.
fn raw_error(url: &str, payload: Message) -> (String, CloseCode, String) {
    let (mut ws, _) = tungstenite::connect(url).unwrap();
    let meta = ws.read().unwrap();
    assert!(meta.is_binary());
    // An oversized send may fail half way once the server closes.
    let _ = ws.send(payload);
    let text = match ws.read() {
        Ok(Message::Text(t)) => t.to_string(),
        other => panic!("expected a text frame, got {other:?}"),
    };
    loop {
        match ws.read() {
            Ok(Message::Close(Some(f))) => return (text, f.code, f.reason.to_string()),
            Ok(_) => {}
            Err(e) => panic!("expected a close frame, got {e}"),
        }
    }
}

#[test]
fn bad_input_is_answered_with_1011_and_isolated() {
    let c = ServeConfig {
        max_message_bytes: 64 * 1024,
        ..cfg()
    };
    let h = spawn(c, Box::new(Echo), 2).unwrap();
    let mut bystander = Client::connect(&h.url(), None).unwrap();
    let with = |f: &dyn Fn(&mut Map)| {
        let mut m = echo_obs();
        f(&mut m);
        codec::encode_map(&m)
    };
    let cases: Vec<(&str, Message)> = vec![
        ("malformed msgpack", Message::binary(vec![0x92u8, 0x01])),
        (
            "must be a map, got list",
            Message::binary(codec::encode(&Value::List(vec![]))),
        ),
        (
            "missing key \"observation/state\"",
            Message::binary(with(&|m| {
                m.remove("observation/state");
            })),
        ),
        (
            "state must be numeric, got bool",
            Message::binary(with(&|m| {
                m.insert(
                    "observation/state",
                    Value::Array(NdArray::new(Dtype::Bool, vec![3], vec![1; 3]).unwrap()),
                )
            })),
        ),
        (
            "image dtype <i4",
            Message::binary(with(&|m| {
                m.insert(
                    "observation/image",
                    Value::Array(NdArray::new(Dtype::I32, vec![8, 8, 3], vec![0; 768]).unwrap()),
                )
            })),
        ),
        (
            "image shape [8, 8]",
            Message::binary(with(&|m| {
                m.insert(
                    "observation/image",
                    Value::Array(NdArray::from_u8(vec![8, 8], vec![0; 64]).unwrap()),
                )
            })),
        ),
        (
            "has 2 values, the policy takes 3",
            Message::binary(with(&|m| {
                m.insert(
                    "observation/state",
                    Value::Array(NdArray::from_f32(vec![2], &[0.0; 2]).unwrap()),
                )
            })),
        ),
        ("message too large", Message::binary(vec![0u8; 200 * 1024])),
        ("text frames are not observations", Message::text("{}")),
    ];
    for (want, payload) in cases {
        let (text, code, reason) = raw_error(&h.url(), payload);
        assert!(text.contains(want), "{want:?} not in {text:?}");
        assert_eq!(code, CloseCode::Error, "{want}");
        assert_eq!(
            reason,
            "Internal server error. Traceback included in previous frame."
        );
        let r = bystander.infer(&echo_obs()).unwrap();
        assert_eq!(actions(&r)[..3], [1.0, 2.0, 3.0], "after {want}");
    }
    // The client turns the text frame into an error, as openpi's does.
    let mut c = Client::connect(&h.url(), None).unwrap();
    match c.infer(&Map::new()) {
        Err(ClientError::Server(t)) => assert!(t.contains("missing key"), "{t}"),
        other => panic!("{other:?}"),
    }
}

#[test]
fn a_client_leaving_mid_request_does_not_disturb_others() {
    let mut p = ConstantPolicy::new(2, 2);
    p.cost = Duration::from_millis(300);
    let h = spawn(cfg(), Box::new(p), 2).unwrap();
    for _ in 0..3 {
        let (mut ws, _) = tungstenite::connect(h.url()).unwrap();
        ws.read().unwrap();
        ws.send(Message::binary(codec::encode_map(&Map::new())))
            .unwrap();
        drop(ws); // gone before the reply
    }
    let mut b = Client::connect(&h.url(), None).unwrap();
    let t = Instant::now();
    assert_eq!(actions(&b.infer(&Map::new()).unwrap()), vec![0.0; 4]);
    // Abandoned requests are skipped or batched, not served one by one.
    assert!(
        t.elapsed() < Duration::from_millis(1000),
        "{:?}",
        t.elapsed()
    );
    assert_eq!(actions(&b.infer(&Map::new()).unwrap()), vec![0.0; 4]);
}

#[test]
fn concurrent_requests_are_batched() {
    let mut p = ConstantPolicy::new(4, 7);
    p.cost = Duration::from_millis(20);
    p.cost_per_item = Duration::from_millis(1);
    let c = ServeConfig {
        max_batch: 8,
        max_wait_ms: 5.0,
        ..cfg()
    };
    let h = spawn(c, Box::new(p), 2).unwrap();
    let url = h.url();
    let t = Instant::now();
    let sizes: Vec<i64> = std::thread::scope(|s| {
        let hs: Vec<_> = (0..8)
            .map(|_| {
                s.spawn(|| {
                    let mut c = Client::connect(&url, None).unwrap();
                    (0..5)
                        .map(|_| {
                            let r = c.infer(&Map::new()).unwrap();
                            match r
                                .get("policy_timing")
                                .and_then(Value::as_map)
                                .and_then(|m| m.get("batch_size"))
                            {
                                Some(Value::Int(n)) => *n,
                                other => panic!("{other:?}"),
                            }
                        })
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        hs.into_iter().flat_map(|h| h.join().unwrap()).collect()
    });
    let el = t.elapsed();
    // 40 requests one by one would take 800 ms of policy time.
    assert!(el < Duration::from_millis(500), "{el:?}");
    assert!(sizes.iter().any(|&n| n > 1), "{sizes:?}");
    assert!(sizes.iter().all(|&n| (1..=8).contains(&n)), "{sizes:?}");
}

#[test]
fn conditioning_is_per_server_and_overridable_per_request() {
    let c = ServeConfig {
        cfg_weight: 2.0,
        label: "positive".into(),
        ..cfg()
    };
    let h = spawn(c, Box::new(Echo), 1).unwrap();
    let mut cl = Client::connect(&h.url(), None).unwrap();
    let a = actions(&cl.infer(&echo_obs()).unwrap());
    assert_eq!(a, vec![1.0, 2.0, 3.0, 2.0, 1.0, 1.0]);
    let mut o = echo_obs();
    o.insert("distal/cfg_weight", Value::Float(0.5));
    o.insert("distal/advantage", Value::Str("negative".into()));
    let a = actions(&cl.infer(&o).unwrap());
    assert_eq!(a[3..5], [0.5, 2.0]);
    // A bad override is an error like any other.
    o.insert("distal/advantage", Value::Str("great".into()));
    match cl.infer(&o) {
        Err(ClientError::Server(t)) => assert!(t.contains("expected positive"), "{t}"),
        other => panic!("{other:?}"),
    }
}

#[test]
fn graceful_shutdown_closes_with_1001() {
    let h = spawn(cfg(), Box::new(ConstantPolicy::new(1, 1)), 1).unwrap();
    let (mut ws, _) = tungstenite::connect(h.url()).unwrap();
    ws.read().unwrap();
    let stopper = std::thread::spawn(move || h.stop());
    loop {
        match ws.read() {
            Ok(Message::Close(Some(f))) => {
                assert_eq!(f.code, CloseCode::Away);
                break;
            }
            Ok(_) => {}
            Err(e) => panic!("{e}"),
        }
    }
    // Completing the close lets the server finish at once.
    let _ = ws.read();
    stopper.join().unwrap().unwrap();
}

#[test]
fn a_flow_policy_serves_libero_observations() {
    let mut pc = PolicyConfig {
        cameras: 2,
        action_horizon: 10,
        ..PolicyConfig::default()
    };
    pc.vision.image_size = 32;
    let vm = VarMap::new();
    let policy = MiniPi05::new(&vm, &pc, 3, &candle_core::Device::Cpu).unwrap();
    let tok = WordTokenizer::build(["pick up the block"], pc.max_prompt_len);
    let spec = InputSpec {
        cameras: 2,
        image_size: 32,
        padding: distal_nn::image::Padding::Openpi,
        state_dim: 8,
    };
    let mut c = cfg();
    c.mapping.action_dim = Some(7);
    c.label = "positive".into();
    c.cfg_weight = 1.5;
    let h = spawn(
        c,
        Box::new(FlowServePolicy::new(policy, tok, spec, 4, 0)),
        2,
    )
    .unwrap();
    let mut cl = Client::connect(&h.url(), None).unwrap();
    let r = cl.infer(&libero_obs()).unwrap();
    let a = r.get("actions").and_then(Value::as_array).unwrap();
    assert_eq!(a.shape(), &[10, 7]);
    let v = a.to_f32().unwrap();
    assert!(v.iter().all(|x| x.is_finite()));
    assert!(v.iter().any(|&x| x != 0.0));
    // No label, w = 1: the plain conditional sample, also fine.
    let mut o = libero_obs();
    o.insert("distal/advantage", Value::Str("none".into()));
    o.insert("distal/cfg_weight", Value::Int(1));
    assert_eq!(actions(&cl.infer(&o).unwrap()).len(), 70);
    // The policy's own checks surface as errors: a missing wrist camera.
    o.remove("observation/wrist_image");
    assert!(matches!(cl.infer(&o), Err(ClientError::Server(_))));
}

#[test]
fn pings_are_answered_while_inference_runs() {
    let mut p = ConstantPolicy::new(1, 1);
    p.cost = Duration::from_millis(400);
    let h = spawn(cfg(), Box::new(p), 2).unwrap();
    let (mut ws, _) = tungstenite::connect(h.url()).unwrap();
    ws.read().unwrap();
    let t = Instant::now();
    ws.send(Message::binary(codec::encode_map(&Map::new())))
        .unwrap();
    ws.send(Message::Ping(vec![7u8].into())).unwrap();
    // The pong comes first, long before the 400 ms inference ends.
    match ws.read().unwrap() {
        Message::Pong(p) => assert_eq!(&p[..], &[7]),
        other => panic!("expected the pong first, got {other:?}"),
    }
    assert!(
        t.elapsed() < Duration::from_millis(300),
        "{:?}",
        t.elapsed()
    );
    assert!(ws.read().unwrap().is_binary());
    assert!(t.elapsed() >= Duration::from_millis(400));
}
