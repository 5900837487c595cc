//! The service's two error types: [`Error`], what a request can fail with, and
//! [`StartError`], what can keep the server from starting.
//!
//! HTTP and gRPC answer the same failures, so each request failure is named once here and
//! mapped once to an HTTP status and once to a gRPC code; the adapters never choose codes
//! themselves. `error_type` is the stable, machine-readable name that clients branch on. The
//! core's own failures (`crate::core::error`) arrive here through `From`.

use crate::core::error as core;

/// Everything that can go wrong between a request arriving and its answer leaving.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The request is well-formed but its content is unusable (NaN, wrong row length, empty).
    #[error("invalid input: {0}")]
    InvalidInput(String),
    /// The body could not be parsed as the declared format.
    #[error("malformed body: {0}")]
    Malformed(String),
    /// The request names a format this endpoint does not speak.
    #[error(
        "unsupported content type {0:?}; send application/json or application/x-protobuf \
         (or multipart/form-data, to /register/clouds)"
    )]
    UnsupportedMediaType(String),
    /// Too many correspondences, pairs or points for one request.
    #[error("{what} is {got}, above the limit of {limit}")]
    TooLarge {
        what: String,
        got: usize,
        limit: usize,
    },
    /// The body exceeds the byte limit.
    #[error("request body above the limit of {limit} bytes")]
    BodyTooLarge { limit: usize },
    #[error("unknown model {0:?}")]
    UnknownModel(String),
    #[error("no route for {0}")]
    RouteNotFound(String),
    /// The work queue is full: the request was shed rather than queued without bound.
    #[error("server overloaded, retry later")]
    Overloaded,
    /// The client sent its body too slowly: it did not arrive within the body deadline.
    #[error("request body not received within {0} ms")]
    BodyTimeout(u64),
    /// The request did not finish within the server's per-request deadline.
    #[error("deadline of {0} ms exceeded")]
    DeadlineExceeded(u64),
    /// The server is draining and takes no new work.
    #[error("server is shutting down")]
    ShuttingDown,
    /// onnxruntime failed while running a model.
    #[error("inference failed: {0}")]
    Inference(String),
    /// A fault of the service itself while answering (a caught panic); the details are in
    /// the server's log, not in the answer.
    #[error("internal error while registering; the server logged the details")]
    Internal,
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

impl From<core::Error> for Error {
    fn from(err: core::Error) -> Self {
        match err {
            core::Error::InvalidInput(message) => Error::InvalidInput(message),
            core::Error::Inference(message) => Error::Inference(message),
        }
    }
}

