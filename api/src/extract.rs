//! The query, path and JSON extractors of every handler: axum's, with their rejections
//! answered like every other error (a JSON body with one sentence, documented as 400).

use axum::extract::{FromRequest, FromRequestParts, Request};
use axum::http::request::Parts;
use serde::de::DeserializeOwned;

use crate::error::ApiError;

/// `?a=b` parsed into `T`.
#[derive(Debug)]
pub(crate) struct Query<T>(pub(crate) T);

impl<T: DeserializeOwned, S: Send + Sync> FromRequestParts<S> for Query<T> {
    type Rejection = ApiError;
    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, ApiError> {
        axum::extract::Query::<T>::from_request_parts(parts, state)
            .await
            .map(|q| Query(q.0))
            .map_err(|e| ApiError::BadRequest(format!("query string: {}", e.body_text())))
    }
}

/// The path's parameters parsed into `T`.
#[derive(Debug)]
pub(crate) struct Path<T>(pub(crate) T);

impl<T: DeserializeOwned + Send, S: Send + Sync> FromRequestParts<S> for Path<T> {
    type Rejection = ApiError;
    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, ApiError> {
        axum::extract::Path::<T>::from_request_parts(parts, state)
            .await
            .map(|p| Path(p.0))
            .map_err(|e| ApiError::BadRequest(format!("path: {}", e.body_text())))
    }
}

/// A JSON body parsed into `T`.
#[derive(Debug)]
pub(crate) struct Json<T>(pub(crate) T);

impl<T: DeserializeOwned, S: Send + Sync> FromRequest<S> for Json<T> {
    type Rejection = ApiError;
    async fn from_request(request: Request, state: &S) -> Result<Self, ApiError> {
        match axum::Json::<T>::from_request(request, state).await {
            Ok(j) => Ok(Json(j.0)),
            Err(axum::extract::rejection::JsonRejection::MissingJsonContentType(_)) => Err(ApiError::Unsupported(
                "the body must be JSON with `Content-Type: application/json`".into(),
            )),
            Err(axum::extract::rejection::JsonRejection::BytesRejection(e)) => {
                Err(ApiError::TooLarge(format!("the body: {}", e.body_text())))
            }
            Err(e) => Err(ApiError::BadRequest(format!("the body: {}", e.body_text()))),
        }
    }
}

/// A page size: `default` when absent, refused outside `1..=max` (never silently clamped).
pub(crate) fn limit<T: Into<u64> + Copy>(asked: Option<T>, default: u64, max: u64) -> Result<u64, ApiError> {
    match asked.map(Into::into) {
        None => Ok(default),
        Some(n) if (1..=max).contains(&n) => Ok(n),
        Some(n) => Err(ApiError::BadRequest(format!("limit={n}: expected 1 to {max}"))),
    }
}
