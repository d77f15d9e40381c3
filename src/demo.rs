//! `touchline demo`: sample recordings of all three systems ingested into a store, then
//! each stage once (quality, statistics, pairs, a small CPM and its scores, verify), then the
//! comparison recording (Rerun) and the dashboard page, printed.

use std::path::Path;
use std::process::ExitCode;

use anyhow::Context as _;
use touchline_analytics::{GroupBy, aggregate};
use touchline_sim::SimulateOptions;
use touchline_store::CollectionSystem;
use touchline_transforms::{
    DrawOptions, EpisodeFilter, PairSpec, QualityOptions, draw_pairs, quality_metrics, update_dataset_stats,
};

use crate::Context;
use crate::demo_recordings::simulate_and_ingest;
use crate::ingest_cmd::{Bars, print_reports};
use crate::train_cmd::TrainOutput;

pub async fn run(context: &Context, out: &Path, seed: u64, demos: usize) -> anyhow::Result<ExitCode> {
    let recordings = out.join("recordings");
    let options = SimulateOptions {
        seed,
        demos_per_task: demos,
        ..Default::default()
    };
    eprintln!(
        "simulating {demos} demos per task for every system into {}, ingesting into {}",
        recordings.display(),
        context.store_path.display()
    );
    let store = context.open_or_init_store().await?;
    let ingest = &context.config.ingest;
    let ingested = simulate_and_ingest(&recordings, &store, &options, ingest, &Bars::new(context.json))
        .await
        .with_context(|| format!("simulating into {}", recordings.display()))?;
    let failures: Vec<String> = ingested
        .failures
        .iter()
        .map(|(_, error)| touchline_store::error_line(error))
        .collect();
    let quality_run = quality_metrics(&store, &QualityOptions::default()).await?;
    let quality = aggregate(&quality_run, GroupBy::System)?;
    let stats = update_dataset_stats(&store).await?.stats;
    // What a CPM training job would read first: TacUMI contrastive pairs (4 batches of 64).
    let pair_spec = PairSpec {
        episodes: EpisodeFilter {
            systems: vec![CollectionSystem::TacUmi],
            ..Default::default()
        },
        ..Default::default()
    };
    let draw = DrawOptions {
        limit: Some(4),
        ..DrawOptions::default()
    };
    let pairs = draw_pairs(store.snapshot(None).await?, pair_spec.clone(), &draw, None).await?;
    // A small CPM trained on those pairs (TacUMI episodes, a held-out fifth for validation),
    // then the feasibility scores of every TacUMI frame against its neighbours. A second run
    // over an unchanged store keeps both (running the demo again changes nothing).
    let cpm_dir = out.join("cpm");
    let latest_path = cpm_dir.join("checkpoints/latest");
    let unchanged = ingested.reports.iter().all(|r| r.already_present);
    let has_scores = store
        .snapshot(None)
        .await?
        .scan_table(&touchline_store::TableName::Scores)
        .await?
        .iter()
        .any(|b| b.num_rows() > 0);
    let (validation, scores) = if unchanged && has_scores && latest_path.is_file() {
        eprintln!(
            "the store is unchanged: keeping the CPM in {} and its scores",
            cpm_dir.display()
        );
        (last_validation(&cpm_dir.join("metrics.jsonl")), None)
    } else {
        let mut cpm_config = touchline_train::TrainConfig::demo();
        cpm_config.spec.episodes = pair_spec.episodes.clone();
        eprintln!("training a small CPM on the TacUMI pairs into {}", cpm_dir.display());
        let output = if context.json {
            TrainOutput::Quiet
        } else {
            TrainOutput::Bar
        };
        let (batches, train_dir) = (touchline_train::Batches::Store(store.clone()), cpm_dir.clone());
        let validation = tokio::task::spawn_blocking(move || {
            let plan = touchline_train::RunPlan {
                out: &train_dir,
                resume: None,
                max_steps: None,
            };
            crate::train_cmd::train_blocking(&batches, cpm_config, plan, output)
        })
        .await
        .context("the training thread")??;
        let latest = std::fs::read_to_string(&latest_path).context("the CPM's last checkpoint")?;
        let checkpoint = cpm_dir.join("checkpoints").join(latest.trim());
        let window = touchline_train::ScoreWindow { steps: 6, hz: 10.0 };
        let scores = crate::train_cmd::score_with(&store, &checkpoint, &[], window).await?;
        (validation, Some(scores))
    };
    let checkpoint = std::fs::read_to_string(&latest_path)
        .map(|l| cpm_dir.join("checkpoints").join(l.trim()))
        .ok();
    let info = store.info(None).await?;
    let verify = store.verify(None).await?;
    // The paper's comparison as a recording (every episode, images of one per system) and
    // the dashboard, whose drill-downs link the recording.
    let recording = out.join("comparison.rrd");
    let selection = touchline_viz::Selection {
        image_episodes_per_system: 1,
        ..Default::default()
    };
    let recorded = crate::viz_cmd::write_recording(&store, None, &selection, &recording)
        .await
        .with_context(|| format!("writing {}", recording.display()))?;
    let dashboard = out.join("dashboard.html");
    crate::viz_cmd::write_dashboard(&store, None, &dashboard, Some("comparison.rrd".into())).await?;
    let reports = &ingested.reports;
    if context.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({
                "recordings": ingested.written, "ingested": reports, "errors": failures, "store": info, "verify_ok": verify.ok(),
                "dashboard": dashboard, "recording": recording, "recorded": recorded, "quality": quality, "stats": stats.summaries(),
                "pairs": pairs, "cpm": { "checkpoint": checkpoint, "validation": validation, "scores": scores },
            }))?
        );
    } else {
        print_reports(reports);
        println!();
        println!(
            "{:<10} {:>8} {:>8} {:>10} {:>8}",
            "system", "episodes", "valid", "frames", "minutes"
        );
        for system in CollectionSystem::present(reports.iter().map(|r| r.system)) {
            let of: Vec<_> = reports
                .iter()
                .filter(|r| r.system == system)
                .flat_map(|r| &r.episodes)
                .collect();
            println!(
                "{:<10} {:>8} {:>8} {:>10} {:>8.2}",
                system.as_str(),
                of.len(),
                of.iter().filter(|e| e.valid).count(),
                of.iter().map(|e| u64::from(e.frames)).sum::<u64>(),
                of.iter().map(|e| e.duration_s).sum::<f64>() / 60.0
            );
        }
        println!();
        crate::quality_cmd::print_table(&quality);
        println!(
            "statistics of {} episodes stored with the version (touchline stats)",
            stats.episodes.len()
        );
        println!(
            "contrastive pairs (touchline pairs): {} TacUMI samples per epoch; {} drawn in {:.2} s, {:.0} samples/s, {:.0} MB/s",
            pairs.epoch_samples, pairs.samples, pairs.seconds, pairs.samples_per_s, pairs.mb_per_s
        );
        if let Some(v) = &validation {
            println!(
                "CPM (touchline train cpm): {} steps; held-out retrieval O->a {:.1} %, a->O {:.1} % (chance {:.1} %), loss {:.3}",
                v.step,
                100.0 * v.accuracy_o_to_a.unwrap_or(0.0),
                100.0 * v.accuracy_a_to_o.unwrap_or(0.0),
                100.0 * v.chance.unwrap_or(0.0),
                v.loss
            );
        }
        if let Some(scores) = &scores {
            let shown: Vec<String> = scores
                .steps
                .iter()
                .zip(&scores.mean_by_step)
                .filter(|(dt, _)| **dt % 3 == 0)
                .map(|(dt, s)| format!("{dt:+}: {s:.3}"))
                .collect();
            println!(
                "feasibility scores (touchline score): {} frames of {} episodes in version {}; mean by offset (steps at 10 Hz) {}",
                scores.rows,
                scores.episodes,
                scores.version,
                shown.join(", ")
            );
        }
        println!();
        println!(
            "store {} at version {}: {} episodes, {} frames; verify {}",
            info.location,
            info.version,
            info.episodes,
            info.frames,
            if verify.ok() { "ok" } else { "FAILED" }
        );
        println!(
            "recording {}: {} episodes, {} poses ({} lost, {} interpolated, {} jumps), {} images, {} scores; open it with `rerun {}`",
            recording.display(),
            recorded.episodes,
            recorded.poses,
            recorded.lost,
            recorded.interpolated,
            recorded.jumps,
            recorded.images,
            recorded.scores,
            recording.display()
        );
        println!(
            "dashboard {}: open it in a browser (no network needed)",
            dashboard.display()
        );
        for failure in &failures {
            eprintln!("error: {failure}");
        }
    }
    Ok(if failures.is_empty() && verify.ok() {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}

/// The last validation line of a run's metrics.
fn last_validation(path: &Path) -> Option<touchline_train::Metrics> {
    std::fs::read_to_string(path)
        .ok()?
        .lines()
        .rev()
        .filter_map(|l| serde_json::from_str::<touchline_train::Metrics>(l).ok())
        .find(|m| m.kind == "validation")
}
