//! The openpi-protocol websocket server with dynamic batching.
//!
//! * On connect the server sends the metadata map (`{}` unless configured).
//! * Each binary frame is a msgpack-numpy observation map; the reply is a
//!   map with `actions` (float32 `(H, D)`), `server_timing {infer_ms,
//!   prev_total_ms}` (`prev_total_ms` from the second reply on, as openpi)
//!   and `policy_timing {infer_ms, batch_size, queue_ms}`.
//! * Any error (malformed msgpack, a missing key, a wrong dtype or shape, an
//!   oversized frame, a policy failure) is sent as one **text** frame with
//!   the message, then the connection is closed with code 1011, exactly as
//!   openpi's server does. Other connections are not affected.
//! * A well-formed observation whose values no policy should act on (a NaN
//!   or infinite float, a float image outside its range, a state far
//!   outside its statistics' band) and a policy output that is not finite
//!   are answered with the same kind of text frame naming the key, but the
//!   connection stays open for the next request.
//! * `GET /healthz` answers `200 OK\n`; with an API key, the websocket
//!   upgrade needs `Authorization: Api-Key <key>` (else 401).
//! * Inference runs on one dedicated thread that owns the policy. Requests
//!   that arrive while it is busy, or within `max_wait_ms` of the first one
//!   of a batch, are batched into one policy call (up to `max_batch`; the
//!   wait ends early once every open connection has a request queued).

use std::collections::VecDeque;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc;
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use serde::{Deserialize, Serialize};
use thiserror::Error;
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{oneshot, watch};
use tokio_tungstenite::WebSocketStream;
use tokio_tungstenite::tungstenite::handshake::server::{ErrorResponse, Request, Response};
use tokio_tungstenite::tungstenite::protocol::WebSocketConfig;
use tokio_tungstenite::tungstenite::protocol::frame::CloseFrame;
use tokio_tungstenite::tungstenite::protocol::frame::coding::CloseCode;
use tokio_tungstenite::tungstenite::{Error as WsError, Message};
use tracing::{debug, info, warn};

use crate::codec::{self, Bytes, Limits, Map, Value};
use crate::mapping::{Conditioning, MapError, Mapping, MappingConfig, PolicyInput, parse_label};
use crate::policy::{Chunk, ServePolicy};

/// The close reason openpi's server sends after an error frame.
pub const ERROR_CLOSE_REASON: &str = "Internal server error. Traceback included in previous frame.";

/// Server configuration (the serve TOML file; every field has a default).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServeConfig {
    /// Address to bind (`0.0.0.0` exposes the server to the network).
    pub host: String,
    /// Port (0: any free port).
    pub port: u16,
    /// API key clients must send as `Authorization: Api-Key <key>`.
    pub api_key: Option<String>,
    /// Largest websocket message accepted, bytes.
    pub max_message_bytes: usize,
    /// Largest single array accepted, bytes.
    pub max_array_bytes: usize,
    /// Most requests in one policy call.
    pub max_batch: usize,
    /// How long the first request of a batch waits for more, milliseconds.
    pub max_wait_ms: f64,
    /// Classifier-free guidance weight of every request (overridable per
    /// request through `mapping.cfg_weight_key`).
    pub cfg_weight: f64,
    /// Advantage label appended to every prompt: `positive`, `negative` or
    /// `none` (overridable through `mapping.label_key`).
    pub label: String,
    /// Euler steps per chunk (flow policies).
    pub euler_steps: usize,
    /// Seed of the sampling noise (flow policies).
    pub seed: u64,
    /// Seconds open connections get to finish on shutdown.
    pub shutdown_grace_s: f64,
    /// The observation mapping.
    pub mapping: MappingConfig,
    /// The map sent to each client on connect.
    pub metadata: toml::Table,
}

impl Default for ServeConfig {
    fn default() -> Self {
        Self {
            host: "127.0.0.1".into(),
            port: 8000,
            api_key: None,
            max_message_bytes: 64 << 20,
            max_array_bytes: 32 << 20,
            max_batch: 16,
            max_wait_ms: 2.0,
            cfg_weight: 1.0,
            label: "none".into(),
            euler_steps: 10,
            seed: 0,
            shutdown_grace_s: 5.0,
            mapping: MappingConfig::default(),
            metadata: toml::Table::new(),
        }
    }
}

