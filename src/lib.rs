//! detarnet: point-cloud registration served over HTTP and gRPC.
//!
//! A request flows `http` or `grpc` (decode, encode) -> `service` (admission, queue, batching,
//! inference threads, metrics) -> `core` (centring, ONNX network, weighted SVD), and errors
//! flow back as the one [`error::Error`]. `limits` is what a request may
//! be, which the decoders of `api` check as they decode. `server` wires the parts together; `cli` is the
//! command line and the search for the model and the onnxruntime library.

// The one `unsafe` block is the AVX2 dispatch of the heavy loops (`core::dispatch`), allowed there
// with its safety argument; anywhere else it does not compile.
#![deny(unsafe_code)]

pub mod api;
pub mod cli;
pub mod connections;
pub mod core;
pub mod error;
pub mod grpc;
pub mod http;
pub mod limits;
pub mod offline;
pub mod server;
pub mod service;
