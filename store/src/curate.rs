//! Selections of episodes (ids, systems, tasks, a `where` expression) and edits over them as
//! one commit: what `touchline episodes delete|restore|set|tag`, the export and the service's
//! edit routes share, so that each picks episodes the same way.

use serde::Serialize;

use crate::edits::EpisodeEdit;
use crate::error::{Result, StoreError};
use crate::query::EpisodeQuery;
use crate::records::EpisodeRecord;
use crate::store::{CommitOutcome, Store};

/// Which episodes of a version: all of them, narrowed by every filter given.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct EpisodeSelection {
    /// A `where` expression (docs/QUERY.md).
    pub query: Option<EpisodeQuery>,
    /// Only these systems (empty: any).
    pub systems: Vec<String>,
    /// Only these tasks (empty: any).
    pub tasks: Vec<String>,
    /// Only these episode ids (empty: any); each must be in the version.
    pub episodes: Vec<String>,
}

impl EpisodeSelection {
    /// Whether no filter is given (the selection is every episode).
    pub fn is_everything(&self) -> bool {
        self.query.is_none() && self.systems.is_empty() && self.tasks.is_empty() && self.episodes.is_empty()
    }

    /// The selection as command-line flags, for messages.
    pub fn describe(&self) -> String {
        let mut what = Vec::new();
        if let Some(q) = &self.query {
            what.push(format!("--where {:?}", q.text()));
        }
        for (flag, values) in [
            ("--system", &self.systems),
            ("--task", &self.tasks),
            ("--episodes", &self.episodes),
        ] {
            if !values.is_empty() {
                what.push(format!("{flag} {}", values.join(",")));
            }
        }
        if what.is_empty() {
            "(all episodes)".into()
        } else {
            what.join(" ")
        }
    }

    /// The episodes of `episodes` (a version's, `version`) it picks, in order. An id the
    /// version does not hold is [`StoreError::EpisodeNotFound`]; picking nothing is
    /// [`StoreError::EmptySelection`] (an export or an edit of nothing is a mistake).
    pub fn select<'a>(&self, episodes: &'a [EpisodeRecord], version: u64) -> Result<Vec<&'a EpisodeRecord>> {
        for id in &self.episodes {
            if !episodes.iter().any(|e| e.id.as_str() == id) {
                return Err(StoreError::EpisodeNotFound {
                    episode: id.clone(),
                    version,
                });
            }
        }
        let selected: Vec<&EpisodeRecord> = episodes
            .iter()
            .filter(|e| {
                self.query.as_ref().is_none_or(|q| q.matches(e))
                    && (self.systems.is_empty() || self.systems.iter().any(|s| s == e.system.as_str()))
                    && (self.tasks.is_empty() || self.tasks.contains(&e.task))
                    && (self.episodes.is_empty() || self.episodes.iter().any(|id| id == e.id.as_str()))
            })
            .collect();
        if selected.is_empty() {
            return Err(StoreError::EmptySelection {
                expression: self.describe(),
                version,
                episodes: episodes.len(),
            });
        }
        Ok(selected)
    }
}

/// An edit of a selection.
#[derive(Debug, Clone)]
pub struct EditRequest {
    /// The episodes (of the latest version; for a restore, of its deleted episodes).
    pub selection: EpisodeSelection,
    /// What to do to each.
    pub edit: EpisodeEdit,
    /// Why (kept in each episode's history and in `store log`).
    pub reason: Option<String>,
    /// Who (the CLI's user, the service token's name).
    pub author: Option<String>,
    /// Allows an edit of every episode (no filter), and a delete of all of them.
    pub all: bool,
    /// Reports what would change without committing.
    pub dry_run: bool,
}

/// What one episode's edit changes.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpisodeChange {
    /// The episode.
    pub episode: String,
    /// `field: before -> after`, one per changed field.
    pub changes: Vec<String>,
}