impl ServeConfig {
    /// Reads a TOML file.
    pub fn from_toml(text: &str) -> Result<Self, ServeError> {
        toml::from_str(text).map_err(|e| ServeError::Config(e.to_string()))
    }

    fn conditioning(&self) -> Result<Conditioning, ServeError> {
        if !self.cfg_weight.is_finite() {
            return Err(ServeError::Config("cfg_weight must be finite".into()));
        }
        Ok(Conditioning {
            cfg_weight: self.cfg_weight,
            label: parse_label(&self.label).map_err(ServeError::Config)?,
        })
    }
}

/// Why the server could not start.
#[derive(Debug, Error)]
pub enum ServeError {
    /// A bad configuration.
    #[error("serve config: {0}")]
    Config(String),
    /// Binding or running the listener.
    #[error("{0}")]
    Io(#[from] std::io::Error),
}

fn toml_to_value(v: &toml::Value) -> Value {
    match v {
        toml::Value::String(s) => Value::Str(s.clone()),
        toml::Value::Integer(i) => Value::Int(*i),
        toml::Value::Float(f) => Value::Float(*f),
        toml::Value::Boolean(b) => Value::Bool(*b),
        toml::Value::Datetime(d) => Value::Str(d.to_string()),
        toml::Value::Array(a) => Value::List(a.iter().map(toml_to_value).collect()),
        toml::Value::Table(t) => {
            let mut m = Map::new();
            for (k, v) in t {
                m.insert(k.clone(), toml_to_value(v));
            }
            Value::Map(m)
        }
    }
}

/// What the inference thread returns for one request.
struct Reply {
    chunk: Chunk,
    infer_ms: f64,
    queue_ms: f64,
    batch: usize,
}

struct Job {
    input: PolicyInput,
    waiter: Waiter,
}

/// Who gets a job's reply (kept apart from the input, which moves into
/// the policy call).
struct Waiter {
    enqueued: Instant,
    tx: oneshot::Sender<Result<Reply, String>>,
}

struct Shared {
    mapping: Mapping,
    limits: Limits,
    metadata: Vec<u8>,
    api_key: Option<String>,
    ws_config: WebSocketConfig,
    jobs: mpsc::Sender<Job>,
    open: Arc<AtomicUsize>,
}

/// A bound server, ready to [`Server::run`].
pub struct Server {
    listener: TcpListener,
    shared: Arc<Shared>,
    grace: Duration,
    worker: std::thread::JoinHandle<()>,
}

fn batch_loop(
    mut policy: Box<dyn ServePolicy>,
    rx: mpsc::Receiver<Job>,
    max_batch: usize,
    max_wait: Duration,
    open: Arc<AtomicUsize>,
) {
    while let Ok(first) = rx.recv() {
        let deadline = Instant::now() + max_wait;
        let mut jobs = vec![first];
        while jobs.len() < max_batch {
            match rx.try_recv() {
                Ok(j) => jobs.push(j),
                Err(mpsc::TryRecvError::Disconnected) => break,
                Err(mpsc::TryRecvError::Empty) => {
                    // Waiting is only worth it while other connections may
                    // still send.
                    let target = max_batch.min(open.load(Ordering::Relaxed).max(1));
                    let now = Instant::now();
                    if jobs.len() >= target || now >= deadline {
                        break;
                    }
                    match rx.recv_timeout(deadline - now) {
                        Ok(j) => jobs.push(j),
                        Err(_) => break,
                    }
                }
            }
        }
        // A client that went away mid-request needs no answer.
        jobs.retain(|j| !j.waiter.tx.is_closed());
        if jobs.is_empty() {
            continue;
        }
        let (inputs, waiters): (Vec<PolicyInput>, Vec<Waiter>) =
            jobs.into_iter().map(|j| (j.input, j.waiter)).unzip();
        let start = Instant::now();
        let result =
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| policy.infer(&inputs)))
                .unwrap_or_else(|_| Err("the policy panicked".into()));
        let infer_ms = start.elapsed().as_secs_f64() * 1e3;
        let n = waiters.len();
        debug!(batch = n, infer_ms, "policy call");
        match result {
            Ok(chunks) if chunks.len() == n => {
                for (j, chunk) in waiters.into_iter().zip(chunks) {
                    let queue_ms = start.duration_since(j.enqueued).as_secs_f64() * 1e3;
                    let _ = j.tx.send(Ok(Reply {
                        chunk,
                        infer_ms,
                        queue_ms,
                        batch: n,
                    }));
                }
            }
            Ok(chunks) => {
                let e = format!("the policy returned {} chunks for {n} inputs", chunks.len());
                for j in waiters {
                    let _ = j.tx.send(Err(e.clone()));
                }
            }
            Err(e) => {
                for j in waiters {
                    let _ = j.tx.send(Err(e.clone()));
                }
            }
        }
    }
}

