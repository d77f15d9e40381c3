//! Seeing touchline datasets: Rerun recordings (.rrd) of episodes per collection system
//! (trajectories in the robot base frame, gripper poses, tracking loss and jumps, images,
//! force fields, time series, feasibility scores, with a default blueprint), whole or
//! streamed episode by episode ([`stream_rrd`]: what the service sends, in bounded memory),
//! and the dashboard page that compares the systems with server-side SVG charts.
//!
//! ```
//! use touchline_viz::{MetricRow, dashboard_html, slug};
//! assert_eq!(slug("vase wiping"), "vase_wiping");
//! let page = dashboard_html(&touchline_viz::DashboardData::default());
//! assert!(page.contains("<h1>touchline"));
//! # let _ = MetricRow::ALL;
//! ```

#![cfg_attr(not(test), warn(clippy::indexing_slicing))]

mod curation;
mod dashboard;
mod error;
mod files;
mod html;
mod recording;
mod stream;
mod views;

pub use dashboard::{DashboardData, EpisodeCard, MetricRow, dashboard_data, dashboard_html, episode_html};
pub use error::{Result, VizError};
pub use files::{save_views, write_dashboard, write_recording};
pub use recording::{
    APPLICATION_ID, FRAME_TIMELINE, OFFSET_TIMELINE, RecordingSummary, TIME_TIMELINE, ViewArea, ViewKind, ViewSpec,
    log_views, rrd_bytes, save_rrd, slug, stream_to, system_rgb, view_specs,
};
pub use stream::{BlockOn, RrdStream, stream_rrd};
pub use views::{
    EpisodeView, PlannedEpisode, Selection, StoredScores, load_view, load_views, plan_recording, stored_scores,
};
