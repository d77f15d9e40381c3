//! `touchline stats`: normalisation statistics per feature, overall and per collection
//! system, stored with the version (manifest attachment `stats`) and merged when episodes
//! are added: only episodes not yet counted are read. Besides the absolute state and the
//! joints, the relative action chunks of every frame (the default `ChunkSpec`: 16 steps,
//! columns rot6d, padded steps left out) are counted per dimension, as policies normalise
//! relative actions, not absolute poses.

use anyhow::Context as _;
use std::collections::{BTreeMap, BTreeSet};
use std::process::ExitCode;

use serde::{Deserialize, Serialize};
use touchline_store::{CommitOutcome, Store};
use touchline_transforms::{
    ChunkSpec, DEFAULT_ALPHA, FeatureStats, Rot6dConvention, RotationOut, absolute_state, relative_chunk,
};

use crate::Context;

const ATTACHMENT: &str = "stats";

/// What the manifest keeps: the sketches (so later episodes merge in) and which episodes
/// they cover.
#[derive(Debug, Default, Serialize, Deserialize)]
pub struct StatsAttachment {
    pub episodes: BTreeSet<String>,
    /// group (`all` or a system) -> feature -> stats.
    pub groups: BTreeMap<String, BTreeMap<String, FeatureStats>>,
    /// The chunk spec of the `action.relative` features (absent in attachments written before
    /// they were counted: those are recomputed).
    #[serde(default)]
    pub action_chunk: Option<ChunkSpec>,
}

fn state_names(arms: usize) -> Vec<String> {
    let per_arm = ["x", "y", "z", "r1", "r2", "r3", "r4", "r5", "r6", "gripper"];
    (0..arms)
        .flat_map(|a| per_arm.iter().map(move |n| format!("arm{a}.{n}")))
        .collect()
}

fn merge_into(
    groups: &mut BTreeMap<String, BTreeMap<String, FeatureStats>>,
    group: &str,
    feature: &str,
    stats: &FeatureStats,
) -> anyhow::Result<()> {
    let features = groups.entry(group.to_owned()).or_default();
    match features.get_mut(feature) {
        Some(existing) => existing.merge(stats)?,
        None => {
            features.insert(feature.to_owned(), stats.clone());
        }
    }
    Ok(())
}

/// Brings the latest version's statistics up to date; returns them and their version.
pub async fn update(store: &Store) -> anyhow::Result<(u64, StatsAttachment)> {
    let snapshot = store.snapshot(None).await?;
    let (stats, added) = compute(&snapshot).await?;
    let mut version = snapshot.version();
    if added > 0 {
        let mut txn = store.begin().await?;
        txn.attach(ATTACHMENT, serde_json::to_value(&stats)?);
        if let CommitOutcome::Committed { version: v } =
            txn.commit(format!("statistics: {added} episodes added")).await?
        {
            version = v;
        }
    }
    Ok((version, stats))
}