impl Server {
    /// Validates the configuration against the policy, binds the listener
    /// and starts the inference thread.
    pub async fn bind(cfg: ServeConfig, policy: Box<dyn ServePolicy>) -> Result<Self, ServeError> {
        if cfg.max_batch == 0 {
            return Err(ServeError::Config("max_batch must be at least 1".into()));
        }
        if !(cfg.max_wait_ms.is_finite() && cfg.max_wait_ms >= 0.0) {
            return Err(ServeError::Config("max_wait_ms must be ≥ 0".into()));
        }
        if cfg.max_message_bytes < 1024 {
            return Err(ServeError::Config(
                "max_message_bytes must be at least 1024".into(),
            ));
        }
        if cfg.api_key.as_deref() == Some("") {
            return Err(ServeError::Config("the API key is empty".into()));
        }
        let mapping = Mapping::new(
            cfg.mapping.clone(),
            policy.input_spec(),
            cfg.conditioning()?,
        )
        .map_err(ServeError::Config)?
        .with_policy_state_range(policy.state_range());
        let mut meta = Map::new();
        for (k, v) in &cfg.metadata {
            meta.insert(k.clone(), toml_to_value(v));
        }
        let listener = TcpListener::bind((cfg.host.as_str(), cfg.port)).await?;
        let (jobs, rx) = mpsc::channel();
        let open = Arc::new(AtomicUsize::new(0));
        let worker = {
            let open = open.clone();
            let (max_batch, wait) = (
                cfg.max_batch,
                Duration::from_secs_f64(cfg.max_wait_ms / 1e3),
            );
            std::thread::Builder::new()
                .name("distal-serve-infer".into())
                .spawn(move || batch_loop(policy, rx, max_batch, wait, open))?
        };
        let shared = Arc::new(Shared {
            mapping,
            limits: Limits {
                max_depth: 32,
                max_array_bytes: cfg.max_array_bytes,
            },
            metadata: codec::encode(&Value::Map(meta)),
            api_key: cfg.api_key.clone(),
            ws_config: WebSocketConfig::default()
                .max_message_size(Some(cfg.max_message_bytes))
                .max_frame_size(Some(cfg.max_message_bytes)),
            jobs,
            open,
        });
        Ok(Self {
            listener,
            shared,
            grace: Duration::from_secs_f64(cfg.shutdown_grace_s.max(0.0)),
            worker,
        })
    }

    /// The bound address.
    pub fn local_addr(&self) -> std::io::Result<SocketAddr> {
        self.listener.local_addr()
    }

    /// Serves until `shutdown` completes, then stops accepting, lets open
    /// connections finish their request (up to the grace period), closes
    /// them with 1001 and stops the inference thread.
    pub async fn run(
        self,
        shutdown: impl std::future::Future<Output = ()>,
    ) -> Result<(), ServeError> {
        let (stop_tx, stop_rx) = watch::channel(false);
        let mut conns = tokio::task::JoinSet::new();
        tokio::pin!(shutdown);
        info!(addr = %self.local_addr()?, "serving");
        loop {
            tokio::select! {
                _ = &mut shutdown => break,
                acc = self.listener.accept() => match acc {
                    Ok((stream, peer)) => {
                        let shared = self.shared.clone();
                        let stop = stop_rx.clone();
                        conns.spawn(async move {
                            if let Err(e) = connection(stream, peer, shared, stop).await {
                                debug!(%peer, "connection ended: {e}");
                            }
                        });
                    }
                    Err(e) => {
                        warn!("accept failed: {e}");
                        tokio::time::sleep(Duration::from_millis(50)).await;
                    }
                },
                Some(_) = conns.join_next(), if !conns.is_empty() => {}
            }
        }
        info!(open = conns.len(), "shutting down");
        let _ = stop_tx.send(true);
        drop(self.listener);
        let drained = tokio::time::timeout(self.grace, async {
            while conns.join_next().await.is_some() {}
        })
        .await;
        if drained.is_err() {
            warn!("{} connections did not finish in time", conns.len());
            conns.abort_all();
        }
        drop(self.shared);
        let worker = self.worker;
        let _ = tokio::task::spawn_blocking(move || worker.join()).await;
        Ok(())
    }
}

