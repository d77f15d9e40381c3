//! Retention: how long a version that later commits replaced stays readable. `gc` with a
//! retention marks the versions older than it as expired (`_versions/_expired`, written
//! before any file is removed) and may then remove the files only they reference; reads of
//! an expired version are refused naming the retention, `store log` marks them, `verify`
//! checks the versions still retained.

use std::time::Duration;

use chrono::{DateTime, Utc};
use object_store::path::Path as ObjectPath;
use object_store::{ObjectStoreExt as _, PutPayload};
use serde::{Deserialize, Serialize};

use crate::error::{Result, StoreError};
use crate::store::Store;

/// Where the expiry is noted.
pub const EXPIRED_MARKER: &str = "_versions/_expired";

/// The documented default: versions stay readable 30 days after a later commit replaced them.
pub const DEFAULT_RETENTION: Duration = Duration::from_secs(30 * 24 * 3600);

/// The versions gc has let go: every version before `before`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Expiry {
    /// Versions below this one are expired (their data may be gone).
    pub before: u64,
    /// When gc decided it.
    pub at: DateTime<Utc>,
    /// The retention it applied, in seconds.
    pub retention_s: u64,
}

impl Store {
    /// The store's expiry, if a gc with a retention has let versions go.
    pub async fn expiry(&self) -> Result<Option<Expiry>> {
        let bytes = match self.objects().get(&ObjectPath::from(EXPIRED_MARKER)).await {
            Ok(result) => result
                .bytes()
                .await
                .map_err(|e| StoreError::object_store(EXPIRED_MARKER, e))?,
            Err(object_store::Error::NotFound { .. }) => return Ok(None),
            Err(e) => return Err(StoreError::object_store(EXPIRED_MARKER, e)),
        };
        serde_json::from_slice(&bytes)
            .map(Some)
            .map_err(|e| StoreError::ManifestParse {
                path: EXPIRED_MARKER.into(),
                reason: format!("the expiry marker: {e}"),
            })
    }

    /// Refuses an expired `version`.
    pub(crate) async fn check_retained(&self, version: u64) -> Result<()> {
        match self.expiry().await? {
            Some(expiry) if version < expiry.before => Err(StoreError::VersionExpired {
                version,
                before: expiry.before,
                at: expiry.at.to_rfc3339(),
                retention_days: expiry.retention_s as f64 / 86_400.0,
            }),
            _ => Ok(()),
        }
    }

    /// Notes that versions before `expiry.before` are expired (only ever forward).
    pub(crate) async fn set_expiry(&self, expiry: &Expiry) -> Result<()> {
        let json = serde_json::to_vec(expiry).map_err(|e| StoreError::ManifestParse {
            path: EXPIRED_MARKER.into(),
            reason: e.to_string(),
        })?;
        self.objects()
            .put(&ObjectPath::from(EXPIRED_MARKER), PutPayload::from(json))
            .await
            .map_err(|e| StoreError::object_store(EXPIRED_MARKER, e))?;
        Ok(())
    }
}

/// The first version to retain among `versions` (ascending, with each one's commit time):
/// the latest always, and every version whose successor was committed less than `retention`
/// before `now`; every version before it has been replaced for longer.
pub(crate) fn first_retained(versions: &[(u64, DateTime<Utc>)], retention: Duration, now: DateTime<Utc>) -> u64 {
    let cutoff = now - chrono::Duration::from_std(retention).unwrap_or(chrono::Duration::MAX);
    let mut first = versions.last().map_or(0, |(v, _)| *v);
    // Walking back from the newest: a version stays while the one after it is recent.
    for pair in versions.windows(2).rev() {
        let (Some((v, _)), Some((_, next_at))) = (pair.first(), pair.get(1)) else {
            break;
        };
        if *next_at < cutoff {
            break;
        }
        first = *v;
    }
    first
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn versions_replaced_longer_ago_than_the_retention_expire_and_the_latest_never() {
        let now = Utc::now();
        let day = chrono::Duration::days(1);
        let at = |days_ago: i64| now - day * i32::try_from(days_ago).unwrap();
        let versions = [(0, at(100)), (1, at(90)), (2, at(40)), (3, at(20)), (4, at(1))];
        let thirty = Duration::from_secs(30 * 86_400);
        // 2 was replaced by 3, 20 days ago: kept; 1 by 2, 40 days ago: expired.
        assert_eq!(first_retained(&versions, thirty, now), 2);
        assert_eq!(first_retained(&versions, Duration::from_secs(86_400 * 1000), now), 0);
        assert_eq!(first_retained(&versions, Duration::ZERO, now), 4, "the latest stays");
        assert_eq!(first_retained(&versions[..1], Duration::ZERO, now), 0);
        assert_eq!(first_retained(&[], thirty, now), 0);
    }
}
