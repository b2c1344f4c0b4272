//! sdvt-server: serves SDVT checkpoints with server-side belief sessions (docs/design.md,
//! "Session protocol"; the rules for unexpected input in docs/serving.md).
//!
//! * [`config`]: the settings (defaults, the TOML file, `SDVT_*` variables and flags);
//! * [`models`]: the model registry (reloadable generations);
//! * [`sessions`]: the session store (TTL, tombstones, cap) and [`snapshot`]: snapshot bytes;
//! * [`batching`]: the batching policy (pure) and [`engine`]: the threads that execute it (the
//!   inference actor batching across sessions, the forward pass, the replay thread);
//! * [`validation`]: the step type both transports make, and the checks done before a step
//!   is queued;
//! * [`errors`]: the one error type, mapped to gRPC and HTTP;
//! * [`service`]: the API independent of the transport; [`grpc`] and [`rest`] serve it;
//! * [`connections`]: the connection limit and deadlines both ports share;
//! * [`metrics`], [`auth`], [`logging`], [`app`] (startup and shutdown).

pub mod app;
pub mod auth;
pub mod batching;
pub mod config;
pub mod connections;
pub mod engine;
pub mod errors;
pub mod grpc;
pub mod logging;
pub mod metrics;
pub mod models;
pub mod pacing;
pub mod replies;
pub mod rest;
pub mod service;
pub mod sessions;
pub mod snapshot;
pub mod tls;
pub mod validation;

/// The code generated from `proto/sdvt/v1/policy.proto`.
pub mod proto {
    #![allow(clippy::all, missing_docs)]
    tonic::include_proto!("sdvt.v1");

    /// The encoded descriptor set of sdvt.v1 (server reflection).
    pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("sdvt_v1_descriptor");
}
