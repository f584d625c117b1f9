//! A blocking client of the openpi protocol (the Rust twin of
//! `openpi_client.websocket_client_policy.WebsocketClientPolicy`).
//!
//! ```no_run
//! use distal_serve::client::Client;
//! use distal_serve::codec::{Map, NdArray, Value};
//! let mut c = Client::connect("ws://127.0.0.1:8000", None).unwrap();
//! let mut obs = Map::new();
//! obs.insert("observation/state", Value::Array(NdArray::from_f32(vec![8], &[0.0; 8]).unwrap()));
//! obs.insert("prompt", Value::Str("pick up the block".into()));
//! let reply = c.infer(&obs).unwrap();
//! let actions = reply.get("actions").and_then(|v| v.as_array()).unwrap();
//! println!("{:?}", actions.shape());
//! ```

use std::net::TcpStream;

use thiserror::Error;
use tungstenite::client::IntoClientRequest;
use tungstenite::protocol::WebSocketConfig;
use tungstenite::stream::MaybeTlsStream;
use tungstenite::{Message, WebSocket};

use crate::codec::{self, CodecError, Limits, Map, Value};

/// Why a request failed.
#[derive(Debug, Error)]
pub enum ClientError {
    /// The server answered with an error (a text frame): its message.
    #[error("error in inference server:\n{0}")]
    Server(String),
    /// The websocket failed (connect, handshake, I/O, closed).
    #[error("websocket: {0}")]
    Ws(#[from] Box<tungstenite::Error>),
    /// The reply was not msgpack-numpy.
    #[error("reply: {0}")]
    Codec(#[from] CodecError),
    /// The reply was not a map, or the URL was bad.
    #[error("{0}")]
    Protocol(String),
}

impl From<tungstenite::Error> for ClientError {
    fn from(e: tungstenite::Error) -> Self {
        ClientError::Ws(Box::new(e))
    }
}

/// A connection to a policy server.
pub struct Client {
    ws: WebSocket<MaybeTlsStream<TcpStream>>,
    metadata: Map,
    limits: Limits,
}

fn as_map(v: Value) -> Result<Map, ClientError> {
    match v {
        Value::Map(m) => Ok(m),
        other => Err(ClientError::Protocol(format!(
            "expected a map, got {}",
            other.kind()
        ))),
    }
}

impl Client {
    /// Connects to `url` (`ws://host:port`; a bare `host:port` gets `ws://`),
    /// sending `Authorization: Api-Key <key>` when given, and reads the
    /// metadata frame.
    pub fn connect(url: &str, api_key: Option<&str>) -> Result<Self, ClientError> {
        let url = if url.starts_with("ws://") || url.starts_with("wss://") {
            url.to_string()
        } else {
            format!("ws://{url}")
        };
        let mut req = url.as_str().into_client_request()?;
        if let Some(k) = api_key {
            let v = format!("Api-Key {k}")
                .parse()
                .map_err(|_| ClientError::Protocol("the API key is not a valid header".into()))?;
            req.headers_mut().insert("Authorization", v);
        }
        let cfg = WebSocketConfig::default()
            .max_message_size(None)
            .max_frame_size(None);
        let uri = req.uri().clone();
        let host = uri
            .host()
            .ok_or_else(|| ClientError::Protocol(format!("{url}: no host")))?
            .trim_start_matches('[')
            .trim_end_matches(']')
            .to_string();
        let port = uri.port_u16().unwrap_or(80);
        let stream = TcpStream::connect((host.as_str(), port))
            .map_err(|e| ClientError::Ws(Box::new(tungstenite::Error::Io(e))))?;
        let _ = stream.set_nodelay(true);
        let (ws, _) =
            tungstenite::client::client_with_config(req, MaybeTlsStream::Plain(stream), Some(cfg))
                .map_err(|e| match e {
                    tungstenite::HandshakeError::Failure(e) => ClientError::from(e),
                    tungstenite::HandshakeError::Interrupted(_) => {
                        ClientError::Protocol("handshake interrupted".into())
                    }
                })?;
        let limits = Limits {
            max_depth: 64,
            max_array_bytes: usize::MAX,
        };
        let mut c = Self {
            ws,
            metadata: Map::new(),
            limits,
        };
        c.metadata = as_map(c.recv()?)?;
        Ok(c)
    }

    /// The server's metadata map.
    pub fn metadata(&self) -> &Map {
        &self.metadata
    }

    fn recv(&mut self) -> Result<Value, ClientError> {
        loop {
            match self.ws.read()? {
                Message::Binary(b) => return Ok(codec::decode_bytes(&b, &self.limits)?),
                Message::Text(t) => return Err(ClientError::Server(t.to_string())),
                Message::Close(f) => {
                    return Err(ClientError::Protocol(format!(
                        "the server closed the connection{}",
                        f.map(|f| format!(" ({}: {})", f.code, f.reason))
                            .unwrap_or_default()
                    )));
                }
                _ => {}
            }
        }
    }

    /// Sends one observation and returns the reply map (`actions`,
    /// `server_timing`, …). A text reply is [`ClientError::Server`].
    pub fn infer(&mut self, obs: &Map) -> Result<Map, ClientError> {
        self.infer_raw(&codec::encode_map(obs))
    }

    /// Sends already-encoded bytes (benchmarks, malformed-input tests).
    pub fn infer_raw(&mut self, bytes: &[u8]) -> Result<Map, ClientError> {
        self.ws.send(Message::binary(bytes.to_vec()))?;
        as_map(self.recv()?)
    }

    /// Closes the connection.
    pub fn close(mut self) {
        let _ = self.ws.close(None);
        // Drain until the close handshake completes.
        while self.ws.read().is_ok() {}
    }
}