/// Resolves on SIGINT (Ctrl-C) or SIGTERM.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {}
        _ = term => {}
    }
}

/// A server on its own runtime thread (tests, examples, embedding).
pub struct ServerHandle {
    addr: SocketAddr,
    stop: Option<oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<Result<(), ServeError>>>,
}

impl ServerHandle {
    /// The bound address.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// `ws://host:port`.
    pub fn url(&self) -> String {
        format!("ws://{}", self.addr)
    }

    /// Shuts down gracefully and waits.
    pub fn stop(mut self) -> Result<(), ServeError> {
        self.stop_inner()
    }

    fn stop_inner(&mut self) -> Result<(), ServeError> {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        match self.thread.take().map(|t| t.join()) {
            Some(Ok(r)) => r,
            Some(Err(_)) => Err(ServeError::Io(std::io::Error::other(
                "server thread panicked",
            ))),
            None => Ok(()),
        }
    }
}

impl Drop for ServerHandle {
    fn drop(&mut self) {
        let _ = self.stop_inner();
    }
}

/// Starts a server on a new thread with its own `threads`-thread runtime.
pub fn spawn(
    cfg: ServeConfig,
    policy: Box<dyn ServePolicy>,
    threads: usize,
) -> Result<ServerHandle, ServeError> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(threads.max(1))
        .enable_all()
        .build()?;
    let server = rt.block_on(Server::bind(cfg, policy))?;
    let addr = server.local_addr()?;
    let (stop, rx) = oneshot::channel::<()>();
    let thread = std::thread::Builder::new()
        .name("distal-serve".into())
        .spawn(move || {
            rt.block_on(server.run(async {
                let _ = rx.await;
            }))
        })?;
    Ok(ServerHandle {
        addr,
        stop: Some(stop),
        thread: Some(thread),
    })
}

/// A stream that first replays bytes already read (the HTTP head the server
/// peeked at for `/healthz`).
struct Prefixed {
    head: Vec<u8>,
    pos: usize,
    inner: TcpStream,
}

impl AsyncRead for Prefixed {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<std::io::Result<()>> {
        if self.pos < self.head.len() {
            let n = (self.head.len() - self.pos).min(buf.remaining());
            let start = self.pos;
            buf.put_slice(&self.head[start..start + n]);
            self.pos += n;
            return Poll::Ready(Ok(()));
        }
        Pin::new(&mut self.inner).poll_read(cx, buf)
    }
}

impl AsyncWrite for Prefixed {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<std::io::Result<usize>> {
        Pin::new(&mut self.inner).poll_write(cx, buf)
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.inner).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }
}

const MAX_HEAD: usize = 16 * 1024;

/// Reads the HTTP request head (up to the blank line).
async fn read_head(stream: &mut TcpStream) -> std::io::Result<Vec<u8>> {
    let mut head = Vec::with_capacity(1024);
    let mut buf = [0u8; 2048];
    loop {
        let n = stream.read(&mut buf).await?;
        if n == 0 {
            return Err(std::io::Error::new(
                std::io::ErrorKind::UnexpectedEof,
                "closed before the request head",
            ));
        }
        head.extend_from_slice(&buf[..n]);
        if head.windows(4).any(|w| w == b"\r\n\r\n") || head.len() >= MAX_HEAD {
            return Ok(head);
        }
    }
}

fn is_healthz(head: &[u8]) -> bool {
    let line = head.split(|&b| b == b'\r').next().unwrap_or_default();
    let mut parts = line.split(|&b| b == b' ');
    let (method, path) = (parts.next(), parts.next());
    method == Some(b"GET") && path.is_some_and(|p| p == b"/healthz" || p.starts_with(b"/healthz?"))
}

fn key_matches(given: &[u8], want: &[u8]) -> bool {
    // Length leaks, content does not.
    given.len() == want.len() && given.iter().zip(want).fold(0u8, |a, (x, y)| a | (x ^ y)) == 0
}

type Ws = WebSocketStream<Prefixed>;

