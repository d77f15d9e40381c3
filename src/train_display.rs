//! How a training run shows itself: notes on stderr, a progress bar, a line per validation,
//! JSON lines with `--json` (`touchline train cpm` and the demo's CPM).

use std::path::{Path, PathBuf};

use indicatif::{ProgressBar, ProgressStyle};
use touchline_train::{Batches, Metrics, RunEvent, RunPlan, TrainConfig};

/// What a training run prints while it runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TrainOutput {
    /// A progress bar and a line per validation (a terminal).
    Bar,
    /// One JSON line of metrics per step and validation (`--json`).
    JsonLines,
    /// Nothing (inside `demo --json`, whose one document comes at the end).
    Quiet,
}

fn progress_bar(total: u64, output: TrainOutput) -> ProgressBar {
    if output != TrainOutput::Bar {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(total);
    bar.set_style(
        ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} steps {per_sec} {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar
}

/// Shows a training run's events: notes on stderr, a progress bar, validation lines, JSON
/// lines (`--json`).
pub struct TrainDisplay {
    bar: ProgressBar,
    output: TrainOutput,
    out: PathBuf,
}

impl TrainDisplay {
    pub fn new(output: TrainOutput, out: &Path) -> Self {
        TrainDisplay {
            bar: ProgressBar::hidden(),
            output,
            out: out.to_owned(),
        }
    }

    pub fn show(&mut self, event: RunEvent<'_>) {
        match event {
            RunEvent::Note(note) => eprintln!("{note}"),
            RunEvent::Started {
                total_steps,
                epochs,
                steps_per_epoch,
                parameters,
                step,
            } => {
                eprintln!(
                    "training the CPM: {total_steps} steps ({epochs} epochs of {steps_per_epoch}), {parameters} parameters, into {}",
                    self.out.display()
                );
                self.bar = progress_bar(total_steps, self.output);
                self.bar.set_position(step);
            }
            RunEvent::Metrics(m) => {
                if m.kind == "train" {
                    self.bar.set_position(m.step);
                    self.bar.set_message(format!("loss {:.3}", m.loss));
                } else {
                    self.bar
                        .println(format!("epoch {}: validation {}", m.epoch, validation_line(m)));
                }
                if self.output == TrainOutput::JsonLines
                    && let Ok(line) = serde_json::to_string(m)
                {
                    println!("{line}");
                }
            }
        }
    }

    pub fn finish(&self) {
        self.bar.finish_and_clear();
    }
}

/// Runs a training job, printing as `output` says; returns the last validation metrics.
pub fn train_blocking(
    batches: &Batches,
    config: TrainConfig,
    plan: RunPlan<'_>,
    output: TrainOutput,
) -> anyhow::Result<Option<Metrics>> {
    let mut display = TrainDisplay::new(output, plan.out);
    let last = touchline_train::train_cpm(batches, config, plan, &mut |event| display.show(event))?;
    display.finish();
    Ok(last)
}

pub fn validation_line(m: &Metrics) -> String {
    format!(
        "loss {:.3}, retrieval O->a {:.1} %, a->O {:.1} % (chance {:.1} %)",
        m.loss,
        100.0 * m.accuracy_o_to_a.unwrap_or(0.0),
        100.0 * m.accuracy_a_to_o.unwrap_or(0.0),
        100.0 * m.chance.unwrap_or(0.0)
    )
}
