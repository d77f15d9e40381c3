//! What touchline's tests share, instead of a copy in each test file: probes for the optional
//! tools a test compares against (FFmpeg, a Python with given modules), which print a notice
//! and skip on a developer's machine but fail under CI (`CI` set, or
//! `TOUCHLINE_REQUIRE_OPTIONAL=1`, which `.ci/run` sets), the tests' runtimes, and synthetic
//! episodes staged into a store ([`synthetic`]).
//!
//! ```
//! let runtime = touchline_testkit::runtime(2);
//! let episode = touchline_testkit::synthetic("ep-0", &touchline_testkit::SMALL, 0);
//! assert_eq!(episode.frames.len(), 12);
//! runtime.block_on(async {
//!     let dir = std::env::temp_dir().join(format!("testkit-doc-{}", std::process::id()));
//!     let store = touchline_store::Store::builder(&dir).init_if_missing().open().await?;
//!     let mut txn = store.begin().await?;
//!     touchline_testkit::stage(&mut txn, &[episode]).await?;
//!     txn.commit("one synthetic episode").await?;
//!     assert_eq!(store.snapshot(None).await?.episodes().await?.len(), 1);
//!     std::fs::remove_dir_all(&dir).ok();
//!     Ok::<_, touchline_store::StoreError>(())
//! })?;
//! # Ok::<_, touchline_store::StoreError>(())
//! ```

// Test support: a failed probe or a bad literal is the test's failure, said loudly.
#![allow(clippy::expect_used, clippy::panic)]

mod synthetic;

use std::io::Write as _;
use std::path::{Path, PathBuf};

pub use synthetic::{SMALL, Shape, SyntheticEpisode, episode_record, id, sha_of, stage, synthetic};

/// Whether a missing optional tool (FFmpeg, a Python module, PostgreSQL, Chromium, an S3
/// server) fails the test instead of skipping it with a notice: under CI (`CI` set) or with
/// `TOUCHLINE_REQUIRE_OPTIONAL=1` (.ci/run sets it).
pub fn optional_tools_required() -> bool {
    std::env::var_os("CI").is_some() || std::env::var("TOUCHLINE_REQUIRE_OPTIONAL").is_ok_and(|v| v == "1")
}

/// Says on the terminal that `test` skipped a check and why (straight to stderr: the test
/// harness captures `eprintln!`, and a skip must be seen), or fails the test where optional
/// tools are required.
pub fn skipped(test: &str, why: &str) {
    assert!(
        !optional_tools_required(),
        "{test}: {why} (.ci/run installs what the tests need)"
    );
    let _ = writeln!(std::io::stderr(), "NOTICE: {test} SKIPPED: {why}");
}

/// Whether `ffmpeg` runs here; if not, [`skipped`] says so.
pub fn ffmpeg_or_notice(test: &str) -> bool {
    let found = std::process::Command::new("ffmpeg")
        .arg("-version")
        .output()
        .is_ok_and(|o| o.status.success());
    if !found {
        skipped(test, "needs FFmpeg to compare against (apt-get install ffmpeg)");
    }
    found
}

/// An interpreter that imports `modules` (e.g. `"pyarrow, numpy"`): `TOUCHLINE_PYTHON`, else
/// the first of `python3`, `python` and every pyenv version that does. Without one,
/// [`skipped`] says how to enable `test`.
pub fn python_with(modules: &str, test: &str) -> Option<String> {
    let mut candidates: Vec<String> = std::env::var("TOUCHLINE_PYTHON").into_iter().collect();
    candidates.extend(["python3".to_owned(), "python".to_owned()]);
    let pyenv_root = std::env::var("PYENV_ROOT")
        .map(PathBuf::from)
        .or_else(|_| std::env::var("HOME").map(|h| Path::new(&h).join(".pyenv")));
    if let Ok(versions) = pyenv_root.map(|r| r.join("versions")) {
        let mut found: Vec<String> = std::fs::read_dir(versions)
            .into_iter()
            .flatten()
            .flatten()
            .map(|e| e.path().join("bin/python3").display().to_string())
            .collect();
        found.sort();
        candidates.extend(found.into_iter().rev());
    }
    let imports = |python: &String| {
        std::process::Command::new(python)
            .args(["-c", &format!("import {modules}")])
            .output()
            .is_ok_and(|o| o.status.success())
    };
    if let Some(python) = candidates.iter().find(|p| imports(p)) {
        return Some(python.clone());
    }
    skipped(
        test,
        &format!(
            "no Python imports {modules} (tried {}); enable it with `pip install {}` or TOUCHLINE_PYTHON=/path/to/python",
            candidates.join(", "),
            modules.replace(',', "")
        ),
    );
    None
}

/// A multi-threaded runtime with `workers` workers (at least one), timers and I/O enabled.
pub fn runtime(workers: usize) -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(workers.max(1))
        .enable_all()
        .build()
        .expect("a tokio runtime")
}

/// A current-thread runtime, timers and I/O enabled.
pub fn current_thread_runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .expect("a tokio runtime")
}

/// The store in the local directory `dir`, the directory created where missing and the store
/// left as it is (not initialised), for a test that is not async itself.
pub fn local_store(dir: impl AsRef<std::path::Path>) -> touchline_store::Store {
    let dir = dir.as_ref();
    current_thread_runtime()
        .block_on(touchline_store::Store::builder(dir).create_if_missing().open())
        .unwrap_or_else(|e| panic!("a store in {}: {e}", dir.display()))
}

/// Pseudo-random bytes (xorshift64) that zstd cannot compress, so that a test finds a
/// value's bytes in the file it was written to.
pub fn noise(seed: u64, len: usize) -> Vec<u8> {
    let mut state = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..len)
        .map(|_| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 32) as u8
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn synthetic_episodes_are_a_function_of_their_name_and_seed() {
        let (a, b) = (synthetic("ep-a", &SMALL, 3), synthetic("ep-a", &SMALL, 3));
        assert_eq!(a.frames, b.frames);
        assert_eq!(a.episode, b.episode);
        assert_ne!(synthetic("ep-a", &SMALL, 4).frames, a.frames);
        assert_eq!(a.media.len(), SMALL.streams.len());
    }

    #[test]
    fn noise_does_not_repeat_and_depends_on_its_seed() {
        let bytes = noise(1, 4096);
        assert_ne!(bytes, noise(2, 4096));
        let distinct: std::collections::BTreeSet<u8> = bytes.iter().copied().collect();
        assert!(distinct.len() > 200, "{} distinct values", distinct.len());
    }
}