async fn connection(
    mut stream: TcpStream,
    peer: SocketAddr,
    shared: Arc<Shared>,
    stop: watch::Receiver<bool>,
) -> Result<(), String> {
    let _ = stream.set_nodelay(true);
    let head = tokio::time::timeout(Duration::from_secs(10), read_head(&mut stream))
        .await
        .map_err(|_| "no request head within 10 s".to_string())?
        .map_err(|e| e.to_string())?;
    if is_healthz(&head) {
        let resp = b"HTTP/1.1 200 OK\r\nContent-Type: text/plain; charset=utf-8\r\n\
                     Content-Length: 3\r\nConnection: close\r\n\r\nOK\n";
        stream.write_all(resp).await.map_err(|e| e.to_string())?;
        let _ = stream.shutdown().await;
        return Ok(());
    }
    let key = shared.api_key.clone();
    let auth = move |req: &Request, resp: Response| -> Result<Response, ErrorResponse> {
        let Some(key) = &key else {
            return Ok(resp);
        };
        let want = format!("Api-Key {key}");
        let ok = req
            .headers()
            .get("authorization")
            .is_some_and(|v| key_matches(v.as_bytes(), want.as_bytes()));
        if ok {
            Ok(resp)
        } else {
            let mut r = ErrorResponse::new(Some("missing or wrong API key\n".into()));
            *r.status_mut() = tokio_tungstenite::tungstenite::http::StatusCode::UNAUTHORIZED;
            Err(r)
        }
    };
    let prefixed = Prefixed {
        head,
        pos: 0,
        inner: stream,
    };
    let ws =
        tokio_tungstenite::accept_hdr_async_with_config(prefixed, auth, Some(shared.ws_config))
            .await
            .map_err(|e| format!("handshake: {e}"))?;
    shared.open.fetch_add(1, Ordering::Relaxed);
    info!(%peer, "connection opened");
    let r = serve_ws(ws, &shared, stop).await;
    shared.open.fetch_sub(1, Ordering::Relaxed);
    info!(%peer, "connection closed");
    r
}

struct InFlight {
    rx: oneshot::Receiver<Result<Reply, String>>,
    start: Instant,
}

/// Sends the error as a text frame and closes with 1011, as openpi does.
async fn fail(ws: &mut Ws, msg: &str) -> Result<(), String> {
    warn!("request failed: {msg}");
    let text = format!("distal serve: {msg}\n");
    let _ = ws.send(Message::text(text)).await;
    let _ = ws
        .close(Some(CloseFrame {
            code: CloseCode::Error,
            reason: ERROR_CLOSE_REASON.into(),
        }))
        .await;
    // Let the client's close reply arrive (briefly) so the close is clean.
    let _ = tokio::time::timeout(Duration::from_secs(1), async {
        while let Some(Ok(_)) = ws.next().await {}
    })
    .await;
    Err(msg.to_string())
}

/// Sends a rejection (a well-formed request whose values no policy should
/// act on) as one text frame, the protocol's error form, and keeps the
/// connection open for the next request.
async fn reject(ws: &mut Ws, msg: &str) -> Result<(), String> {
    warn!("request rejected: {msg}");
    ws.send(Message::text(format!("distal serve: {msg}\n")))
        .await
        .map_err(|e| e.to_string())
}

fn start_request(shared: &Shared, data: &Bytes, start: Instant) -> Result<InFlight, MapError> {
    let obs = match codec::decode_bytes(data, &shared.limits).map_err(|e| e.to_string())? {
        Value::Map(m) => m,
        other => {
            return Err(format!("an observation must be a map, got {}", other.kind()).into());
        }
    };
    let input = shared.mapping.apply(&obs)?;
    let (tx, rx) = oneshot::channel();
    shared
        .jobs
        .send(Job {
            input,
            waiter: Waiter {
                enqueued: Instant::now(),
                tx,
            },
        })
        .map_err(|_| "the inference thread has stopped".to_string())?;
    Ok(InFlight { rx, start })
}

fn reply_bytes(shared: &Shared, r: Reply, prev_total_ms: Option<f64>) -> Result<Vec<u8>, MapError> {
    let actions = shared
        .mapping
        .actions(r.chunk.horizon, r.chunk.dim, r.chunk.values)?;
    let mut st = Map::new();
    st.insert("infer_ms", Value::Float(r.infer_ms));
    if let Some(p) = prev_total_ms {
        st.insert("prev_total_ms", Value::Float(p));
    }
    let mut pt = Map::new();
    pt.insert("infer_ms", Value::Float(r.infer_ms));
    pt.insert("batch_size", Value::Int(r.batch as i64));
    pt.insert("queue_ms", Value::Float(r.queue_ms));
    let mut m = Map::new();
    m.insert("actions", Value::Array(actions));
    m.insert("server_timing", Value::Map(st));
    m.insert("policy_timing", Value::Map(pt));
    Ok(codec::encode(&Value::Map(m)))
}

