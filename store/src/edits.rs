//! Curation: edits of stored episodes (delete, restore, relabel, mark invalid, tag), each
//! one commit that rewrites no data file. A version's manifest holds, per edited episode,
//! the state its edits add up to ([`EpisodeCuration`]: a tombstone, the fields set, the tags,
//! the edit history); every read through a [`crate::Snapshot`] applies it, so the episodes
//! table keeps the values as ingested and every earlier version reads as it was.

use std::collections::BTreeSet;

use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};

use crate::error::{Result, StoreError};
use crate::ids::CollectionSystem;
use crate::records::EpisodeRecord;

/// Whether an attempt succeeded, as an edit sets it (`unknown` clears a recorded value).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    /// The attempt succeeded.
    Success,
    /// It failed (kept, and counted as an attempt).
    Failure,
    /// Not known.
    Unknown,
}

impl Outcome {
    fn as_option(self) -> Option<bool> {
        match self {
            Outcome::Success => Some(true),
            Outcome::Failure => Some(false),
            Outcome::Unknown => None,
        }
    }
}

impl std::str::FromStr for Outcome {
    type Err = StoreError;

    fn from_str(text: &str) -> Result<Self> {
        match text {
            "success" | "true" | "yes" => Ok(Outcome::Success),
            "failure" | "false" | "no" => Ok(Outcome::Failure),
            "unknown" => Ok(Outcome::Unknown),
            other => Err(StoreError::InvalidValue {
                field: "success",
                expected: "success, failure or unknown".into(),
                got: format!("{other:?}"),
            }),
        }
    }
}

/// A tag: 1-64 characters of `a-z A-Z 0-9 - _ . :` (`week-50`, `tracker:flew`), so that a
/// selection names it without quoting surprises.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub struct Tag(String);

impl Tag {
    /// Parses a tag name.
    pub fn new(raw: &str) -> Result<Self> {
        let ok = (1..=64).contains(&raw.len())
            && raw
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.' | ':'));
        if !ok {
            return Err(StoreError::InvalidValue {
                field: "tag",
                expected: "1-64 characters of a-z, A-Z, 0-9, '-', '_', '.', ':'".into(),
                got: format!("{raw:?}"),
            });
        }
        Ok(Tag(raw.to_owned()))
    }

    /// The tag's name.
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl TryFrom<String> for Tag {
    type Error = StoreError;

    fn try_from(raw: String) -> Result<Self> {
        Tag::new(&raw)
    }
}

impl From<Tag> for String {
    fn from(tag: Tag) -> String {
        tag.0
    }
}

impl std::str::FromStr for Tag {
    type Err = StoreError;

    fn from_str(raw: &str) -> Result<Self> {
        Tag::new(raw)
    }
}

/// One edit, applied to each episode of a selection.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "op", rename_all = "snake_case")]
pub enum EpisodeEdit {
    /// A tombstone: every reader leaves the episode out; its rows stay in their files.
    Delete,
    /// Lifts the tombstone.
    Restore,
    /// Relabels the task.
    SetTask {
        /// The new label.
        task: String,
    },
    /// Files the episode under another system.
    SetSystem {
        /// The system.
        system: CollectionSystem,
    },
    /// Who collected it.
    SetOperator {
        /// The operator's name.
        operator: String,
    },
    /// Marks the episode valid or invalid (an invalid one needs a reason).
    SetValid {
        /// Valid or not.
        valid: bool,
        /// Why invalid.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        reason: Option<String>,
    },
    /// Whether the attempt succeeded.
    SetSuccess {
        /// The outcome.
        success: Outcome,
    },
    /// Adds and removes tags.
    Tag {
        /// Tags added.
        #[serde(default, skip_serializing_if = "Vec::is_empty")]
        add: Vec<Tag>,
        /// Tags removed.
        #[serde(default, skip_serializing_if = "Vec::is_empty")]
        remove: Vec<Tag>,
    },
    /// A free-text note (empty: removes it).
    Note {
        /// The note.
        note: String,
    },
}

impl EpisodeEdit {
    /// Checks what a parsed edit cannot say by its type: a task or operator that is empty,
    /// an invalid mark without a reason, a tag edit that does nothing.
    pub fn check(&self) -> Result<()> {
        let bad = |field: &'static str, expected: &str, got: &str| {
            Err(StoreError::InvalidValue {
                field,
                expected: expected.into(),
                got: got.into(),
            })
        };
        match self {
            EpisodeEdit::SetTask { task } if task.trim().is_empty() => bad("task", "a task label", "an empty one"),
            EpisodeEdit::SetOperator { operator } if operator.trim().is_empty() => {
                bad("operator", "an operator's name", "an empty one")
            }
            EpisodeEdit::SetValid { valid: false, reason } if reason.as_deref().is_none_or(|r| r.trim().is_empty()) => {
                bad("reason", "why the episode is invalid (--reason)", "none")
            }
            EpisodeEdit::Tag { add, remove } if add.is_empty() && remove.is_empty() => {
                bad("tags", "at least one tag to add or remove", "none")
            }
            _ => Ok(()),
        }
    }

