use std::path::PathBuf;

use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use touchline_store::StoreError;
use touchline_transforms::TransformError;
use utoipa::ToSchema;

/// Errors of the service and its client; each maps to one status code and a one-sentence
/// JSON body ([`ErrorBody`]).
#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    /// The store could not answer (404 for a missing version or episode, 500 otherwise).
    #[error(transparent)]
    Store(#[from] StoreError),
    /// The sampler refused a spec (400) or failed (500).
    #[error(transparent)]
    Transform(#[from] TransformError),
    /// The listening socket could not be opened.
    #[error("cannot listen")]
    Bind(#[source] std::io::Error),
    /// The server stopped with an I/O error.
    #[error("server")]
    Serve(#[source] std::io::Error),
    /// The database could not be reached.
    #[error("cannot connect to the database {url}")]
    DatabaseConnect {
        /// Its URL, password redacted.
        url: String,
        /// Why.
        #[source]
        source: sqlx::Error,
    },
    /// A statement failed.
    #[error("database: {context}")]
    Database {
        /// What the statement was for.
        context: &'static str,
        /// Why.
        #[source]
        source: sqlx::Error,
    },
    /// The schema could not be brought up to date.
    #[error("database migrations")]
    Migrate {
        /// Why.
        #[source]
        source: sqlx::migrate::MigrateError,
    },
    /// A row holds a value this version does not know.
    #[error("database: {field} holds {value:?}, which this version of touchline does not know")]
    CorruptRow {
        /// Table and column.
        field: &'static str,
        /// What it holds.
        value: String,
    },
    /// A file of the service directory could not be read or written.
    #[error("{}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// A recording or page could not be built (404 where nothing matched).
    #[cfg(feature = "dashboard")]
    #[error(transparent)]
    Viz(#[from] touchline_viz::VizError),
    /// A worker thread of the request failed (500).
    #[error("{0}")]
    Internal(String),
    /// No or an unknown bearer token (401).
    #[error("{0}")]
    Unauthorized(String),
    /// The token's role may not do this (403).
    #[error("{0}")]
    Forbidden(String),
    /// The request is malformed (400).
    #[error("{0}")]
    BadRequest(String),
    /// No such thing (404).
    #[error("{0} does not exist")]
    NotFound(String),
    /// The request clashes with the state (409).
    #[error("{0}")]
    Conflict(String),
    /// Something that was there and is no longer (an export whose files expired).
    #[error("{0}")]
    Gone(String),
    /// More work asked of the service than it takes at once; ask again later.
    #[error("{0}")]
    TooMany(String),
    /// The body is larger than allowed (413).
    #[error("{0}")]
    TooLarge(String),
    /// The body is not a recording touchline reads (415).
    #[error("{0}")]
    Unsupported(String),
    /// The body is well-formed but refused (an unsafe archive entry, the wrong system; 422).
    #[error("{0}")]
    Unprocessable(String),
    /// The Arrow stream of batches could not be written.
    #[error("{context}")]
    Arrow {
        /// What was being done.
        context: &'static str,
        /// Why.
        #[source]
        source: arrow::error::ArrowError,
    },
}

/// The service's result.
pub type Result<T, E = ApiError> = std::result::Result<T, E>;

/// The body of every error answer.
#[derive(Debug, Serialize, ToSchema)]
pub struct ErrorBody {
    /// One sentence: what was wrong, naming the field, file or entry. A server error (5xx)
    /// says only that the server failed: its cause (paths, the cause chain) goes to the
    /// server's log, under `request_id`.
    pub error: String,
    /// The request's id (also its `x-request-id` header), on server errors: what to quote to
    /// the lab's administrator, who finds the cause in the log by it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub request_id: Option<String>,
}

/// Marks an answer whose body hides a server error's cause, for [`name_the_request`].
#[derive(Debug, Clone, Copy)]
struct HiddenCause;

/// The client's sentence for a server error.
fn server_failed(request_id: Option<&str>) -> String {
    match request_id {
        Some(id) => format!("the server failed to answer this request; its log has the cause under request id {id}"),
        None => "the server failed to answer this request; its log has the cause".to_owned(),
    }
}

/// Puts the request's id into the body of a server error (the id is set by the request-id
/// layer, which an error answer, made without the request, does not see).
pub(crate) async fn name_the_request(request: axum::extract::Request, next: axum::middleware::Next) -> Response {
    let id = request
        .headers()
        .get("x-request-id")
        .and_then(|v| v.to_str().ok())
        .map(str::to_owned);
    let response = next.run(request).await;
    if response.extensions().get::<HiddenCause>().is_none() {
        return response;
    }
    let (mut parts, _) = response.into_parts();
    parts.headers.remove(axum::http::header::CONTENT_LENGTH);
    let body = ErrorBody {
        error: server_failed(id.as_deref()),
        request_id: id,
    };
    let json = serde_json::to_vec(&body).unwrap_or_default();
    Response::from_parts(parts, axum::body::Body::from(json))
}

impl ApiError {
    pub(crate) fn corrupt_row(field: &'static str, value: &str) -> Self {
        ApiError::CorruptRow {
            field,
            value: value.to_owned(),
        }
    }

    pub(crate) fn io(path: impl Into<PathBuf>) -> impl FnOnce(std::io::Error) -> ApiError {
        let path = path.into();
        move |source| ApiError::Io { path, source }
    }

    /// The status this error is answered with.
    pub fn status(&self) -> StatusCode {
        match self {
            ApiError::Store(e) => store_status(e),
            ApiError::NotFound(_) => StatusCode::NOT_FOUND,
            #[cfg(feature = "dashboard")]
            ApiError::Viz(touchline_viz::VizError::Store(e)) => store_status(e),
            #[cfg(feature = "dashboard")]
            ApiError::Viz(touchline_viz::VizError::NothingSelected { .. }) => StatusCode::NOT_FOUND,
            ApiError::Transform(e) => transform_status(e),
            ApiError::Unauthorized(_) => StatusCode::UNAUTHORIZED,
            ApiError::Forbidden(_) => StatusCode::FORBIDDEN,
            ApiError::BadRequest(_) => StatusCode::BAD_REQUEST,
            ApiError::Conflict(_) => StatusCode::CONFLICT,
            ApiError::Gone(_) => StatusCode::GONE,
            ApiError::TooMany(_) => StatusCode::TOO_MANY_REQUESTS,
            ApiError::TooLarge(_) => StatusCode::PAYLOAD_TOO_LARGE,
            ApiError::Unsupported(_) => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            ApiError::Unprocessable(_) => StatusCode::UNPROCESSABLE_ENTITY,
            _ => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }
}

fn store_status(e: &StoreError) -> StatusCode {
    match e {
        StoreError::VersionNotFound { .. }
        | StoreError::EpisodeNotFound { .. }
        // A deleted episode is not in the version read (earlier versions still have it).
        | StoreError::EpisodeDeleted { .. }
        | StoreError::FrameOutOfRange { .. }
        // An older version without the table (version 0 has none) holds no such episode.
        | StoreError::UnknownTable { .. } => StatusCode::NOT_FOUND,
        StoreError::InvalidValue { .. } => StatusCode::BAD_REQUEST,
        StoreError::NotAStore { .. } => StatusCode::SERVICE_UNAVAILABLE,
        _ => StatusCode::INTERNAL_SERVER_ERROR,
    }
}

/// A spec the sampler refuses (a bad value, episodes that cannot share a batch) is the
/// client's to fix: 422, wherever in an episode it was found.
fn transform_status(e: &TransformError) -> StatusCode {
    match e {
        // A spec that parsed (so the document's schemas allowed it) but whose values the
        // sampler refuses (`min_dt` past `max_dt`, fitted parameters of another width): the
        // request is well-formed, its content is not usable.
        TransformError::InvalidInput { .. } => StatusCode::UNPROCESSABLE_ENTITY,
        // Episodes the selection put together that cannot share a batch (mixed arm counts,
        // joint layouts, action spaces): a well-formed request the client must narrow.
        TransformError::EpisodeMismatch { .. } => StatusCode::UNPROCESSABLE_ENTITY,
        TransformError::InEpisode { source, .. } => transform_status(source),
        TransformError::Store(e) => store_status(e),
        _ => StatusCode::INTERNAL_SERVER_ERROR,
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let status = self.status();
        let line = touchline_store::error_line(&self);
        // A server error's cause names the server's paths and internals: it goes to the log
        // (inside the request's span, so with its id), the client gets the id. A peer's
        // answer relayed as it came (`Remote`) was already made so by that peer.
        if status.is_server_error() {
            tracing::error!(error = %line, "request failed");
            let body = ErrorBody {
                error: server_failed(None),
                request_id: None,
            };
            let mut response = (status, axum::Json(body)).into_response();
            response.extensions_mut().insert(HiddenCause);
            return response;
        }
        let mut response = (
            status,
            axum::Json(ErrorBody {
                error: line,
                request_id: None,
            }),
        )
            .into_response();
        if status == StatusCode::UNAUTHORIZED {
            response.headers_mut().insert(
                axum::http::header::WWW_AUTHENTICATE,
                axum::http::HeaderValue::from_static("Bearer realm=\"touchline\""),
            );
        }
        response
    }
}
