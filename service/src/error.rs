//! The API's refusals: an HTTP status and a JSON body `{"error": message, "field": name}`
//! whose message says what was wrong and what to do, and whose `field` names the request
//! field at fault (null when no single field is).

use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde_json::json;

use allphotons_engine::acquire::AcquireError;
use allphotons_runstore::RunStoreError;

/// A refused request.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ApiError {
    /// The HTTP status.
    pub status: StatusCode,
    /// What was wrong and what to do.
    pub message: String,
    /// The request field at fault.
    pub field: Option<String>,
}

impl ApiError {
    /// A refusal with `status`.
    pub fn new(status: StatusCode, message: impl Into<String>) -> Self {
        Self {
            status,
            message: message.into(),
            field: None,
        }
    }

    /// The same refusal naming `field`.
    pub fn field(mut self, field: impl Into<String>) -> Self {
        self.field = Some(field.into());
        self
    }

    /// 409: the rig's state does not allow it now.
    pub fn conflict(message: impl Into<String>) -> Self {
        Self::new(StatusCode::CONFLICT, message)
    }

    /// 503: the device thread cannot take it (busy, shutting down, devices lost).
    pub fn unavailable(message: impl Into<String>) -> Self {
        Self::new(StatusCode::SERVICE_UNAVAILABLE, message)
    }

    /// 404.
    pub fn not_found(message: impl Into<String>) -> Self {
        Self::new(StatusCode::NOT_FOUND, message)
    }

    /// 500.
    pub fn internal(message: impl Into<String>) -> Self {
        Self::new(StatusCode::INTERNAL_SERVER_ERROR, message)
    }

    /// An acquisition the engine refused or could not start.
    pub fn from_acquire(error: &AcquireError) -> Self {
        match error {
            AcquireError::BadRequest {
                field,
                what,
                value,
                expected,
            } => {
                // The engine's request fields, as the API's JSON body names them.
                let (name, shown) = match *field {
                    "duration" => ("duration_s", *value),
                    "exposure" => ("exposure_us", value * 1e6),
                    other => (other, *value),
                };
                Self::new(
                    StatusCode::UNPROCESSABLE_ENTITY,
                    format!(
                        "{name} = {shown} is out of range: {what} {expected}; nothing was changed"
                    ),
                )
                .field(name)
            }
            AcquireError::Interlock { .. } => Self::conflict(error.to_string()),
            other => Self::unavailable(other.to_string()),
        }
    }

    /// A run-store lookup that failed.
    pub fn from_store(error: &RunStoreError) -> Self {
        match error {
            RunStoreError::BadId(_) => {
                Self::new(StatusCode::BAD_REQUEST, error.to_string()).field("id")
            }
            RunStoreError::NoSuchRun { .. } => Self::not_found(error.to_string()),
            other => Self::internal(other.to_string()),
        }
    }
}

impl std::fmt::Display for ApiError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} (HTTP {})", self.message, self.status.as_u16())
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        (
            self.status,
            Json(json!({ "error": self.message, "field": self.field })),
        )
            .into_response()
    }
}