/// The statistics of `snapshot`: its attachment, brought up to date in memory with the
/// episodes it does not count yet; returns them and how many episodes were added.
pub async fn compute(snapshot: &touchline_store::Snapshot) -> anyhow::Result<(StatsAttachment, usize)> {
    let mut stats: StatsAttachment = match snapshot.manifest().attachments.get(ATTACHMENT) {
        Some(value) => serde_json::from_value(value.clone())
            .with_context(|| format!("attachment `stats` of version {}", snapshot.version()))?,
        None => StatsAttachment::default(),
    };
    if stats.action_chunk.is_none() {
        stats = StatsAttachment {
            action_chunk: Some(ChunkSpec::default()),
            ..StatsAttachment::default()
        };
    }
    let chunk = stats.action_chunk.unwrap_or_default();
    let episodes = snapshot.episodes().await?;
    let mut added = 0;
    let counted = stats.episodes.clone();
    for episode in episodes.iter().filter(|e| !counted.contains(e.id.as_str())) {
        let frames = snapshot.frames(&episode.id).await?;
        let arms = usize::from(episode.arms);
        let mut state = FeatureStats::new(state_names(arms), DEFAULT_ALPHA)?;
        let mut actions = FeatureStats::new(state_names(arms), DEFAULT_ALPHA)?;
        let mut joints = FeatureStats::new(episode.joint_names.clone(), DEFAULT_ALPHA)?;
        let tracks: Vec<_> = frames.iter().map(|f| f.arms.clone()).collect();
        // Arms recorded in joint space only have no pose features (joints are counted).
        let posed = tracks.iter().flatten().all(|a| a.base_from_ee.is_some());
        for (t, frame) in frames.iter().enumerate() {
            if posed {
                state.add(&absolute_state(
                    &frame.arms,
                    RotationOut::Rot6d(Rot6dConvention::Columns),
                )?)?;
                let relative =
                    relative_chunk(&tracks, t, &chunk).with_context(|| format!("episode {} frame {t}", episode.id))?;
                for (step, pad) in relative.is_pad.iter().enumerate() {
                    if !pad {
                        actions.add(relative.step(step))?;
                    }
                }
            }
            if let Some(j) = &frame.joint_positions {
                if j.len() == episode.joint_names.len() {
                    joints.add(j)?;
                }
            }
        }
        for group in ["all", episode.system.as_str()] {
            if posed {
                merge_into(
                    &mut stats.groups,
                    group,
                    &format!("observation.state/{arms}arm"),
                    &state,
                )?;
                merge_into(
                    &mut stats.groups,
                    group,
                    &format!("action.relative/{arms}arm"),
                    &actions,
                )?;
            }
            if !episode.joint_names.is_empty() {
                merge_into(&mut stats.groups, group, "observation.joints", &joints)?;
            }
        }
        stats.episodes.insert(episode.id.to_string());
        added += 1;
    }
    Ok((stats, added))
}

/// LeRobot-style JSON per group and feature.
pub fn summaries(stats: &StatsAttachment) -> serde_json::Value {
    let groups: serde_json::Map<String, serde_json::Value> = stats
        .groups
        .iter()
        .map(|(group, features)| {
            let features: serde_json::Map<String, serde_json::Value> = features
                .iter()
                .map(|(name, f)| (name.clone(), f.to_lerobot_json()))
                .collect();
            (group.clone(), serde_json::Value::Object(features))
        })
        .collect();
    serde_json::Value::Object(groups)
}

/// Brings the latest version's statistics up to date (a new version when episodes were
/// added), or with `version`, reports that older version's without writing anything.
pub async fn run(context: &Context, version: Option<u64>) -> anyhow::Result<ExitCode> {
    let store = context.open_store()?;
    let (version, stats) = match version {
        None => update(&store).await?,
        Some(v) => {
            let snapshot = store.snapshot(Some(v)).await?;
            (snapshot.version(), compute(&snapshot).await?.0)
        }
    };
    if context.json {
        println!(
            "{}",
            serde_json::to_string_pretty(
                &serde_json::json!({"version": version, "episodes": stats.episodes.len(), "stats": summaries(&stats)})
            )?
        );
        return Ok(ExitCode::SUCCESS);
    }
    println!("statistics of version {version} ({} episodes)", stats.episodes.len());
    for (group, features) in &stats.groups {
        for (feature, f) in features {
            println!("\n{group} / {feature}");
            println!(
                "{:<14} {:>10} {:>10} {:>10} {:>10} {:>10} {:>10} {:>9}",
                "dimension", "min", "q01", "q50", "q99", "max", "mean", "std"
            );
            for (name, sketch) in f.names.iter().zip(&f.sketches) {
                let s = sketch.summary();
                println!(
                    "{name:<14} {:>10.4} {:>10.4} {:>10.4} {:>10.4} {:>10.4} {:>10.4} {:>9.4}",
                    s.min, s.q01, s.q50, s.q99, s.max, s.mean, s.std
                );
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}
