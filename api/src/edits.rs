//! Curation over HTTP (docs/CURATION.md): `PATCH /v1/episodes/{id}` edits one episode,
//! `POST /v1/episodes/edit` a selection, each edit one commit of the store, made the same
//! way as the CLI's (`touchline_store::edit_episodes`). Admins edit any episode; an uploader
//! only episodes that came from their own uploads (the sources their succeeded jobs
//! ingested). Every edit, refused or not, is in the audit log.

use std::collections::BTreeSet;

use axum::extract::State;
use serde::Deserialize;
use touchline_store::{EditReport, EditRequest, EpisodeEdit, EpisodeQuery, EpisodeSelection, StoreError};
use utoipa::ToSchema;

use crate::db::{Caller, Role};
use crate::error::{ApiError, ErrorBody, Result};
use crate::extract::{Json, Path as UrlPath};
use crate::state::{Service, Uploader};

/// One edit of one episode.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub(crate) struct EpisodePatch {
    /// The edit, as docs/CURATION.md lists them: `{"op": "delete"}`, `{"op": "set_task",
    /// "task": "..."}`, `{"op": "set_valid", "valid": false, "reason": "..."}`,
    /// `{"op": "tag", "add": ["week-50"]}`, ...
    #[schema(value_type = Object)]
    edit: serde_json::Value,
    /// Why (kept in the episode's history and in `store log`).
    reason: Option<String>,
    /// Report what would change; commit nothing.
    #[serde(default)]
    dry_run: bool,
}

/// One edit of every episode a selection picks.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub(crate) struct EditBody {
    /// Only these episode ids.
    #[serde(default)]
    episodes: Vec<String>,
    /// Only these systems.
    #[serde(default)]
    systems: Vec<String>,
    /// Only these tasks.
    #[serde(default)]
    tasks: Vec<String>,
    /// Only the episodes this expression picks (docs/QUERY.md).
    #[serde(default, rename = "where")]
    selection: Option<String>,
    /// The edit (see `PATCH /v1/episodes/{id}`).
    #[schema(value_type = Object)]
    edit: serde_json::Value,
    /// Why.
    reason: Option<String>,
    /// Allows an edit without a filter, and a delete of every episode.
    #[serde(default)]
    all: bool,
    /// Report what would change; commit nothing.
    #[serde(default)]
    dry_run: bool,
}

/// Edits one episode (admins; uploaders for the episodes of their own uploads).
#[utoipa::path(patch, path = "/v1/episodes/{id}", tag = "curation", request_body = EpisodePatch,
    params(("id" = String, Path, description = "The episode's id")),
    responses((status = 200, description = "What changed, and the version committed (none for a dry run or an edit that changed nothing)", body = Object),
        (status = 400, description = "A malformed body", body = ErrorBody), (status = 401, body = ErrorBody),
        (status = 403, description = "Not an admin, and not the episode's uploader", body = ErrorBody),
        (status = 404, description = "No such episode (for a restore: no such deleted episode)", body = ErrorBody),
        (status = 409, description = "The edit conflicts with the store (commits racing past the retries)", body = ErrorBody),
        (status = 413, description = "The body is larger than `max_json_bytes`", body = ErrorBody),
        (status = 415, description = "The body is not JSON", body = ErrorBody),
        (status = 422, description = "The edit is refused: a bad value, a missing reason", body = ErrorBody)),
    security(("bearer" = [])))]
pub(crate) async fn patch_episode(
    State(service): State<Service>,
    Uploader(caller): Uploader,
    UrlPath(id): UrlPath<String>,
    Json(patch): Json<EpisodePatch>,
) -> Result<axum::Json<EditReport>> {
    let request = EditRequest {
        selection: EpisodeSelection {
            episodes: vec![id],
            ..EpisodeSelection::default()
        },
        edit: parse_edit(patch.edit)?,
        reason: patch.reason,
        author: Some(caller.name.clone()),
        all: false,
        dry_run: patch.dry_run,
    };
    edit(&service, &caller, request).await.map(axum::Json)
}

/// Edits every episode a selection picks, as one commit (admins; uploaders for the episodes
/// of their own uploads).
#[utoipa::path(post, path = "/v1/episodes/edit", tag = "curation", request_body = EditBody,
    responses((status = 200, description = "What changed, and the version committed (none for a dry run or an edit that changed nothing)", body = Object),
        (status = 400, description = "A malformed body", body = ErrorBody), (status = 401, body = ErrorBody),
        (status = 403, description = "Not an admin, and not the uploader of every episode selected", body = ErrorBody),
        (status = 404, description = "An episode id the version does not hold", body = ErrorBody),
        (status = 409, description = "The edit conflicts with the store", body = ErrorBody),
        (status = 413, description = "The body is larger than `max_json_bytes`", body = ErrorBody),
        (status = 415, description = "The body is not JSON", body = ErrorBody),
        (status = 422, description = "The edit is refused: no filter without `all`, a delete of everything, an empty selection, a bad value", body = ErrorBody)),
    security(("bearer" = [])))]
pub(crate) async fn edit_selection(
    State(service): State<Service>,
    Uploader(caller): Uploader,
    Json(body): Json<EditBody>,
) -> Result<axum::Json<EditReport>> {
    let request = EditRequest {
        selection: EpisodeSelection {
            query: body
                .selection
                .as_deref()
                .map(EpisodeQuery::parse)
                .transpose()
                .map_err(|e| ApiError::Unprocessable(touchline_store::error_line(&e)))?,
            systems: body.systems,
            tasks: body.tasks,
            episodes: body.episodes,
        },
        edit: parse_edit(body.edit)?,
        reason: body.reason,
        author: Some(caller.name.clone()),
        all: body.all,
        dry_run: body.dry_run,
    };
    edit(&service, &caller, request).await.map(axum::Json)
}

