//! The one error type of the server, mapped once to a gRPC status and once to an HTTP status
//! with the JSON body `{"error": {"code", "message", "field"}}`.

use sdvt_core::protocol::ProtocolError;
use serde::Serialize;

/// The error codes of the serving API (docs/design.md, "Session protocol").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Code {
    InvalidArgument,
    NotFound,
    FailedPrecondition,
    /// The session cap (HTTP 429).
    ResourceExhausted,
    /// A message over the size limit: RESOURCE_EXHAUSTED on gRPC, HTTP 413.
    PayloadTooLarge,
    Unauthenticated,
    /// The server is shutting down.
    Unavailable,
    Internal,
    /// REST only: the path exists, the method does not (HTTP 405 with an Allow header).
    MethodNotAllowed,
    /// REST only: the request body stopped arriving (HTTP 408; DEADLINE_EXCEEDED).
    RequestTimeout,
}

impl Code {
    pub const ALL: [Code; 10] = [
        Code::InvalidArgument,
        Code::NotFound,
        Code::FailedPrecondition,
        Code::ResourceExhausted,
        Code::PayloadTooLarge,
        Code::Unauthenticated,
        Code::Unavailable,
        Code::Internal,
        Code::MethodNotAllowed,
        Code::RequestTimeout,
    ];

    /// The gRPC code name, which is also the `code` of REST error bodies.
    pub fn name(self) -> &'static str {
        match self {
            Code::InvalidArgument => "INVALID_ARGUMENT",
            Code::NotFound => "NOT_FOUND",
            Code::FailedPrecondition => "FAILED_PRECONDITION",
            Code::ResourceExhausted | Code::PayloadTooLarge => "RESOURCE_EXHAUSTED",
            Code::Unauthenticated => "UNAUTHENTICATED",
            Code::Unavailable => "UNAVAILABLE",
            Code::Internal => "INTERNAL",
            Code::MethodNotAllowed => "UNIMPLEMENTED",
            Code::RequestTimeout => "DEADLINE_EXCEEDED",
        }
    }

    /// The label used in metrics (distinguishes the two RESOURCE_EXHAUSTED causes).
    pub fn metric_label(self) -> &'static str {
        match self {
            Code::PayloadTooLarge => "RESOURCE_EXHAUSTED_SIZE",
            other => other.name(),
        }
    }

    pub fn grpc(self) -> tonic::Code {
        match self {
            Code::InvalidArgument => tonic::Code::InvalidArgument,
            Code::NotFound => tonic::Code::NotFound,
            Code::FailedPrecondition => tonic::Code::FailedPrecondition,
            Code::ResourceExhausted | Code::PayloadTooLarge => tonic::Code::ResourceExhausted,
            Code::Unauthenticated => tonic::Code::Unauthenticated,
            Code::Unavailable => tonic::Code::Unavailable,
            Code::Internal => tonic::Code::Internal,
            Code::MethodNotAllowed => tonic::Code::Unimplemented,
            Code::RequestTimeout => tonic::Code::DeadlineExceeded,
        }
    }

    pub fn http(self) -> http::StatusCode {
        use http::StatusCode as S;
        match self {
            Code::InvalidArgument => S::BAD_REQUEST,
            Code::NotFound => S::NOT_FOUND,
            Code::FailedPrecondition => S::CONFLICT,
            Code::ResourceExhausted => S::TOO_MANY_REQUESTS,
            Code::PayloadTooLarge => S::PAYLOAD_TOO_LARGE,
            Code::Unauthenticated => S::UNAUTHORIZED,
            Code::Unavailable => S::SERVICE_UNAVAILABLE,
            Code::Internal => S::INTERNAL_SERVER_ERROR,
            Code::MethodNotAllowed => S::METHOD_NOT_ALLOWED,
            Code::RequestTimeout => S::REQUEST_TIMEOUT,
        }
    }
}

/// The gRPC metadata key that carries the offending field (the message names it too).
pub const FIELD_METADATA_KEY: &str = "sdvt-error-field";

/// Client input as error messages quote it: whole up to 64 characters, else its first 64
/// and its length, so that no message grows with the request (a status that outgrows the
/// metadata limit reaches the client as another error).
pub fn quoted(input: &str) -> String {
    const MAX_CHARS: usize = 64;
    match input.char_indices().nth(MAX_CHARS) {
        None => input.to_owned(),
        Some((end, _)) => format!("{}... ({} bytes)", &input[..end], input.len()),
    }
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ApiError {
    pub code: Code,
    pub message: String,
    /// The request field the error is about, if any (`obs`, `seq`, `trajectory[3].obs`, ...).
    pub field: Option<String>,
}

impl std::fmt::Display for ApiError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}", self.code.name(), self.message)
    }
}

impl std::error::Error for ApiError {}

impl ApiError {
    pub fn new(code: Code, message: impl Into<String>) -> Self {
        Self { code, message: message.into(), field: None }
    }