    /// The command's name, as `store log` shows it.
    pub fn name(&self) -> &'static str {
        match self {
            EpisodeEdit::Delete => "delete",
            EpisodeEdit::Restore => "restore",
            EpisodeEdit::SetTask { .. } => "set task",
            EpisodeEdit::SetSystem { .. } => "set system",
            EpisodeEdit::SetOperator { .. } => "set operator",
            EpisodeEdit::SetValid { .. } => "set valid",
            EpisodeEdit::SetSuccess { .. } => "set success",
            EpisodeEdit::Tag { .. } => "tag",
            EpisodeEdit::Note { .. } => "note",
        }
    }
}

/// One entry of an episode's edit history.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct EditEntry {
    /// The version the edit committed.
    pub version: u64,
    /// When.
    pub at: DateTime<Utc>,
    /// Who (the CLI's user, the service token's name).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub author: Option<String>,
    /// Why, as given.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
    /// What.
    pub edit: EpisodeEdit,
}

/// What the edits of one episode add up to in a version: every field an edit set (`None`:
/// as ingested), its tags and its history, oldest first.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct EpisodeCuration {
    /// A tombstone.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub deleted: bool,
    /// The task label set.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub task: Option<String>,
    /// The system set.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub system: Option<CollectionSystem>,
    /// The operator set.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub operator: Option<String>,
    /// Validity set: valid, and the reason where invalid.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub valid: Option<(bool, Option<String>)>,
    /// The outcome set.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub success: Option<Outcome>,
    /// Tags.
    #[serde(default, skip_serializing_if = "BTreeSet::is_empty")]
    pub tags: BTreeSet<Tag>,
    /// The note.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub note: Option<String>,
    /// Every edit, oldest first.
    #[serde(default)]
    pub history: Vec<EditEntry>,
    /// The version whose compaction dropped rows of this deleted episode (`store compact`):
    /// it can no longer be restored.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub purged_in: Option<u64>,
}

impl EpisodeCuration {
    /// Applies `entry`'s edit; whether it changed anything (a delete of a deleted episode,
    /// a tag it already has, do not).
    pub fn record(&mut self, entry: EditEntry) -> bool {
        let before = self.clone();
        match &entry.edit {
            EpisodeEdit::Delete => self.deleted = true,
            EpisodeEdit::Restore => self.deleted = false,
            EpisodeEdit::SetTask { task } => self.task = Some(task.clone()),
            EpisodeEdit::SetSystem { system } => self.system = Some(*system),
            EpisodeEdit::SetOperator { operator } => self.operator = Some(operator.clone()),
            EpisodeEdit::SetValid { valid, reason } => {
                self.valid = Some((*valid, if *valid { None } else { reason.clone() }));
            }
            EpisodeEdit::SetSuccess { success } => self.success = Some(*success),
            EpisodeEdit::Tag { add, remove } => {
                self.tags.extend(add.iter().cloned());
                for tag in remove {
                    self.tags.remove(tag);
                }
            }
            EpisodeEdit::Note { note } => self.note = (!note.is_empty()).then(|| note.clone()),
        }
        let changed = self.state_differs(&before);
        if changed {
            self.history.push(entry);
        }
        changed
    }

    fn state_differs(&self, other: &EpisodeCuration) -> bool {
        (
            self.deleted,
            &self.task,
            &self.system,
            &self.operator,
            &self.valid,
            &self.success,
            &self.tags,
            &self.note,
        ) != (
            other.deleted,
            &other.task,
            &other.system,
            &other.operator,
            &other.valid,
            &other.success,
            &other.tags,
            &other.note,
        )
    }

    /// The episode as its edits make it (`record` as ingested).
    pub fn apply(&self, record: &mut EpisodeRecord) {
        if let Some(task) = &self.task {
            record.task.clone_from(task);
        }
        if let Some(system) = &self.system {
            record.system = *system;
        }
        if let Some(operator) = &self.operator {
            record.operator = Some(operator.clone());
        }
        if let Some((valid, reason)) = &self.valid {
            record.valid = *valid;
            record.invalid_reason.clone_from(reason);
        }
        if let Some(success) = self.success {
            record.success = success.as_option();
        }
        record.tags = self.tags.iter().map(|t| t.as_str().to_owned()).collect();
    }

