//! The recording and the dashboard as files (what `touchline viz -o`, `touchline dashboard`
//! and the demo write): parent directories created, the CPU work on the CPU pool.

use std::path::Path;

use touchline_store::{Snapshot, Store};

use crate::dashboard::{dashboard_data, dashboard_html};
use crate::error::{Result, VizError};
use crate::recording::{RecordingSummary, save_rrd};
use crate::views::{EpisodeView, Selection, load_views};

/// Writes the recording of `selection` in `snapshot` to `out` (`.rrd`).
pub async fn write_recording(snapshot: &Snapshot, selection: &Selection, out: &Path) -> Result<RecordingSummary> {
    let views = load_views(snapshot, selection, &Default::default()).await?;
    save_views(views, out).await
}

/// Writes episode views already loaded (scored in memory, say) to `out` (`.rrd`).
pub async fn save_views(views: Vec<EpisodeView>, out: &Path) -> Result<RecordingSummary> {
    create_parent(out)?;
    let path = out.to_owned();
    touchline_store::spawn_cpu("writing a recording", move || save_rrd(&path, &views)).await?
}

/// Writes the dashboard of `version` (default: the latest) to `out` as one self-contained
/// page; `recording`, where given, is linked from each episode's drill-down (`{id}` replaced).
pub async fn write_dashboard(store: &Store, version: Option<u64>, out: &Path, recording: Option<String>) -> Result<()> {
    let mut data = dashboard_data(store, version).await?;
    data.recording_href = recording;
    create_parent(out)?;
    let page = touchline_store::spawn_cpu("rendering the dashboard", move || dashboard_html(&data)).await?;
    std::fs::write(out, page).map_err(|source| VizError::Io {
        path: out.to_owned(),
        source,
    })
}

fn create_parent(out: &Path) -> Result<()> {
    match out.parent().filter(|p| !p.as_os_str().is_empty()) {
        Some(parent) => std::fs::create_dir_all(parent).map_err(|source| VizError::Io {
            path: parent.to_owned(),
            source,
        }),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_file_that_cannot_be_written_is_an_error_naming_it() {
        let dir = tempfile::tempdir().unwrap();
        // A file where the parent directory should be.
        let blocker = dir.path().join("blocker");
        std::fs::write(&blocker, b"x").unwrap();
        let out = blocker.join("dashboard.html");
        match create_parent(&out) {
            Err(VizError::Io { path, .. }) => assert_eq!(path, blocker),
            other => panic!("expected an I/O error naming {}, got {other:?}", blocker.display()),
        }
    }
}
