//! openpi's websocket policy protocol for distal.
//!
//! Any openpi client (LIBERO's evaluation script, ALOHA, a real robot using
//! `openpi_client.WebsocketClientPolicy`) can drive a distal policy through
//! [`server::Server`], and [`client::Client`] drives any openpi-protocol
//! server (openpi's own included) from Rust.
//!
//! * [`codec`]: msgpack-numpy, byte-compatible with `openpi_client.msgpack_numpy`.
//! * [`mapping`]: client keys → policy inputs (renames, resize with pad,
//!   normalisation, conditioning overrides) and actions back.
//! * [`policy`]: the [`policy::ServePolicy`] trait, the constant policy and
//!   the adapter for any [`distal_nn::traits::FlowPolicy`].
//! * [`server`]: the server with dynamic batching; [`client`]: the client.
//!
//! See docs/SERVING.md for a walk-through. In short:
//!
//! ```
//! use distal_serve::codec::{Map, NdArray, Value};
//! use distal_serve::policy::ConstantPolicy;
//! use distal_serve::{Client, ServeConfig, spawn};
//!
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! // A server on its own thread (port 0: any free port).
//! let cfg = ServeConfig { port: 0, ..Default::default() };
//! let server = spawn(cfg, Box::new(ConstantPolicy::new(10, 7)), 2)?;
//! let mut client = Client::connect(&server.url(), None)?;
//! let mut obs = Map::new();
//! obs.insert("observation/state", Value::Array(NdArray::from_f32(vec![8], &[0.0; 8])?));
//! let reply = client.infer(&obs)?; // a text reply is ClientError::Server(text)
//! let actions = reply.get("actions").and_then(Value::as_array).unwrap();
//! assert_eq!(actions.shape(), &[10, 7]);
//! server.stop()?;
//! # Ok(())
//! # }
//! ```

#![warn(missing_docs)]

pub mod client;
pub mod codec;
pub mod mapping;
pub mod policy;
pub mod server;

pub use client::{Client, ClientError};
pub use server::{ServeConfig, ServeError, Server, ServerHandle, run_until_signal, spawn};
