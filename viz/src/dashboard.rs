//! The dashboard page: one self-contained HTML file, no scripts, no network.

use std::collections::BTreeMap;

use touchline_store::EpisodeRecord;

/// One (system, task) line of the comparison table.
#[derive(Debug, Clone, PartialEq)]
pub struct SystemRow {
    /// Collection system (`tacumi`, `slam-umi`, `vr-teleop`).
    pub system: String,
    /// Task label.
    pub task: String,
    /// Episodes recorded.
    pub episodes: usize,
    /// Episodes marked valid at ingest.
    pub valid: usize,
    /// Frames over all episodes.
    pub frames: u64,
    /// Recorded minutes over all episodes.
    pub minutes: f64,
}

/// Aggregates episode rows per (system, task).
pub fn rows_from_episodes(episodes: &[EpisodeRecord]) -> Vec<SystemRow> {
    let mut rows: BTreeMap<(String, String), SystemRow> = BTreeMap::new();
    for e in episodes {
        let key = (e.system.as_str().to_owned(), e.task.clone());
        let row = rows.entry(key.clone()).or_insert_with(|| SystemRow {
            system: key.0.clone(),
            task: key.1.clone(),
            episodes: 0,
            valid: 0,
            frames: 0,
            minutes: 0.0,
        });
        row.episodes += 1;
        row.valid += usize::from(e.valid);
        row.frames += u64::from(e.frame_count);
        row.minutes += e.duration_s / 60.0;
    }
    rows.into_values().collect()
}

fn escape(text: &str) -> String {
    text.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// Renders the page. Bars show each system's valid rate so differences read at a glance.
pub fn dashboard_html(title: &str, version: u64, rows: &[SystemRow]) -> String {
    let mut body = String::new();
    for row in rows {
        let rate = if row.episodes == 0 {
            0.0
        } else {
            row.valid as f64 / row.episodes as f64
        };
        body.push_str(&format!(
            "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td><div class=\"bar\" style=\"width:{:.0}px\"></div>{:.0}%</td><td>{}</td><td>{:.2}</td></tr>\n",
            escape(&row.system),
            escape(&row.task),
            row.episodes,
            row.valid,
            rate * 120.0,
            rate * 100.0,
            row.frames,
            row.minutes
        ));
    }
    format!(
        "<!doctype html>\n<html><head><meta charset=\"utf-8\"><title>touchline: {t}</title>\n<style>body{{font-family:sans-serif;margin:2em}}table{{border-collapse:collapse}}td,th{{padding:4px 10px;border-bottom:1px solid #ddd;text-align:left}}.bar{{display:inline-block;height:10px;background:#3a7;margin-right:6px}}</style></head>\n<body><h1>touchline: {t}</h1><p>store version {version}</p>\n<table><tr><th>system</th><th>task</th><th>episodes</th><th>valid</th><th>valid rate</th><th>frames</th><th>minutes</th></tr>\n{body}</table></body></html>\n",
        t = escape(title)
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use touchline_store::{CollectionSystem, EpisodeId};

    fn episode(system: CollectionSystem, task: &str, valid: bool, frames: u32) -> EpisodeRecord {
        EpisodeRecord {
            id: EpisodeId::new(format!("{}-{frames}", system.as_str())).unwrap(),
            system,
            task: task.into(),
            operator: None,
            source_sha256: String::new(),
            source_name: String::new(),
            fps: 30.0,
            frame_count: frames,
            duration_s: f64::from(frames) / 30.0,
            arms: 1,
            valid,
            invalid_reason: None,
            success: None,
            joint_names: vec![],
            force_sensors: vec![],
            media_streams: vec![],
            quality: None,
            joint_quality: None,
        }
    }

    #[test]
    fn rows_aggregate_per_system_and_task() {
        let rows = rows_from_episodes(&[
            episode(CollectionSystem::SlamUmi, "vase wiping", true, 60),
            episode(CollectionSystem::SlamUmi, "vase wiping", false, 30),
            episode(CollectionSystem::TacUmi, "vase wiping", true, 90),
        ]);
        assert_eq!(rows.len(), 2);
        let slam = rows.iter().find(|r| r.system == "slam-umi").unwrap();
        assert_eq!((slam.episodes, slam.valid, slam.frames), (2, 1, 90));
        assert!((slam.minutes - 0.05).abs() < 1e-12);
        let html = dashboard_html("<lab>", 4, &rows);
        assert!(html.contains("&lt;lab&gt;") && html.contains("50%") && html.contains("store version 4"));
    }
}