/// Requests a client may queue behind the one in flight.
const MAX_PIPELINED: usize = 8;

async fn serve_ws(
    mut ws: Ws,
    shared: &Shared,
    mut stop: watch::Receiver<bool>,
) -> Result<(), String> {
    ws.send(Message::binary(shared.metadata.clone()))
        .await
        .map_err(|e| e.to_string())?;
    let mut prev_total_ms: Option<f64> = None;
    let mut inflight: Option<InFlight> = None;
    let mut backlog: VecDeque<(Bytes, Instant)> = VecDeque::new();
    let mut stopping = *stop.borrow();
    loop {
        if inflight.is_none() {
            if stopping {
                let _ = ws
                    .close(Some(CloseFrame {
                        code: CloseCode::Away,
                        reason: "server shutting down".into(),
                    }))
                    .await;
                return Ok(());
            }
            if let Some((data, t)) = backlog.pop_front() {
                match start_request(shared, &data, t) {
                    Ok(f) => inflight = Some(f),
                    Err(MapError::Rejected(e)) => reject(&mut ws, &e).await?,
                    Err(MapError::Malformed(e)) => return fail(&mut ws, &e).await,
                }
                continue;
            }
        }
        tokio::select! {
            r = async { inflight.as_mut().map(|f| &mut f.rx).expect("guarded").await }, if inflight.is_some() => {
                let f = inflight.take().expect("guarded");
                let reply = match r {
                    Ok(Ok(reply)) => reply,
                    Ok(Err(e)) => return fail(&mut ws, &e).await,
                    Err(_) => return fail(&mut ws, "the inference thread has stopped").await,
                };
                match reply_bytes(shared, reply, prev_total_ms) {
                    Ok(bytes) => {
                        ws.send(Message::binary(bytes)).await.map_err(|e| e.to_string())?;
                        prev_total_ms = Some(f.start.elapsed().as_secs_f64() * 1e3);
                    }
                    Err(MapError::Rejected(e)) => reject(&mut ws, &e).await?,
                    Err(MapError::Malformed(e)) => return fail(&mut ws, &e).await,
                }
            }
            msg = ws.next() => match msg {
                None | Some(Ok(Message::Close(_))) => return Ok(()),
                Some(Ok(Message::Binary(data))) => {
                    let t = Instant::now();
                    if inflight.is_some() {
                        if backlog.len() >= MAX_PIPELINED {
                            return fail(&mut ws, "too many pipelined requests").await;
                        }
                        backlog.push_back((data, t));
                    } else {
                        match start_request(shared, &data, t) {
                            Ok(f) => inflight = Some(f),
                            Err(MapError::Rejected(e)) => reject(&mut ws, &e).await?,
                            Err(MapError::Malformed(e)) => return fail(&mut ws, &e).await,
                        }
                    }
                }
                Some(Ok(Message::Text(_))) => {
                    return fail(&mut ws, "text frames are not observations; send msgpack as binary").await;
                }
                Some(Ok(_)) => {} // ping/pong: tungstenite answers pings itself
                Some(Err(WsError::Capacity(e))) => {
                    return fail(&mut ws, &format!("message too large: {e}")).await;
                }
                Some(Err(WsError::ConnectionClosed | WsError::AlreadyClosed)) => return Ok(()),
                Some(Err(e)) => return Err(e.to_string()),
            },
            _ = stop.changed(), if !stopping => {
                stopping = true;
            }
        }
    }
}

/// Binds, calls `on_ready` with the address, and serves on a new
/// `io_threads`-thread runtime until SIGINT or SIGTERM (the CLI's loop).
pub fn run_until_signal(
    cfg: ServeConfig,
    policy: Box<dyn ServePolicy>,
    io_threads: usize,
    on_ready: impl FnOnce(SocketAddr),
) -> Result<(), ServeError> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(io_threads.max(1))
        .enable_all()
        .build()?;
    rt.block_on(async {
        let server = Server::bind(cfg, policy).await?;
        on_ready(server.local_addr()?);
        server.run(shutdown_signal()).await
    })
}
