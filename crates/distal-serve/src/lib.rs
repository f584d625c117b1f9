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
//! See docs/SERVING.md for a walk-through.

pub mod client;
pub mod codec;
pub mod mapping;
pub mod policy;
pub mod server;

pub use client::{Client, ClientError};
pub use server::{ServeConfig, ServeError, Server, ServerHandle, run_until_signal, spawn};
