//! Admin routes: tokens and the audit log.

use axum::Json;
use axum::extract::{Path as UrlPath, Query, State};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};

use crate::db::{AuditEntry, Role, TokenInfo};
use crate::error::{ApiError, ErrorBody, Result};
use crate::state::{Admin, Service};

/// A token to make.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub(crate) struct NewTokenBody {
    /// Its unique name.
    name: String,
    /// What it may do.
    role: Role,
}

/// A token made: the bearer token is shown this once.
#[derive(Debug, Serialize, ToSchema)]
pub(crate) struct NewTokenJson {
    name: String,
    role: Role,
    token: String,
}

/// Every token (never the tokens themselves).
#[utoipa::path(get, path = "/v1/tokens", tag = "admin",
    responses((status = 200, body = Vec<TokenInfo>), (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub(crate) async fn list_tokens(State(service): State<Service>, Admin(_caller): Admin) -> Result<Json<Vec<TokenInfo>>> {
    Ok(Json(service.0.db.tokens().await?))
}

/// Makes a token.
#[utoipa::path(post, path = "/v1/tokens", tag = "admin", request_body = NewTokenBody,
    responses((status = 201, body = NewTokenJson), (status = 400, body = ErrorBody), (status = 401, body = ErrorBody),
        (status = 403, body = ErrorBody), (status = 409, body = ErrorBody), (status = 413, body = ErrorBody),
        (status = 415, body = ErrorBody), (status = 422, body = ErrorBody)),
    security(("bearer" = [])))]
pub(crate) async fn create_token(
    State(service): State<Service>,
    Admin(caller): Admin,
    Json(body): Json<NewTokenBody>,
) -> Result<Response> {
    let made = service.0.db.create_token(&body.name, body.role).await;
    let result = made
        .as_ref()
        .map_or_else(|e| touchline_store::error_line(e), |_| "ok".to_owned());
    service
        .0
        .db
        .audit(
            &caller.name,
            "token.create",
            &format!("{} ({})", body.name, body.role),
            &result,
        )
        .await?;
    let made = made?;
    Ok((
        StatusCode::CREATED,
        Json(NewTokenJson {
            name: made.name,
            role: made.role,
            token: made.token,
        }),
    )
        .into_response())
}

/// Revokes a token.
#[utoipa::path(delete, path = "/v1/tokens/{name}", tag = "admin",
    params(("name" = String, Path, description = "The token's name")),
    responses((status = 204, description = "Revoked"), (status = 401, body = ErrorBody), (status = 403, body = ErrorBody),
        (status = 404, body = ErrorBody)),
    security(("bearer" = [])))]
pub(crate) async fn revoke_token(
    State(service): State<Service>,
    Admin(caller): Admin,
    UrlPath(name): UrlPath<String>,
) -> Result<StatusCode> {
    let revoked = service.0.db.revoke_token(&name).await?;
    let result = if revoked { "ok" } else { "no such live token" };
    service.0.db.audit(&caller.name, "token.revoke", &name, result).await?;
    if revoked {
        Ok(StatusCode::NO_CONTENT)
    } else {
        Err(ApiError::NotFound(format!("live token {name:?}")))
    }
}

/// How much of the audit log.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub(crate) struct AuditQuery {
    /// At most this many entries, newest first (default 100, at most 10000).
    limit: Option<u32>,
}

/// The audit log of every write: who, what, on what, when, and how it ended.
#[utoipa::path(get, path = "/v1/audit", tag = "admin", params(AuditQuery),
    responses((status = 200, body = Vec<AuditEntry>), (status = 400, body = ErrorBody), (status = 401, body = ErrorBody),
        (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub(crate) async fn audit(
    State(service): State<Service>,
    Admin(_caller): Admin,
    Query(q): Query<AuditQuery>,
) -> Result<Json<Vec<AuditEntry>>> {
    let limit = i64::from(q.limit.unwrap_or(100).clamp(1, 10_000));
    Ok(Json(service.0.db.audit_log(limit).await?))
}
