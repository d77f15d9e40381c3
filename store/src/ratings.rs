//! Operators' ratings of the collection systems (the paper's user study: "Satisfaction",
//! each volunteer's subjective usability rating of a system, 0 to 10), recorded as a commit
//! beside the episodes: the version's `operator_ratings` attachment, one rating per operator
//! per system, the latest winning. Concurrent raters never lose each other's rating: each
//! rating is merged into the attachment of whichever version its commit lands on.

use std::collections::BTreeMap;

use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};

use crate::error::{Result, StoreError};
use crate::ids::CollectionSystem;
use crate::store::{CommitOutcome, Snapshot, Store};

/// The attachment's name.
pub const RATINGS_ATTACHMENT: &str = "operator_ratings";

/// The highest rating (the study's scale: 0 to 10).
pub const MAX_SATISFACTION: f64 = 10.0;

/// One operator's rating of one system.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OperatorRating {
    /// Satisfaction, 0 to 10.
    pub satisfaction: f64,
    /// When it was recorded.
    pub at: DateTime<Utc>,
    /// Who recorded it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub author: Option<String>,
    /// A remark.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub note: Option<String>,
}

/// Every rating of a version: operator, then system.
pub type OperatorRatings = BTreeMap<String, BTreeMap<String, OperatorRating>>;

fn invalid(field: &'static str, expected: &str, got: impl ToString) -> StoreError {
    StoreError::InvalidValue {
        field,
        expected: expected.into(),
        got: got.to_string(),
    }
}

/// Records `operator`'s rating of `system` as one commit; returns its version.
pub async fn rate_operator(
    store: &Store,
    operator: &str,
    system: CollectionSystem,
    satisfaction: f64,
    author: Option<String>,
    note: Option<String>,
) -> Result<u64> {
    let has_control = operator.chars().any(char::is_control);
    let operator = operator.trim();
    if operator.is_empty() || operator.chars().count() > 128 || has_control {
        return Err(invalid(
            "operator",
            "one line of 1 to 128 printable characters",
            operator,
        ));
    }
    if !(0.0..=MAX_SATISFACTION).contains(&satisfaction) {
        return Err(invalid("satisfaction", "a rating from 0 to 10", satisfaction));
    }
    let rating = OperatorRating {
        satisfaction,
        at: Utc::now(),
        author,
        note: note.filter(|n| !n.trim().is_empty()),
    };
    let value = serde_json::to_value(&rating).map_err(|e| invalid("rating", "serialisable", e))?;
    let mut txn = store.begin().await?;
    txn.merge_attachment(
        RATINGS_ATTACHMENT,
        [operator.to_owned(), system.as_str().to_owned()],
        value,
    );
    let message = format!("rate {operator:?} on {system}: satisfaction {satisfaction}");
    match txn.commit(message).await? {
        CommitOutcome::Committed { version } | CommitOutcome::AlreadyPresent { version, .. } => Ok(version),
    }
}

impl Snapshot {
    /// The operators' ratings of this version (none recorded: empty).
    pub fn operator_ratings(&self) -> Result<OperatorRatings> {
        match self.manifest().attachments.get(RATINGS_ATTACHMENT) {
            None => Ok(OperatorRatings::new()),
            Some(value) => serde_json::from_value(value.clone()).map_err(|e| StoreError::ManifestParse {
                path: crate::manifest::manifest_path(self.version()),
                reason: format!("attachment {RATINGS_ATTACHMENT}: {e}"),
            }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ratings_round_trip_through_the_attachments_json() {
        let rating = OperatorRating {
            satisfaction: 9.6,
            at: Utc::now(),
            author: Some("ana".into()),
            note: None,
        };
        let json = serde_json::json!({"Ada": {"tacumi": rating}});
        let back: OperatorRatings = serde_json::from_value(json).unwrap();
        assert_eq!(back["Ada"]["tacumi"], rating);
    }
}
