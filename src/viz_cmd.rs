//! `touchline viz` (a Rerun recording of episodes, to a file or a running viewer) and
//! `touchline dashboard` (the comparison page as one static HTML file).

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context as _;
use touchline_store::{CollectionSystem, EpisodeId};
use touchline_viz::{RecordingSummary, Selection};

use crate::Context;

/// What `touchline viz` draws and where.
#[derive(Debug, clap::Args)]
pub struct VizArgs {
    /// Only these episodes (repeat or comma-separate).
    #[arg(long, value_delimiter = ',')]
    pub episodes: Vec<String>,
    /// Only these collection systems.
    #[arg(long, value_delimiter = ',')]
    pub system: Vec<CollectionSystem>,
    /// Only these tasks.
    #[arg(long, value_delimiter = ',')]
    pub task: Vec<String>,
    /// The store version (default: the latest).
    #[arg(long)]
    pub version: Option<u64>,
    /// Camera and tactile images for this many episodes per system (they are most of the bytes).
    #[arg(long, default_value_t = 1)]
    pub images: usize,
    /// Score the episodes with this CPM checkpoint (in memory; instead of the stored scores).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// With --checkpoint: observation steps before and after each frame (the appendix: 6).
    #[arg(long, default_value_t = 6)]
    pub window: i32,
    /// With --checkpoint: the rate of those steps (Hz).
    #[arg(long, default_value_t = 10.0)]
    pub hz: f64,
    /// Write the recording here (.rrd).
    #[arg(short, long, required_unless_present = "connect", conflicts_with = "connect")]
    pub out: Option<PathBuf>,
    /// Stream to a running viewer instead (`rerun+http://127.0.0.1:9876/proxy`, or host:port).
    #[arg(long)]
    pub connect: Option<String>,
}

pub async fn viz(context: &Context, args: VizArgs) -> anyhow::Result<ExitCode> {
    let store = context.open_store().await?;
    let selection = Selection {
        episodes: args
            .episodes
            .iter()
            .map(|e| EpisodeId::new(e.clone()))
            .collect::<Result<_, _>>()?,
        systems: args.system,
        tasks: args.task,
        image_episodes_per_system: args.images,
    };
    let snapshot = store.snapshot(args.version).await?;
    let mut views = touchline_viz::load_views(&snapshot, &selection, &Default::default()).await?;
    if let Some(checkpoint) = &args.checkpoint {
        let ids: Vec<EpisodeId> = views.iter().map(|v| v.record.id.clone()).collect();
        let window = touchline_train::ScoreWindow {
            steps: args.window,
            hz: args.hz,
        };
        let scored = touchline_train::score_checkpoint_in_memory(snapshot.clone(), checkpoint, &ids, window)
            .await
            .with_context(|| format!("scoring with {}", checkpoint.display()))?;
        for view in &mut views {
            // Episodes the checkpoint's spec does not cover (another system) show no scores.
            view.scores =
                scored
                    .iter()
                    .find(|(id, _)| *id == view.record.id)
                    .map(|(_, scores)| touchline_viz::StoredScores {
                        offsets: scores.offsets.clone(),
                        rows: scores
                            .scores
                            .iter()
                            .enumerate()
                            .map(|(t, r)| (t as u32, r.clone()))
                            .collect(),
                    });
        }
    }
    let summary = match (&args.out, &args.connect) {
        (Some(out), _) => touchline_viz::save_views(views, out).await?,
        (None, Some(addr)) => {
            let target = viewer_url(addr);
            tokio::task::spawn_blocking(move || touchline_viz::stream_to(&target, &views))
                .await
                .context("the recording thread")??
        }
        (None, None) => anyhow::bail!("give -o FILE.rrd or --connect ADDR"),
    };
    match (&args.out, &args.connect) {
        (Some(out), _) => print_summary(context, &summary, &out.display().to_string(), true),
        (None, target) => print_summary(
            context,
            &summary,
            &viewer_url(target.as_deref().unwrap_or_default()),
            false,
        ),
    }
    Ok(ExitCode::SUCCESS)
}

/// `host:port` as the viewer's proxy URL; a full URL as given.
fn viewer_url(addr: &str) -> String {
    if addr.contains("://") {
        addr.to_owned()
    } else {
        format!("rerun+http://{addr}/proxy")
    }
}

fn print_summary(context: &Context, summary: &RecordingSummary, target: &str, file: bool) {
    if context.json {
        println!("{}", serde_json::json!({ "recording": target, "summary": summary }));
        return;
    }
    let what = format!(
        "{} episodes, {} poses ({} interpolated, {} lost, {} jumps), {} images, {} force fields, {} scores",
        summary.episodes,
        summary.poses,
        summary.interpolated,
        summary.lost,
        summary.jumps,
        summary.images,
        summary.force_fields,
        summary.scores
    );
    if file {
        println!("{target}: {what}; open it with `rerun {target}`");
    } else {
        println!("streamed to {target}: {what}");
    }
}

pub async fn dashboard(context: &Context, version: Option<u64>, out: &Path) -> anyhow::Result<ExitCode> {
    let store = context.open_store().await?;
    touchline_viz::write_dashboard(&store, version, out, None).await?;
    if context.json {
        println!("{}", serde_json::json!({ "dashboard": out }));
    } else {
        println!(
            "{}: the dashboard (open it in a browser; it needs no network)",
            out.display()
        );
    }
    Ok(ExitCode::SUCCESS)
}
