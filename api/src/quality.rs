//! `GET /v1/quality`: the quality aggregate per collection system and task (feature
//! `quality`, which brings touchline-analytics and polars).

use axum::Json;
use axum::extract::State;
use serde::Deserialize;
use utoipa::IntoParams;

use crate::error::{ApiError, ErrorBody, Result};
use crate::extract::Query;
use crate::state::{Reader, Service};

/// How to group the quality table.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub(crate) struct QualityQuery {
    /// The store version (default: the latest).
    #[param(minimum = 0, maximum = 9007199254740991.0)]
    version: Option<u64>,
    /// `system`, `task`, `system_and_task`, `operator` or `system_and_operator` (default
    /// `system`).
    #[param(inline)]
    by: Option<touchline_analytics::GroupBy>,
}

/// Quality aggregates per collection system and task (the paper's comparison table; metric
/// definitions in docs/METRICS.md). Metrics the version lacks are computed, not stored.
#[utoipa::path(get, path = "/v1/quality", tag = "reads", params(QualityQuery),
    responses((status = 200, body = Object), (status = 400, body = ErrorBody), (status = 401, body = ErrorBody),
        (status = 404, body = ErrorBody)),
    security(("bearer" = [])))]
pub(crate) async fn quality(
    State(service): State<Service>,
    Reader(_caller): Reader,
    Query(q): Query<QualityQuery>,
) -> Result<Json<serde_json::Value>> {
    let version = match q.version {
        Some(v) => v,
        None => service.0.store.latest_version().await?,
    };
    // A read never commits: the version is always given.
    let run = touchline_transforms::quality_metrics(
        &service.0.store,
        &touchline_transforms::QualityOptions {
            version: Some(version),
            ..Default::default()
        },
    )
    .await?;
    let by = q.by.unwrap_or(touchline_analytics::GroupBy::System);
    let ratings = service.0.store.snapshot(Some(run.version)).await?.operator_ratings()?;
    // polars' aggregate is CPU work: a CPU task, off the threads that serve requests.
    let (version, groups) = touchline_store::spawn_cpu("the quality aggregate", move || {
        touchline_analytics::aggregate(&run, by).map(|mut groups| {
            touchline_analytics::add_ratings(&mut groups, &ratings);
            (run.version, groups)
        })
    })
    .await?
    .map_err(|e| ApiError::BadRequest(format!("quality aggregate: {}", touchline_store::error_line(&e))))?;
    Ok(Json(
        serde_json::json!({"version": version, "by": by, "groups": groups}),
    ))
}

/// The quality route's part of the OpenAPI document.
#[derive(utoipa::OpenApi)]
#[openapi(paths(quality))]
pub(crate) struct QualityDoc;
