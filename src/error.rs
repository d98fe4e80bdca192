//! The one error table: every error the API can return, with its HTTP status and type.

use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use utoipa::ToSchema;

/// The broad family of an error, as integrators branch on it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum ErrorType {
    InvalidRequest,
    Auth,
    NotFound,
    Limit,
    Internal,
    Unavailable,
}

macro_rules! error_table {
    ($( $variant:ident => $status:ident, $kind:ident, $code:literal; )*) => {
        /// Every error code the service returns.
        #[derive(Debug, Clone, Copy, PartialEq, Eq)]
        pub enum ErrorCode { $( $variant, )* }

        impl ErrorCode {
            pub const ALL: &'static [ErrorCode] = &[ $( ErrorCode::$variant, )* ];
            pub fn status(self) -> StatusCode {
                match self { $( ErrorCode::$variant => StatusCode::$status, )* }
            }
            pub fn kind(self) -> ErrorType {
                match self { $( ErrorCode::$variant => ErrorType::$kind, )* }
            }
            pub fn as_str(self) -> &'static str {
                match self { $( ErrorCode::$variant => $code, )* }
            }
        }
    };
}

error_table! {
    BadRequest          => BAD_REQUEST,            InvalidRequest, "bad_request";
    InvalidJson         => BAD_REQUEST,            InvalidRequest, "invalid_json";
    InvalidParameter    => BAD_REQUEST,            InvalidRequest, "invalid_parameter";
    InvalidMultipart    => BAD_REQUEST,            InvalidRequest, "invalid_multipart";
    EmptyFile           => BAD_REQUEST,            InvalidRequest, "empty_file";
    MissingFile         => BAD_REQUEST,            InvalidRequest, "missing_file";
    MissingApiKey       => UNAUTHORIZED,           Auth,           "missing_api_key";
    InvalidApiKey       => UNAUTHORIZED,           Auth,           "invalid_api_key";
    InsufficientScope   => FORBIDDEN,              Auth,           "insufficient_scope";
    AssetRestricted     => FORBIDDEN,              Auth,           "asset_restricted";
    RouteNotFound       => NOT_FOUND,              NotFound,       "route_not_found";
    AssetNotFound       => NOT_FOUND,              NotFound,       "asset_not_found";
    SurveyNotFound      => NOT_FOUND,              NotFound,       "survey_not_found";
    ImageNotFound       => NOT_FOUND,              NotFound,       "image_not_found";
    TaskNotFound        => NOT_FOUND,              NotFound,       "task_not_found";
    KeyNotFound         => NOT_FOUND,              NotFound,       "api_key_not_found";
    MethodNotAllowed    => METHOD_NOT_ALLOWED,     InvalidRequest, "method_not_allowed";
    RequestTimeout      => REQUEST_TIMEOUT,        Limit,          "request_timeout";
    TaskNotCancelable   => CONFLICT,               InvalidRequest, "task_not_cancelable";
    SurveyNotExternal   => CONFLICT,               InvalidRequest, "survey_not_external";
    InvalidIdempotencyKey => BAD_REQUEST,          InvalidRequest, "invalid_idempotency_key";
    IdempotencyKeyReused=> CONFLICT,               InvalidRequest, "idempotency_key_reused";
    IdempotencyKeyInUse => CONFLICT,               InvalidRequest, "idempotency_key_in_use";
    ChainNotFound       => NOT_FOUND,              NotFound,       "chain_not_found";
    OverlapNotFound     => NOT_FOUND,              NotFound,       "overlap_not_found";
    InvalidMask         => UNPROCESSABLE_ENTITY,   InvalidRequest, "invalid_mask";
    PreconditionFailed  => PRECONDITION_FAILED,    InvalidRequest, "precondition_failed";
    TusVersionUnsupported => PRECONDITION_FAILED,  InvalidRequest, "tus_version_unsupported";
    UploadNotFound      => NOT_FOUND,              NotFound,       "upload_not_found";
    WebhookNotFound     => NOT_FOUND,              NotFound,       "webhook_not_found";
    UploadOffsetMismatch=> CONFLICT,               InvalidRequest, "upload_offset_mismatch";
    UploadInUse         => CONFLICT,               InvalidRequest, "upload_in_use";
    ChecksumMismatch    => BAD_REQUEST,            InvalidRequest, "checksum_mismatch";
    UnsupportedChecksum => BAD_REQUEST,            InvalidRequest, "unsupported_checksum_algorithm";
    PayloadTooLarge     => PAYLOAD_TOO_LARGE,      Limit,          "payload_too_large";
    TooManyFiles        => PAYLOAD_TOO_LARGE,      Limit,          "too_many_files";
    UnsupportedMediaType=> UNSUPPORTED_MEDIA_TYPE, InvalidRequest, "unsupported_media_type";
    MediaTypeMismatch   => UNSUPPORTED_MEDIA_TYPE, InvalidRequest, "media_type_mismatch";
    UndecodableImage    => UNPROCESSABLE_ENTITY,   InvalidRequest, "undecodable_image";
    ImageTooLarge       => UNPROCESSABLE_ENTITY,   Limit,          "image_too_large";
    RateLimited         => TOO_MANY_REQUESTS,      Limit,          "rate_limited";
    Internal            => INTERNAL_SERVER_ERROR,  Internal,       "internal";
    QueueFull           => SERVICE_UNAVAILABLE,    Unavailable,    "queue_full";
    ShuttingDown        => SERVICE_UNAVAILABLE,    Unavailable,    "shutting_down";
    RenderTimeout       => SERVICE_UNAVAILABLE,    Unavailable,    "render_timeout";
    InsufficientStorage => INSUFFICIENT_STORAGE,   Unavailable,    "insufficient_storage";
}