/// What an edit did (or, for a dry run, would do).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EditReport {
    /// The version the selection was made on.
    pub base_version: u64,
    /// The version the edit committed (none for a dry run or an edit that changed nothing).
    pub committed: Option<u64>,
    /// The command, as `store log` names it.
    pub edit: &'static str,
    /// Episodes the selection picked.
    pub selected: usize,
    /// The episodes it changes, with what changes (those it leaves as they are are omitted).
    pub changed: Vec<EpisodeChange>,
    /// The commit message.
    pub message: String,
    /// Whether this was a dry run.
    pub dry_run: bool,
    /// For a delete: the checkpoints and exports registered with the store that used the
    /// episodes it deletes (they keep what they were made from; the delete only says so).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub used_by: Vec<UsedBy>,
}

/// A registered checkpoint or export that used episodes an edit deletes.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct UsedBy {
    /// What it is.
    pub kind: crate::lineage::UseKind,
    /// Where it is.
    pub location: String,
    /// A word on it (`step 1200`).
    pub detail: Option<String>,
    /// The deleted episodes it used.
    pub episodes: Vec<String>,
}

/// Applies `request` to the latest version as one commit; nothing is committed for a dry
/// run or where no episode changes. Refused: an edit without a filter unless `all`, a delete
/// that leaves no episode unless `all`, an unknown id, an empty selection.
pub async fn edit_episodes(store: &Store, request: &EditRequest) -> Result<EditReport> {
    request.edit.check()?;
    let snapshot = store.snapshot(None).await?;
    let version = snapshot.version();
    let live = snapshot.episodes().await?;
    let pool = if request.edit == EpisodeEdit::Restore {
        // A purged episode has no row left to select: its id is refused by name first.
        for id in &request.selection.episodes {
            if let Some(purged) = crate::ids::EpisodeId::new(id.as_str())
                .ok()
                .and_then(|e| snapshot.curation(&e).and_then(|c| c.purged_in))
            {
                return Err(purged_refusal(version, id, purged));
            }
        }
        deleted_pool(&snapshot, request).await?
    } else {
        live.clone()
    };
    if request.selection.is_everything() && !request.all {
        return Err(refused(
            &request.edit,
            version,
            "the selection names no filter, so it is every episode: give --episodes, --system, --task or --where, or --all to mean all",
        ));
    }
    let selected = request.selection.select(&pool, version)?;
    if request.edit == EpisodeEdit::Restore {
        refuse_purged(&snapshot, &selected)?;
    }
    if request.edit == EpisodeEdit::Delete && selected.len() == live.len() && !request.all {
        return Err(refused(
            &request.edit,
            version,
            &format!(
                "it deletes every episode of version {version} ({}); pass --all to mean it",
                live.len()
            ),
        ));
    }
    let changed: Vec<EpisodeChange> = selected
        .iter()
        .filter_map(|record| {
            let curation = snapshot.curation(&record.id).cloned().unwrap_or_default();
            let changes = curation.describe(record, &request.edit);
            (!changes.is_empty()).then(|| EpisodeChange {
                episode: record.id.to_string(),
                changes,
            })
        })
        .collect();
    let message = commit_message(request, changed.len());
    let mut report = EditReport {
        base_version: version,
        committed: None,
        edit: request.edit.name(),
        selected: selected.len(),
        changed,
        message,
        dry_run: request.dry_run,
        used_by: Vec::new(),
    };
    if request.edit == EpisodeEdit::Delete && !report.changed.is_empty() {
        report.used_by = used_by(store, &report.changed).await?;
    }
    if request.dry_run || report.changed.is_empty() {
        return Ok(report);
    }
    let ids = report
        .changed
        .iter()
        .map(|c| crate::ids::EpisodeId::new(c.episode.as_str()))
        .collect::<Result<Vec<_>>>()?;
    let mut txn = store.begin().await?;
    txn.edit_episodes(
        ids,
        request.edit.clone(),
        request.author.clone(),
        request.reason.clone(),
    )?;
    if let CommitOutcome::Committed { version } = txn.commit(report.message.clone()).await? {
        report.committed = Some(version);
    }
    Ok(report)
}