    /// The changes `edit` would make to `record` (as the snapshot shows it), one line each,
    /// `field: before -> after`: what `--dry-run` prints. Empty where it changes nothing.
    pub fn describe(&self, record: &EpisodeRecord, edit: &EpisodeEdit) -> Vec<String> {
        let mut after = self.clone();
        let probe = EditEntry {
            version: 0,
            at: DateTime::<Utc>::MIN_UTC,
            author: None,
            reason: None,
            edit: edit.clone(),
        };
        if !after.record(probe) {
            return Vec::new();
        }
        let mut new = record.clone();
        after.apply(&mut new);
        let mut out = Vec::new();
        if self.deleted != after.deleted {
            out.push(if after.deleted { "deleted" } else { "restored" }.to_owned());
        }
        let mut field = |name: &str, a: String, b: String| {
            if a != b {
                out.push(format!("{name}: {a} -> {b}"));
            }
        };
        field("task", record.task.clone(), new.task.clone());
        field("system", record.system.to_string(), new.system.to_string());
        field(
            "operator",
            format!("{:?}", record.operator),
            format!("{:?}", new.operator),
        );
        field("valid", record.valid.to_string(), new.valid.to_string());
        field(
            "invalid_reason",
            format!("{:?}", record.invalid_reason),
            format!("{:?}", new.invalid_reason),
        );
        field("success", format!("{:?}", record.success), format!("{:?}", new.success));
        field("tags", format!("{:?}", record.tags), format!("{:?}", new.tags));
        field("note", format!("{:?}", self.note), format!("{:?}", after.note));
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn entry(version: u64, edit: EpisodeEdit) -> EditEntry {
        EditEntry {
            version,
            at: Utc::now(),
            author: Some("ana".into()),
            reason: Some("because".into()),
            edit,
        }
    }

    fn tag(name: &str) -> Tag {
        Tag::new(name).unwrap()
    }

    #[test]
    fn edits_add_up_and_only_changes_enter_the_history() {
        let mut c = EpisodeCuration::default();
        assert!(c.record(entry(1, EpisodeEdit::Delete)));
        assert!(
            !c.record(entry(2, EpisodeEdit::Delete)),
            "a second delete changes nothing"
        );
        assert!(c.record(entry(3, EpisodeEdit::Restore)));
        assert!(c.record(entry(
            4,
            EpisodeEdit::Tag {
                add: vec![tag("week-50"), tag("a")],
                remove: vec![]
            }
        )));
        assert!(!c.record(entry(
            5,
            EpisodeEdit::Tag {
                add: vec![tag("a")],
                remove: vec![tag("absent")]
            }
        )));
        assert!(c.record(entry(
            6,
            EpisodeEdit::SetValid {
                valid: false,
                reason: Some("tracker flew away".into())
            }
        )));
        assert!(!c.deleted);
        assert_eq!(c.tags, [tag("a"), tag("week-50")].into_iter().collect());
        assert_eq!(
            c.history.iter().map(|e| e.version).collect::<Vec<_>>(),
            vec![1, 3, 4, 6]
        );
        // A mark valid again drops the reason.
        c.record(entry(
            7,
            EpisodeEdit::SetValid {
                valid: true,
                reason: Some("ignored".into()),
            },
        ));
        assert_eq!(c.valid, Some((true, None)));
    }

    #[test]
    fn bad_edits_and_tags_are_refused_naming_the_field() {
        for (edit, field) in [
            (EpisodeEdit::SetTask { task: " ".into() }, "task"),
            (
                EpisodeEdit::SetValid {
                    valid: false,
                    reason: None,
                },
                "reason",
            ),
            (
                EpisodeEdit::Tag {
                    add: vec![],
                    remove: vec![],
                },
                "tags",
            ),
        ] {
            match edit.check() {
                Err(StoreError::InvalidValue { field: got, .. }) => assert_eq!(got, field),
                other => panic!("{edit:?}: {other:?}"),
            }
        }
        assert!(Tag::new("week 50").is_err());
        assert!(Tag::new("").is_err());
        assert!(serde_json::from_str::<Tag>("\"a b\"").is_err());
        assert_eq!("failure".parse::<Outcome>().unwrap(), Outcome::Failure);
        assert!("maybe".parse::<Outcome>().is_err());
    }

    #[test]
    fn the_state_survives_its_json_and_omits_what_is_unset() {
        let mut c = EpisodeCuration::default();
        c.record(entry(
            2,
            EpisodeEdit::SetSystem {
                system: CollectionSystem::SlamUmi,
            },
        ));
        c.record(entry(
            3,
            EpisodeEdit::SetSuccess {
                success: Outcome::Unknown,
            },
        ));
        let json = serde_json::to_value(&c).unwrap();
        assert_eq!(json["system"], "slam-umi");
        assert!(json.get("deleted").is_none() && json.get("task").is_none(), "{json}");
        assert_eq!(json["history"][0]["edit"]["op"], "set_system");
        let back: EpisodeCuration = serde_json::from_value(json).unwrap();
        assert_eq!(back, c);
    }
}