async fn edit(service: &Service, caller: &Caller, mut request: EditRequest) -> Result<EditReport> {
    let target = request.selection.describe();
    let outcome = async {
        if caller.role != Role::Admin {
            // The selection first, as a dry run: every episode it changes must be the caller's.
            let planned = touchline_store::edit_episodes(
                &service.0.store,
                &EditRequest {
                    dry_run: true,
                    ..request.clone()
                },
            )
            .await
            .map_err(refusal)?;
            if planned.changed.is_empty() {
                return Ok(planned);
            }
            let own = service.0.db.uploaded_sources(&caller.name).await?;
            let snapshot = service
                .0
                .store
                .snapshot(Some(planned.base_version))
                .await?
                .as_recorded();
            let episodes = snapshot.episodes().await?;
            let planned_ids: BTreeSet<&str> = planned.changed.iter().map(|c| c.episode.as_str()).collect();
            if let Some(foreign) = episodes
                .iter()
                .find(|e| planned_ids.contains(e.id.as_str()) && !own.contains(&e.source_sha256))
            {
                return Err(ApiError::Forbidden(format!(
                    "episode {} did not come from an upload of {:?}: only an admin or its uploader may edit it",
                    foreign.id, caller.name
                )));
            }
            if request.dry_run {
                return Ok(planned);
            }
            // Exactly the episodes checked.
            request.selection.episodes = planned.changed.iter().map(|c| c.episode.clone()).collect();
        }
        touchline_store::edit_episodes(&service.0.store, &request)
            .await
            .map_err(refusal)
    }
    .await;
    let result = match &outcome {
        Ok(report) => match report.committed {
            Some(version) => format!("version {version}: {}", report.message),
            None => format!("no commit ({} changes)", report.changed.len()),
        },
        Err(e) => format!("refused: {e}"),
    };
    let action = format!("episodes.{}", request.edit.name().replace(' ', "_"));
    let _ = service.0.db.audit(&caller.name, &action, &target, &result).await;
    outcome
}

/// The edit of a body: a JSON document the schema allows (any object) but that names no
/// edit this service knows is refused as such (422), not as a malformed body.
fn parse_edit(value: serde_json::Value) -> Result<EpisodeEdit> {
    serde_json::from_value(value).map_err(|e| {
        ApiError::Unprocessable(format!(
            "edit: {e}; expected one of delete, restore, set_task, set_system, set_operator, set_valid, set_success, tag, note as \"op\" (docs/CURATION.md)"
        ))
    })
}

/// The statuses of the refusals a caller can act on.
fn refusal(e: StoreError) -> ApiError {
    match e {
        StoreError::EditRefused { .. } | StoreError::EmptySelection { .. } | StoreError::InvalidValue { .. } => {
            ApiError::Unprocessable(touchline_store::error_line(&e))
        }
        StoreError::CommitConflict { .. } => ApiError::Conflict(touchline_store::error_line(&e)),
        other => ApiError::Store(other),
    }
}

/// Where an episode came from and what used it.
#[utoipa::path(get, path = "/v1/episodes/{id}/lineage", tag = "curation",
    params(("id" = String, Path, description = "The episode's id"), crate::reads::VersionQuery),
    responses(
        (status = 200, description = "The episode's source (its upload, uploader and sha256), its edit history and tags, and the checkpoints and exports registered with the store that used it (`used_by`, each with the count of episodes it used)", body = Object),
        (status = 400, description = "A malformed parameter", body = ErrorBody), (status = 401, body = ErrorBody),
        (status = 404, description = "No such episode in that version (a deleted one has its lineage)", body = ErrorBody)),
    security(("bearer" = [])))]
pub(crate) async fn episode_lineage(
    State(service): State<Service>,
    crate::state::Reader(_caller): crate::state::Reader,
    UrlPath(id): UrlPath<String>,
    crate::extract::Query(q): crate::extract::Query<crate::reads::VersionQuery>,
) -> Result<axum::Json<serde_json::Value>> {
    let snapshot = crate::reads::snapshot(&service, q.version).await?;
    let episode = crate::reads::episode_id(&id)?;
    let lineage = snapshot.lineage(&episode).await?;
    let curation = snapshot.curation(&episode);
    // A use's episode list can be a whole store's: the count says enough here.
    let used_by: Vec<serde_json::Value> = lineage
        .used_by
        .iter()
        .map(|u| {
            serde_json::json!({
                "id": u.id, "kind": u.kind, "location": u.location, "detail": u.detail,
                "registered_at": u.registered_at, "store": u.lineage.store, "version": u.lineage.version,
                "episodes": u.lineage.episodes.len(), "spec_sha256": u.lineage.spec_sha256,
            })
        })
        .collect();
    Ok(axum::Json(serde_json::json!({
        "episode": lineage.episode,
        "version": lineage.version,
        "deleted": lineage.deleted,
        "source": lineage.source,
        "tags": curation.map(|c| c.tags.clone()).unwrap_or_default(),
        "history": curation.map(|c| c.history.clone()).unwrap_or_default(),
        "used_by": used_by,
    })))
}
