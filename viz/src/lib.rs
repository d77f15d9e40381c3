//! Visualisation of touchline datasets. For now: the dashboard page that compares the
//! collection systems side by side (episodes, valid rate, minutes of data, per task).
//!
//! ```
//! use touchline_viz::{SystemRow, dashboard_html};
//! let html = dashboard_html("demo", 3, &[SystemRow { system: "tacumi".into(), task: "lock opening".into(), episodes: 2, valid: 2, frames: 300, minutes: 0.17 }]);
//! assert!(html.contains("<td>tacumi</td>"));
//! ```

#![warn(unreachable_pub)]
#![warn(missing_docs)]
#![warn(clippy::too_many_lines)]
#![cfg_attr(not(test), warn(clippy::indexing_slicing))]

mod dashboard;

pub use dashboard::{SystemRow, dashboard_html, rows_from_episodes};
