//! A whole training run, and scoring with a checkpoint: what `touchline train cpm`,
//! `touchline score`, `touchline viz --checkpoint` and the demo do, as library functions (the
//! binary parses arguments and prints the [`RunEvent`]s).

use std::path::Path;
use std::sync::Arc;

use burn::prelude::*;
use touchline_client::Client;
use touchline_store::{EpisodeId, Lineage, Snapshot, Store, UseKind, UseRecord, error_line};
use touchline_transforms::{Holdout, NoiseMode, PairSampler, PairSpec, SplitPart};

use crate::cpm::Cpm;
use crate::error::Result;
use crate::http_source::HttpSource;
use crate::scores::{EpisodeScores, ScoreReport, ScoreWindow, episode_scores, score_store};
use crate::source::LocalSource;
use crate::trainer::{BatchSource, Metrics, TrainConfig, Trainer};

/// Where a run's pair batches come from.
#[derive(Debug)]
pub enum Batches {
    /// Drawn in process from a store (its latest version).
    Store(Store),
    /// Streamed from the service (`POST /v1/batches`), on `runtime`.
    Service {
        /// The server and its reader token.
        client: Client,
        /// The runtime the client's requests run on (the run itself blocks: call it off
        /// the runtime's threads).
        runtime: tokio::runtime::Handle,
    },
}

impl Batches {
    fn source(&self, spec: PairSpec) -> Result<Box<dyn BatchSource>> {
        Ok(match self {
            Batches::Store(store) => Box::new(LocalSource::new(store, None, spec)?),
            Batches::Service { client, runtime } => Box::new(HttpSource::new(client.clone(), spec, runtime.clone())),
        })
    }
}

/// Where a run writes and how far it goes.
#[derive(Debug, Clone, Copy)]
pub struct RunPlan<'a> {
    /// The run folder: `checkpoints/`, `metrics.jsonl`.
    pub out: &'a Path,
    /// Continue from this checkpoint folder (its configuration replaces the given one).
    pub resume: Option<&'a Path>,
    /// Stop after this many steps (a checkpoint is written there).
    pub max_steps: Option<u64>,
}

/// What a run reports while it runs.
#[derive(Debug)]
pub enum RunEvent<'a> {
    /// A sentence for the user: the noise seed tied to the run, the base policy's normaliser
    /// in use, a validation side that is empty and why.
    Note(String),
    /// Training starts (or resumes at `step`).
    Started {
        /// Steps of the whole run.
        total_steps: u64,
        /// Its epochs.
        epochs: u32,
        /// Steps of one epoch.
        steps_per_epoch: u64,
        /// The model's parameters.
        parameters: usize,
        /// The step it starts from.
        step: u64,
    },
    /// A training step's metrics (`kind` "train") or a validation's ("validation").
    Metrics(&'a Metrics),
}

