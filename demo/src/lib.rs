//! `touchline demo` as a library function: sample recordings of all three collection systems
//! written by the simulator and ingested into a store, then each stage once (quality,
//! statistics, contrastive pairs, a small CPM trained and its feasibility scores, verify), the
//! comparison recording (Rerun) and the dashboard page. [`run_demo`] returns a [`DemoReport`];
//! the binary only prints it. Its own crate because it sits above every other library crate
//! (simulator, ingest, transforms, trainer, viewer), which must not depend on each other for it.
//!
//! ```no_run
//! # async fn run() -> Result<(), Box<dyn std::error::Error>> {
//! use touchline_demo::{DemoEvent, DemoOptions, run_demo};
//! let store = touchline_store::Store::builder(std::path::Path::new("demo/store"))
//!     .init_if_missing()
//!     .open()
//!     .await?;
//! let options = DemoOptions {
//!     out: "demo".into(),
//!     simulate: touchline_sim::SimulateOptions::default(),
//!     ingest: touchline_ingest::IngestConfig::default(),
//! };
//! let events = Box::new(|event: DemoEvent<'_>| {
//!     if let DemoEvent::Note(note) = event {
//!         eprintln!("{note}");
//!     }
//! });
//! let (report, _) = run_demo(&store, &options, &touchline_ingest::NoProgress, events).await?;
//! assert!(report.ok(), "{:?}", report.failures);
//! println!("{} episodes, dashboard in {}", report.info.episodes, report.dashboard.display());
//! # Ok(())
//! # }
//! ```

mod error;
mod recordings;
mod run;

pub use error::{DemoError, Result};
pub use recordings::{DemoIngest, simulate_and_ingest};
pub use run::{DemoCpm, DemoEvent, DemoEvents, DemoOptions, DemoReport, run_demo};
