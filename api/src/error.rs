use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use touchline_store::StoreError;

/// Errors of the service; each maps to one status code and a one-sentence JSON body.
#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    /// The store could not answer (404 for a missing version or episode, 500 otherwise).
    #[error(transparent)]
    Store(#[from] StoreError),
    /// The listening socket could not be opened.
    #[error("cannot listen")]
    Bind(#[source] std::io::Error),
    /// The server stopped with an I/O error.
    #[error("server")]
    Serve(#[source] std::io::Error),
}

/// The service's result.
pub type Result<T, E = ApiError> = std::result::Result<T, E>;

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let status = match &self {
            ApiError::Store(
                StoreError::VersionNotFound { .. }
                | StoreError::EpisodeNotFound { .. }
                | StoreError::FrameOutOfRange { .. },
            ) => StatusCode::NOT_FOUND,
            ApiError::Store(StoreError::NotAStore { .. }) => StatusCode::SERVICE_UNAVAILABLE,
            _ => StatusCode::INTERNAL_SERVER_ERROR,
        };
        if status.is_server_error() {
            tracing::error!(error = %touchline_store::error_line(&self), "request failed");
        }
        (
            status,
            axum::Json(serde_json::json!({"error": touchline_store::error_line(&self)})),
        )
            .into_response()
    }
}