/// The registered uses of the episodes in `changed`.
async fn used_by(store: &Store, changed: &[EpisodeChange]) -> Result<Vec<UsedBy>> {
    let mut found = Vec::new();
    for record in store.uses().await? {
        let episodes: Vec<String> = changed
            .iter()
            .filter(|c| record.lineage.episodes.iter().any(|e| e.as_str() == c.episode))
            .map(|c| c.episode.clone())
            .collect();
        if !episodes.is_empty() {
            found.push(UsedBy {
                kind: record.kind,
                location: record.location,
                detail: record.detail,
                episodes,
            });
        }
    }
    Ok(found)
}

/// The deleted episodes a restore selects among, as their other edits make them.
async fn deleted_pool(snapshot: &crate::store::Snapshot, request: &EditRequest) -> Result<Vec<EpisodeRecord>> {
    let mut deleted: Vec<EpisodeRecord> = snapshot
        .as_recorded()
        .episodes()
        .await?
        .into_iter()
        .filter(|e| snapshot.is_deleted(&e.id))
        .collect();
    for record in &mut deleted {
        if let Some(c) = snapshot.curation(&record.id) {
            c.apply(record);
        }
    }
    if deleted.is_empty() {
        return Err(StoreError::EmptySelection {
            expression: format!("{} among deleted episodes", request.selection.describe()),
            version: snapshot.version(),
            episodes: 0,
        });
    }
    Ok(deleted)
}

/// A restore of an episode whose rows compaction dropped is refused, naming it.
fn refuse_purged(snapshot: &crate::store::Snapshot, selected: &[&EpisodeRecord]) -> Result<()> {
    if let Some((record, purged)) = selected
        .iter()
        .find_map(|r| snapshot.curation(&r.id).and_then(|c| c.purged_in).map(|v| (r, v)))
    {
        return Err(purged_refusal(snapshot.version(), record.id.as_str(), purged));
    }
    Ok(())
}

fn purged_refusal(version: u64, episode: &str, purged: u64) -> StoreError {
    refused(
        &EpisodeEdit::Restore,
        version,
        &format!(
            "episode {episode}'s rows were removed by store compact in version {purged}: it can no longer be restored"
        ),
    )
}

fn refused(edit: &EpisodeEdit, version: u64, reason: &str) -> StoreError {
    StoreError::EditRefused {
        edit: edit.name(),
        version,
        reason: reason.to_owned(),
    }
}

/// `episodes delete: 3 episodes (--where "lost_fraction > 0.1"): tracker flew away`.
fn commit_message(request: &EditRequest, changed: usize) -> String {
    let what = match &request.edit {
        EpisodeEdit::SetTask { task } => format!(" = {task:?}"),
        EpisodeEdit::SetSystem { system } => format!(" = {system}"),
        EpisodeEdit::SetOperator { operator } => format!(" = {operator:?}"),
        EpisodeEdit::SetValid { valid, .. } => format!(" = {valid}"),
        EpisodeEdit::SetSuccess { success } => format!(" = {success:?}").to_lowercase(),
        EpisodeEdit::Tag { add, remove } => {
            let mut parts: Vec<String> = add.iter().map(|t| format!("+{}", t.as_str())).collect();
            parts.extend(remove.iter().map(|t| format!("-{}", t.as_str())));
            format!(" {}", parts.join(" "))
        }
        EpisodeEdit::Delete | EpisodeEdit::Restore | EpisodeEdit::Note { .. } => String::new(),
    };
    let mut message = format!(
        "episodes {}{what}: {changed} episode{} ({})",
        request.edit.name(),
        if changed == 1 { "" } else { "s" },
        request.selection.describe()
    );
    if let Some(reason) = &request.reason {
        message.push_str(": ");
        message.push_str(reason);
    }
    message
}
