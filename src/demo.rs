//! `touchline demo`: runs [`touchline_demo::run_demo`] (sample recordings of all three
//! systems ingested into a store, each stage once, the comparison recording and the
//! dashboard) and prints what it did.

use std::path::Path;
use std::process::ExitCode;

use touchline_demo::{DemoEvent, DemoOptions, DemoReport, run_demo};
use touchline_sim::SimulateOptions;
use touchline_store::CollectionSystem;

use crate::Context;
use crate::ingest_cmd::{Bars, print_reports};
use crate::train_display::{TrainDisplay, TrainOutput};

pub async fn run(context: &Context, out: &Path, seed: u64, demos: usize) -> anyhow::Result<ExitCode> {
    let options = DemoOptions {
        out: out.to_owned(),
        simulate: SimulateOptions {
            seed,
            demos_per_task: demos,
            ..Default::default()
        },
        ingest: context.config.ingest.clone(),
    };
    let store = context.open_or_init_store().await?;
    let output = if context.json {
        TrainOutput::Quiet
    } else {
        TrainOutput::Bar
    };
    let mut display = TrainDisplay::new(output, &out.join("cpm"));
    let events = Box::new(move |event: DemoEvent<'_>| match event {
        DemoEvent::Note(note) => eprintln!("{note}"),
        DemoEvent::Training(event) => display.show(event),
        DemoEvent::TrainingEnded => display.finish(),
    });
    let (report, _) = run_demo(&store, &options, &Bars::new(context.json), events).await?;
    if context.json {
        print_json(&report)?;
    } else {
        print_text(&report);
    }
    Ok(if report.ok() {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}

fn failure_lines(report: &DemoReport) -> Vec<String> {
    report
        .failures
        .iter()
        .map(|(_, error)| touchline_store::error_line(error))
        .collect()
}

fn print_json(report: &DemoReport) -> anyhow::Result<()> {
    println!(
        "{}",
        serde_json::to_string_pretty(&serde_json::json!({
            "recordings": report.written, "ingested": report.reports, "errors": failure_lines(report),
            "store": report.info, "verify_ok": report.verify.ok(), "dashboard": report.dashboard,
            "recording": report.recording, "recorded": report.recorded, "quality": report.quality,
            "stats": report.stats.summaries(), "pairs": report.pairs, "cpm": report.cpm,
        }))?
    );
    Ok(())
}

fn print_text(report: &DemoReport) {
    print_reports(&report.reports);
    println!();
    println!(
        "{:<10} {:>8} {:>8} {:>10} {:>8}",
        "system", "episodes", "valid", "frames", "minutes"
    );
    for system in CollectionSystem::present(report.reports.iter().map(|r| r.system)) {
        let of: Vec<_> = report
            .reports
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
    crate::quality_cmd::print_table(&report.quality, touchline_analytics::GroupBy::System);
    println!(
        "statistics of {} episodes stored with the version (touchline stats)",
        report.stats.episodes.len()
    );
    println!(
        "contrastive pairs (touchline pairs): {} TacUMI samples per epoch; {} drawn in {:.2} s, {:.0} samples/s, {:.0} MB/s",
        report.pairs.epoch_samples,
        report.pairs.samples,
        report.pairs.seconds,
        report.pairs.samples_per_s,
        report.pairs.mb_per_s
    );
    if let Some(v) = &report.cpm.validation {
        println!(
            "CPM (touchline train cpm): {} steps; held-out retrieval O->a {:.1} %, a->O {:.1} % (chance {:.1} %), loss {:.3}",
            v.step,
            100.0 * v.accuracy_o_to_a.unwrap_or(0.0),
            100.0 * v.accuracy_a_to_o.unwrap_or(0.0),
            100.0 * v.chance.unwrap_or(0.0),
            v.loss
        );
    }
    if let Some(scores) = &report.cpm.scores {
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
        report.info.location,
        report.info.version,
        report.info.episodes,
        report.info.frames,
        if report.verify.ok() { "ok" } else { "FAILED" }
    );
    println!(
        "recording {}: {} episodes, {} poses ({} lost, {} interpolated, {} jumps), {} images, {} scores; open it with `rerun {}`",
        report.recording.display(),
        report.recorded.episodes,
        report.recorded.poses,
        report.recorded.lost,
        report.recorded.interpolated,
        report.recorded.jumps,
        report.recorded.images,
        report.recorded.scores,
        report.recording.display()
    );
    println!(
        "dashboard {}: open it in a browser (no network needed)",
        report.dashboard.display()
    );
    for failure in failure_lines(report) {
        eprintln!("error: {failure}");
    }
}