/// An error on its way to becoming an HTTP response.
#[derive(Debug, thiserror::Error)]
#[error("{code:?}: {message}")]
pub struct ApiError {
    pub code: ErrorCode,
    pub message: String,
    pub retry_after_secs: Option<u64>,
}

impl ApiError {
    pub fn new(code: ErrorCode, message: impl Into<String>) -> Self {
        Self {
            code,
            message: message.into(),
            retry_after_secs: None,
        }
    }

    pub fn retry_after(mut self, secs: u64) -> Self {
        self.retry_after_secs = Some(secs);
        self
    }

    /// Logs the cause and answers with a message that reveals nothing of the internals.
    pub fn internal(cause: impl std::fmt::Display) -> Self {
        tracing::error!(error = %cause, "internal error");
        Self::new(ErrorCode::Internal, "an internal error occurred")
    }
}

/// The body of every error response.
#[derive(Debug, Serialize, ToSchema)]
pub struct ErrorBody {
    pub error: ErrorDetail,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct ErrorDetail {
    /// Stable, snake_case machine-readable code, e.g. `image_not_found`.
    pub code: String,
    pub message: String,
    #[serde(rename = "type")]
    pub kind: ErrorType,
    /// The request's id, as in the `x-request-id` response header and the logs.
    pub request_id: Option<String>,
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let status = self.code.status();
        if status.is_server_error() && self.code == ErrorCode::Internal {
            metrics::counter!("trestle_internal_errors_total").increment(1);
        }
        let body = ErrorBody {
            error: ErrorDetail {
                code: self.code.as_str().to_string(),
                message: self.message,
                kind: self.code.kind(),
                request_id: crate::api::request_id::current(),
            },
        };
        let mut response = (status, axum::Json(body)).into_response();
        if let Some(secs) = self.retry_after_secs {
            if let Ok(value) = HeaderValue::from_str(&secs.to_string()) {
                response.headers_mut().insert(header::RETRY_AFTER, value);
            }
        }
        response
    }
}

impl From<crate::store::StoreError> for ApiError {
    fn from(err: crate::store::StoreError) -> Self {
        match err {
            crate::store::StoreError::Full(_) => ApiError::new(
                ErrorCode::InsufficientStorage,
                "the server is out of storage",
            ),
            other => ApiError::internal(other),
        }
    }
}

pub type ApiResult<T> = Result<T, ApiError>;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_are_unique_and_snake_case() {
        let mut seen = std::collections::HashSet::new();
        for code in ErrorCode::ALL {
            let s = code.as_str();
            assert!(seen.insert(s), "duplicate code {s}");
            assert!(s.chars().all(|c| c.is_ascii_lowercase() || c == '_'), "{s}");
            assert!(code.status().is_client_error() || code.status().is_server_error());
        }
    }
}
