//! Benchmark rollouts through any openpi-protocol policy server
//! (`distal serve`, openpi's own, …): a [`ChunkSource`] that sends each
//! environment's observation with LIBERO's keys and reads back `actions`.
//!
//! Keys sent: `observation/image` (scene camera, `(S, S, 3)` uint8),
//! `observation/wrist_image` (left wrist), `observation/wrist_image_right`
//! (right wrist, when rendered), `observation/state` (float32, with the
//! scene layout appended in privileged mode) and `prompt`; optionally
//! `distal/cfg_weight` and `distal/advantage`.

use std::time::Instant;

use anyhow::{Context, Result};
use distal_serve::Client;
use distal_serve::codec::{Map, NdArray, Value};
use distal_sim::Image;

use super::rollout::{ChunkRequest, ChunkSource};

/// Rollouts' chunks from a policy server, over several connections at once.
pub struct RemotePolicy {
    clients: Vec<Client>,
    /// Per-request CFG weight override (None: the server's).
    pub cfg_weight: Option<f64>,
    /// Per-request advantage label override (`positive`, `negative`,
    /// `none`; None: the server's).
    pub label: Option<String>,
    /// Round-trip times of every request, milliseconds.
    pub latencies_ms: Vec<f64>,
}

impl RemotePolicy {
    /// Opens `connections` connections to `url`.
    pub fn connect(url: &str, api_key: Option<&str>, connections: usize) -> Result<Self> {
        let clients = (0..connections.max(1))
            .map(|_| Client::connect(url, api_key))
            .collect::<Result<Vec<_>, _>>()
            .with_context(|| format!("connecting to {url}"))?;
        Ok(Self {
            clients,
            cfg_weight: None,
            label: None,
            latencies_ms: Vec::new(),
        })
    }

    /// The first connection's server metadata.
    pub fn metadata(&self) -> &Map {
        self.clients[0].metadata()
    }

    fn request(&self, r: &ChunkRequest<'_>) -> Result<Map> {
        let mut m = Map::new();
        m.insert("observation/image", image(&r.obs.scene)?);
        let names = ["observation/wrist_image", "observation/wrist_image_right"];
        for (name, w) in names.iter().zip(&r.obs.wrists) {
            m.insert(*name, image(w)?);
        }
        let mut state = r.obs.state.to_vec();
        if let Some(l) = r.layout {
            state.extend_from_slice(&l);
        }
        m.insert(
            "observation/state",
            Value::Array(NdArray::from_f32(vec![state.len()], &state)?),
        );
        m.insert("prompt", Value::Str(r.instruction.to_string()));
        if let Some(w) = self.cfg_weight {
            m.insert("distal/cfg_weight", Value::Float(w));
        }
        if let Some(l) = &self.label {
            m.insert("distal/advantage", Value::Str(l.clone()));
        }
        Ok(m)
    }
}

fn image(img: &Image) -> Result<Value> {
    Ok(Value::Array(NdArray::from_u8(
        vec![img.height as usize, img.width as usize, 3],
        img.rgb.clone(),
    )?))
}

/// The reply's `actions` as rows.
pub fn chunk_of(reply: &Map) -> Result<Vec<Vec<f32>>> {
    let a = reply
        .get("actions")
        .and_then(Value::as_array)
        .context("the reply has no `actions` array")?;
    let (h, d) = match a.shape() {
        [h, d] => (*h, *d),
        [d] => (1, *d),
        s => anyhow::bail!("actions of shape {s:?}: expected (H, D)"),
    };
    let v = a.to_f32()?;
    Ok((0..h).map(|i| v[i * d..(i + 1) * d].to_vec()).collect())
}

/// A request's index and its chunk with the round trip (ms), or the error.
type Answer = (usize, Result<(Vec<Vec<f32>>, f64)>);

impl ChunkSource for RemotePolicy {
    fn chunks(&mut self, reqs: &mut [ChunkRequest<'_>]) -> Result<Vec<Vec<Vec<f32>>>> {
        let maps = reqs
            .iter()
            .map(|r| self.request(r))
            .collect::<Result<Vec<_>>>()?;
        let n = self.clients.len();
        // Connection k sends requests k, k + n, …; all connections at once.
        let results: Vec<Vec<Answer>> = std::thread::scope(|s| {
            let handles: Vec<_> = self
                .clients
                .iter_mut()
                .enumerate()
                .map(|(k, c)| {
                    let maps = &maps;
                    s.spawn(move || {
                        (k..maps.len())
                            .step_by(n)
                            .map(|i| {
                                let t = Instant::now();
                                let r = c
                                    .infer(&maps[i])
                                    .map_err(anyhow::Error::from)
                                    .and_then(|reply| chunk_of(&reply))
                                    .map(|ch| (ch, t.elapsed().as_secs_f64() * 1e3));
                                (i, r)
                            })
                            .collect()
                    })
                })
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().unwrap_or_default())
                .collect()
        });
        let mut out: Vec<Option<Vec<Vec<f32>>>> = vec![None; reqs.len()];
        for (i, r) in results.into_iter().flatten() {
            let (chunk, ms) = r?;
            self.latencies_ms.push(ms);
            out[i] = Some(chunk);
        }
        out.into_iter()
            .map(|c| c.context("a connection thread failed"))
            .collect()
    }
}