/// Everything that can keep the server from starting (or from shutting down cleanly); printed
/// by `main` and never sent to a client.
#[derive(Debug, thiserror::Error)]
pub enum StartError {
    #[error(transparent)]
    Load(#[from] core::LoadError),
    /// Settings that contradict each other or the models found, a listener that cannot bind,
    /// a model that fails its self-check.
    #[error("{0}")]
    Config(String),
    #[error("i/o: {0}")]
    Io(#[from] std::io::Error),
}

impl Error {
    /// Stable snake_case name of the failure, returned as `error_type`.
    pub fn error_type(&self) -> &'static str {
        match self {
            Error::InvalidInput(_) => "invalid_input",
            Error::Malformed(_) => "malformed_body",
            Error::UnsupportedMediaType(_) => "unsupported_media_type",
            Error::TooLarge { .. } => "too_large",
            Error::BodyTooLarge { .. } => "body_too_large",
            Error::UnknownModel(_) => "unknown_model",
            Error::RouteNotFound(_) => "not_found",
            Error::Overloaded => "overloaded",
            Error::BodyTimeout(_) => "body_timeout",
            Error::DeadlineExceeded(_) => "deadline_exceeded",
            Error::ShuttingDown => "shutting_down",
            Error::Inference(_) => "inference_failed",
            Error::Internal => "internal",
        }
    }

    /// The HTTP status answering this failure.
    pub fn http_status(&self) -> axum::http::StatusCode {
        use axum::http::StatusCode as S;
        match self {
            Error::InvalidInput(_) | Error::Malformed(_) => S::BAD_REQUEST,
            Error::UnsupportedMediaType(_) => S::UNSUPPORTED_MEDIA_TYPE,
            Error::TooLarge { .. } => S::UNPROCESSABLE_ENTITY,
            Error::BodyTooLarge { .. } => S::PAYLOAD_TOO_LARGE,
            Error::UnknownModel(_) | Error::RouteNotFound(_) => S::NOT_FOUND,
            Error::Overloaded | Error::ShuttingDown => S::SERVICE_UNAVAILABLE,
            Error::BodyTimeout(_) => S::REQUEST_TIMEOUT,
            Error::DeadlineExceeded(_) => S::GATEWAY_TIMEOUT,
            Error::Inference(_) | Error::Internal => S::INTERNAL_SERVER_ERROR,
        }
    }

    /// The gRPC code answering this failure.
    pub fn grpc_code(&self) -> tonic::Code {
        use tonic::Code as C;
        match self {
            Error::InvalidInput(_) | Error::Malformed(_) | Error::UnsupportedMediaType(_) => {
                C::InvalidArgument
            }
            Error::TooLarge { .. } | Error::BodyTooLarge { .. } => C::OutOfRange,
            Error::UnknownModel(_) | Error::RouteNotFound(_) => C::NotFound,
            Error::Overloaded => C::ResourceExhausted,
            Error::ShuttingDown => C::Unavailable,
            Error::BodyTimeout(_) | Error::DeadlineExceeded(_) => C::DeadlineExceeded,
            Error::Inference(_) | Error::Internal => C::Internal,
        }
    }

    /// Seconds a client should wait before retrying, for failures that are worth a retry.
    pub fn retry_after_secs(&self) -> Option<u64> {
        matches!(self, Error::Overloaded | Error::ShuttingDown).then_some(1)
    }
}

impl From<Error> for tonic::Status {
    fn from(err: Error) -> Self {
        let mut status = tonic::Status::new(err.grpc_code(), err.to_string());
        if let Ok(value) = err.error_type().parse() {
            status.metadata_mut().insert("error-type", value);
        }
        status
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn client_errors_map_to_4xx_and_matching_grpc_codes() {
        let cases = [
            (
                Error::InvalidInput("x".into()),
                400,
                tonic::Code::InvalidArgument,
            ),
            (
                Error::Malformed("x".into()),
                400,
                tonic::Code::InvalidArgument,
            ),
            (Error::UnknownModel("m".into()), 404, tonic::Code::NotFound),
            (
                Error::TooLarge {
                    what: "N".into(),
                    got: 2,
                    limit: 1,
                },
                422,
                tonic::Code::OutOfRange,
            ),
            (Error::Overloaded, 503, tonic::Code::ResourceExhausted),
            (
                Error::DeadlineExceeded(5),
                504,
                tonic::Code::DeadlineExceeded,
            ),
        ];
        for (err, http, grpc) in cases {
            assert_eq!(err.http_status().as_u16(), http, "{err}");
            assert_eq!(err.grpc_code(), grpc, "{err}");
        }
        assert_eq!(Error::Overloaded.retry_after_secs(), Some(1));
        assert_eq!(Error::InvalidInput("x".into()).retry_after_secs(), None);
    }

    #[test]
    fn core_failures_keep_their_message_and_get_the_request_codes() {
        let invalid = Error::from(core::Error::InvalidInput(
            "correspondences are empty".into(),
        ));
        assert_eq!(
            invalid.to_string(),
            "invalid input: correspondences are empty"
        );
        assert_eq!(invalid.http_status().as_u16(), 400);
        let inference = Error::from(core::Error::Inference("run".into()));
        assert_eq!(inference.error_type(), "inference_failed");
        assert_eq!(inference.grpc_code(), tonic::Code::Internal);
    }
}
