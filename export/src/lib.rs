//! A selection of a store version written back out as the dataset a policy trainer reads:
//! a LeRobot v3.0 dataset (`meta/info.json`, `meta/episodes/`, `meta/tasks.parquet`,
//! `meta/stats.json` as lerobot computes it, `data/chunk-*/file-*.parquet`) that the real
//! `lerobot` 0.6 opens with `LeRobotDataset`. State and action are the source's vectors as
//! recorded where the store kept them (bit for bit), images the recorded PNG/JPEG bytes where
//! kept, else the training copies as PNG. docs/EXPORT.md says what each feature holds.
//!
//! ```
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! use touchline_export::{ExportOptions, export_lerobot};
//! use touchline_store::Store;
//! use touchline_testkit::{SMALL, stage, synthetic};
//!
//! let dir = tempfile::tempdir()?;
//! let runtime = tokio::runtime::Runtime::new()?;
//! runtime.block_on(async {
//!     let store = Store::builder(dir.path().join("store")).init_if_missing().open().await?;
//!     let mut txn = store.begin().await?;
//!     stage(&mut txn, &[synthetic("a", &SMALL, 0)]).await?;
//!     txn.commit("one episode").await?;
//!     let options = ExportOptions { out: dir.path().join("dataset"), ..Default::default() };
//!     let report = export_lerobot(&store.snapshot(None).await?, &options, &|_, _| {}).await?;
//!     assert_eq!(report.episodes, 1);
//!     assert!(dir.path().join("dataset/meta/info.json").is_file());
//!     Ok::<_, Box<dyn std::error::Error>>(())
//! })?;
//! # Ok(())
//! # }
//! ```

mod error;
mod layout;
mod lerobot;
mod lineage;
mod options;
mod output;
mod stats;
mod umi;
mod video;

pub use error::{ExportError, Result};
pub use layout::{AV1_MIN_PSNR_DB, AV1_QUANTIZER, Encode, ImageSize};
pub use lerobot::{LINEAGE_FILE, export_lerobot};
pub use lineage::export_lineage;
pub use options::{ExportOptions, ExportReport, select_episodes};
pub use umi::export_umi;