    pub fn with_field(mut self, field: impl Into<String>) -> Self {
        self.field = Some(field.into());
        self
    }

    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self::new(Code::InvalidArgument, message).with_field(field)
    }

    pub fn not_found(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self::new(Code::NotFound, message).with_field(field)
    }

    pub fn precondition(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self::new(Code::FailedPrecondition, message).with_field(field)
    }

    pub fn too_large(limit: usize, got: Option<usize>) -> Self {
        let got = got.map(|g| format!(" ({g} bytes)")).unwrap_or_default();
        Self::new(Code::PayloadTooLarge, format!("the message is over the size limit of {limit} bytes{got}"))
    }

    pub fn unauthenticated(message: impl Into<String>) -> Self {
        Self::new(Code::Unauthenticated, message)
    }

    pub fn internal(message: impl Into<String>) -> Self {
        Self::new(Code::Internal, message)
    }

    /// A step whose result (action, belief or new hidden state) is not finite; the session
    /// keeps its previous state, still expecting `seq`.
    pub fn non_finite(seq: u64) -> Self {
        Self::new(
            Code::Internal,
            format!(
                "the model's output for step seq {seq} is not finite; the session is unchanged (send seq {seq} \
                 again with other inputs, or close it)"
            ),
        )
    }

    pub fn unavailable() -> Self {
        Self::new(Code::Unavailable, "the server is shutting down")
    }

    /// A step-protocol error about a field of a request; `prefix` locates the record
    /// (`trajectory[3]` on REST compositions, `steps[3]` on gRPC), empty for steps. A session
    /// stepped after its final step is in the wrong state (FAILED_PRECONDITION); a composition
    /// record after the final one is a bad argument, and names that record.
    pub fn protocol(error: &ProtocolError, prefix: &str) -> Self {
        match error {
            ProtocolError::Finished if prefix.is_empty() => Self::new(
                Code::FailedPrecondition,
                "the meta-episode already ended with a final step; close the session",
            ),
            ProtocolError::Finished => Self {
                code: Code::InvalidArgument,
                message: format!("{prefix}: a record after the final one (the trajectory ended with a final step)"),
                field: Some(prefix.to_owned()),
            },
            other => {
                let message = if prefix.is_empty() { other.to_string() } else { format!("{prefix}: {other}") };
                let field = other.field().map(|f| format!("{prefix}{}{f}", if prefix.is_empty() { "" } else { "." }));
                Self { code: Code::InvalidArgument, message, field }
            }
        }
    }

    pub fn to_status(&self) -> tonic::Status {
        let mut status = tonic::Status::new(self.code.grpc(), self.message.clone());
        if let Some(field) = &self.field {
            if let Ok(value) = field.parse() {
                status.metadata_mut().insert(FIELD_METADATA_KEY, value);
            }
        }
        status
    }

    pub fn body(&self) -> ErrorBody {
        ErrorBody {
            error: ErrorDetail { code: self.code.name(), message: self.message.clone(), field: self.field.clone() },
        }
    }
}

impl From<ApiError> for tonic::Status {
    fn from(error: ApiError) -> Self {
        error.to_status()
    }
}

/// The JSON error body of the REST API.
#[derive(Debug, Clone, Serialize)]
pub struct ErrorBody {
    pub error: ErrorDetail,
}

#[derive(Debug, Clone, Serialize)]
pub struct ErrorDetail {
    pub code: &'static str,
    pub message: String,
    pub field: Option<String>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_map_to_the_documented_statuses() {
        let expected = [
            (Code::InvalidArgument, tonic::Code::InvalidArgument, 400),
            (Code::NotFound, tonic::Code::NotFound, 404),
            (Code::FailedPrecondition, tonic::Code::FailedPrecondition, 409),
            (Code::ResourceExhausted, tonic::Code::ResourceExhausted, 429),
            (Code::PayloadTooLarge, tonic::Code::ResourceExhausted, 413),
            (Code::Unauthenticated, tonic::Code::Unauthenticated, 401),
        ];
        for (code, grpc, http) in expected {
            assert_eq!(code.grpc(), grpc);
            assert_eq!(code.http().as_u16(), http);
        }
    }

    #[test]
    fn quoted_input_is_bounded() {
        assert_eq!(quoted("abc"), "abc");
        let long = "é".repeat(100_000);
        let q = quoted(&long);
        assert!(q.len() < 200 && q.ends_with("... (200000 bytes)"), "{q}");
        assert_eq!(quoted(&"x".repeat(64)), "x".repeat(64));
    }

    #[test]
    fn protocol_errors_name_their_field() {
        let e = ApiError::protocol(&ProtocolError::NonFinite { field: "obs" }, "");
        assert_eq!((e.code, e.field.as_deref()), (Code::InvalidArgument, Some("obs")));
        let e = ApiError::protocol(&ProtocolError::WrongLength { field: "obs", expected: 3, got: 2 }, "trajectory[4]");
        assert_eq!(e.field.as_deref(), Some("trajectory[4].obs"));
        assert!(e.message.starts_with("trajectory[4]: "), "{}", e.message);
        let e = ApiError::protocol(&ProtocolError::Finished, "");
        assert_eq!((e.code, e.field), (Code::FailedPrecondition, None));
        let e = ApiError::protocol(&ProtocolError::Finished, "steps[7]");
        assert_eq!((e.code, e.field.as_deref()), (Code::InvalidArgument, Some("steps[7]")));
        assert!(e.message.starts_with("steps[7]: "), "{}", e.message);
        let status = ApiError::invalid("seq", "bad").to_status();
        assert_eq!(status.metadata().get(FIELD_METADATA_KEY).unwrap(), "seq");
    }
}
