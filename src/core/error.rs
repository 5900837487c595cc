//! The core's own failures, with no wire protocol in them: the service maps [`Error`] to its
//! request error and [`LoadError`] to its start-up error (`crate::error`), so `core` never
//! decides an HTTP status or a gRPC code.

use std::path::PathBuf;

/// What registering a pair can fail with.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The correspondences cannot be registered as given (empty, a row not of six, not finite).
    #[error("{0}")]
    InvalidInput(String),
    /// onnxruntime failed while running a model.
    #[error("{0}")]
    Inference(String),
}

/// What loading the runtime or a model can fail with.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    /// A model, its card or its golden pair could not be loaded.
    #[error("cannot load model {path}: {message}")]
    Model { path: PathBuf, message: String },
    /// The onnxruntime shared library could not be found or loaded.
    #[error("onnxruntime library: {0}")]
    Runtime(String),
}

pub type Result<T, E = Error> = std::result::Result<T, E>;