/// Trains the CPM: the split (one rule, carried by the spec, so that a server holds out the
/// same episodes as the local sampler), the normaliser fitted on the training side only,
/// validation drawn with the run's own normaliser and without noise, checkpoints. Returns
/// the last validation metrics (none where nothing was held out).
pub fn train_cpm(
    batches: &Batches,
    mut config: TrainConfig,
    plan: RunPlan<'_>,
    events: &mut dyn FnMut(RunEvent<'_>),
) -> Result<Option<Metrics>> {
    let device = Device::flex().autodiff();
    // A resumed run's configuration is the checkpoint's (read once; the trainer is kept).
    let resumed = match plan.resume {
        Some(dir) => {
            let trainer = Trainer::resume(dir, device.clone())?;
            config = trainer.config().clone();
            Some(trainer)
        }
        None => None,
    };
    if resumed.is_none() {
        if let Some(note) = config.tie_noise_to_run() {
            events(RunEvent::Note(format!("note: {note}")));
        }
        if let Some(source) = config.use_policy_normalizer()? {
            events(RunEvent::Note(format!(
                "training in the base policy's normalised action space: {source}"
            )));
        }
    }
    let fraction = config.validation_fraction;
    let holdout = move |part| (fraction > 0.0).then_some(Holdout { fraction, part });
    config.spec.episodes.holdout = holdout(SplitPart::Train);
    let mut source = batches.source(config.spec.clone())?;
    let mut trainer = match resumed {
        Some(trainer) => trainer,
        None => Trainer::new(config, source.as_mut(), device)?,
    };
    // Validation draws with the run's own normaliser (the trainer's spec holds the parameters
    // fitted on the training split), never one fitted on the held-out episodes.
    let mut validation_spec = trainer.config().spec.clone();
    validation_spec.episodes.holdout = holdout(SplitPart::Validation);
    validation_spec.noise.max_fraction = 0.0;
    let mut validation = match validation_spec.episodes.holdout {
        None => None,
        Some(_) => validation_source(batches, validation_spec, events),
    };
    trainer.add_lineage(validation.as_ref().and_then(|v| v.lineage()));
    let state = trainer.state();
    events(RunEvent::Started {
        total_steps: state.total_steps,
        epochs: trainer.config().epochs,
        steps_per_epoch: state.steps_per_epoch,
        parameters: trainer.model().num_params(),
        step: state.step,
    });
    let validation: Option<&mut dyn BatchSource> = match validation.as_mut() {
        Some(v) => Some(v.as_mut()),
        None => None,
    };
    let history = trainer.run(source.as_mut(), validation, plan.out, plan.max_steps, &mut |m| {
        events(RunEvent::Metrics(m));
    })?;
    if let (Batches::Store(store), Some(lineage)) = (batches, trainer.lineage()) {
        register_run(store, plan.out, trainer.state().step, lineage.clone(), events);
    }
    Ok(history.last().cloned())
}

/// Registers the run folder with the store it trained from, so that the store can say which
/// checkpoints used an episode. A registration that fails is said and does not fail the run:
/// the checkpoints, which record their lineage themselves, are written.
fn register_run(store: &Store, out: &Path, step: u64, lineage: Lineage, events: &mut dyn FnMut(RunEvent<'_>)) {
    let location = std::path::absolute(out).unwrap_or_else(|_| out.to_owned());
    let mut record = UseRecord::new(UseKind::Checkpoint, location.display().to_string(), lineage);
    record.detail = Some(format!("step {step}"));
    let registered = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| e.to_string())
        .and_then(|rt| rt.block_on(store.register_use(&record)).map_err(|e| error_line(&e)));
    if let Err(reason) = registered {
        events(RunEvent::Note(format!(
            "the run is not registered with the store ({reason}); its checkpoints record their lineage"
        )));
    }
}

/// The validation side, or none where it holds nothing (fewer than two episodes, on either
/// side of the wire): said as a note, since training goes on without it.
fn validation_source(
    batches: &Batches,
    spec: PairSpec,
    events: &mut dyn FnMut(RunEvent<'_>),
) -> Option<Box<dyn BatchSource>> {
    let mut source = match batches.source(spec) {
        Ok(source) => source,
        Err(error) => {
            events(RunEvent::Note(format!("no validation: {}", error_line(&error))));
            return None;
        }
    };
    match source.batches_per_epoch() {
        Ok(n) if n > 0 => Some(source),
        Ok(_) => None,
        Err(error) => {
            events(RunEvent::Note(format!("no validation: {}", error_line(&error))));
            None
        }
    }
}

/// A checkpoint opened for scoring: its model in inference mode, its configuration, its
/// spec widened to every episode of its systems and tasks (held-out ones included), and the
/// sha256 of its `checkpoint.json`.
struct ScoringModel {
    device: Device,
    config: TrainConfig,
    model: Cpm,
    spec: PairSpec,
    meta_sha256: String,
}

impl ScoringModel {
    /// Reads the checkpoint as a CPU task (file reads and the weights' decoding), off the
    /// caller's runtime.
    async fn open(checkpoint: &Path) -> Result<Self> {
        let dir = checkpoint.to_owned();
        touchline_store::spawn_cpu("opening a checkpoint", move || {
            let device = Device::flex().autodiff();
            let (config, model, meta_sha256) = Trainer::load_model(&dir, &device)?;
            let mut spec = config.spec.clone();
            spec.episodes.exclude_ids.clear();
            spec.episodes.holdout = None;
            Ok(ScoringModel {
                device,
                config,
                model: model.valid(),
                spec,
                meta_sha256,
            })
        })
        .await?
    }
}

/// Scores `episodes` (none: every episode the checkpoint's spec selects) with a checkpoint
/// and commits them as the `scores` table, named by the checkpoint's path and the hash of
/// its `checkpoint.json`.
pub async fn score_checkpoint(
    store: &Store,
    checkpoint: &Path,
    episodes: &[EpisodeId],
    window: ScoreWindow,
) -> Result<ScoreReport> {
    let ScoringModel {
        device,
        config,
        model,
        mut spec,
        meta_sha256: hash,
    } = ScoringModel::open(checkpoint).await?;
    if !episodes.is_empty() {
        spec.episodes.ids = episodes.to_vec();
    }
    let name = format!("{}@{}", checkpoint.display(), hash.get(..12).unwrap_or(&hash));
    score_store(store, &model, &config.cpm, spec, window, &name, &device.inner()).await
}

/// Scores `episodes` of `snapshot` with a checkpoint in memory (nothing is committed), each
/// on its own frame clock; episodes the checkpoint's spec does not select are left out.
pub async fn score_checkpoint_in_memory(
    snapshot: Snapshot,
    checkpoint: &Path,
    episodes: &[EpisodeId],
    window: ScoreWindow,
) -> Result<Vec<(EpisodeId, EpisodeScores)>> {
    let ScoringModel {
        device,
        config,
        model,
        mut spec,
        ..
    } = ScoringModel::open(checkpoint).await?;
    spec.episodes.ids = episodes.to_vec();
    spec.noise.mode = NoiseMode::None;
    let records = snapshot.episodes().await?;
    let sampler = Arc::new(PairSampler::new(snapshot, spec).await?);
    let inner = device.inner();
    let mut out = Vec::new();
    for (index, id) in sampler.episode_ids().iter().enumerate() {
        let Some(record) = records.iter().find(|e| &e.id == id).filter(|e| e.frame_count > 0) else {
            continue;
        };
        // Each episode on its own clock: a 59.94 fps replay buffer beside 30 fps TacUMI.
        let offsets = window.offsets(record.fps);
        let index = u32::try_from(index).unwrap_or(u32::MAX);
        let scores = episode_scores(
            &model,
            &config.cpm,
            &sampler,
            (index, record.frame_count),
            &offsets,
            64,
            &inner,
        )
        .await?;
        out.push((id.clone(), scores));
    }
    Ok(out)
}
