//! Admin routes: tokens and the audit log.

use axum::extract::State;

use crate::extract::{Json, Path as UrlPath, Query};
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
    /// Its unique name: 1 to 128 printable ASCII characters, no spaces.
    #[schema(min_length = 1, max_length = 128, pattern = "^[!-~]+$")]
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
    responses((status = 400, description = "A malformed parameter or body", body = ErrorBody), (status = 200, body = Vec<TokenInfo>), (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub(crate) async fn list_tokens(
    State(service): State<Service>,
    Admin(_caller): Admin,
) -> Result<axum::Json<Vec<TokenInfo>>> {
    Ok(axum::Json(service.0.db.tokens().await?))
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
        axum::Json(NewTokenJson {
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
    responses((status = 400, description = "A malformed parameter or body", body = ErrorBody), (status = 204, description = "Revoked"), (status = 401, body = ErrorBody), (status = 403, body = ErrorBody),
        (status = 404, body = ErrorBody), (status = 409, description = "The token making the request", body = ErrorBody)),
    security(("bearer" = [])))]
pub(crate) async fn revoke_token(
    State(service): State<Service>,
    Admin(caller): Admin,
    UrlPath(name): UrlPath<String>,
) -> Result<StatusCode> {
    if name == caller.name {
        // An admin revoking the token in hand would lock themselves out mid-request.
        return Err(ApiError::Conflict(format!(
            "token {name:?} is the one making this request; revoke it with another admin token or `touchline token revoke`"
        )));
    }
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
    /// At most this many entries, newest first (default 100).
    #[param(minimum = 1, maximum = 10000)]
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
) -> Result<axum::Json<Vec<AuditEntry>>> {
    let limit = crate::extract::limit(q.limit, 100, 10_000)? as i64;
    Ok(axum::Json(service.0.db.audit_log(limit).await?))
}
