//! Frozen encoders' embeddings as data (`touchline embed`): a frozen encoder maps an image to
//! the same vector every time, so each frame of each stream is embedded once and stored as a
//! table `embeddings.<stream>.<encoder>`, with the encoder's weight hash in the manifest
//! attachment `embeddings` (lineage). The sampler then serves those vectors instead of
//! pixels, and CPM training costs only the fusion transformer and the action encoder.

use std::path::Path;

use arrow::array::RecordBatch;
use burn::prelude::*;
use serde::{Deserialize, Serialize};
use touchline_store::{CommitOutcome, EpisodeId, MediaRecord, Store, StreamName, TableName};
use touchline_transforms::resize_rgb;

use crate::dinov2::Dinov2;
use crate::error::{Result, invalid};
use crate::nn::values_of;
use crate::resnet::ResNet18;
use crate::weights::WeightFile;

/// The manifest attachment naming each embeddings table's encoder.
pub const EMBEDDINGS_ATTACHMENT: &str = "embeddings";

/// ImageNet's channel means and deviations: what DINOv2's and torchvision's weights expect.
const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
const STD: [f32; 3] = [0.229, 0.224, 0.225];

/// A frozen pretrained image encoder and what identifies it.
#[derive(Debug)]
pub struct FrozenEncoder {
    model: EncoderModel,
    /// `dinov2` or `resnet18`.
    pub kind: String,
    /// SHA-256 of the weights file.
    pub weights_sha256: String,
    /// Square input side the images are resized to.
    pub side: usize,
    /// Patch tokens kept per image, average-pooled to `grid` x `grid` (none: the pooled
    /// embedding alone).
    pub grid: Option<usize>,
}

#[derive(Debug)]
enum EncoderModel {
    Dinov2(Dinov2),
    ResNet18(ResNet18),
}

/// What one embeddings table holds (the attachment's entry for it).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct EmbeddingsInfo {
    /// `dinov2` or `resnet18`.
    pub kind: String,
    /// SHA-256 of the encoder's weights.
    pub weights_sha256: String,
    /// Input side the images were resized to.
    pub side: usize,
    /// Values per token.
    pub width: usize,
    /// Tokens per image: 1 (the pooled embedding) or `1 + grid * grid` (it, then the patch
    /// tokens pooled to the grid, row-major). Entries of earlier builds have none: 1.
    #[serde(default = "one")]
    pub tokens: usize,
    /// The patch grid's side, where patch tokens are kept.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub grid: Option<usize>,
    /// The side of the stored images it embedded (the store's square training copies, which
    /// ingest resized the sensor's images to): a PyTorch user resizes to it, then to `side`,
    /// to get the same inputs from a sensor's image. None: entries of earlier builds, or
    /// images of more than one size.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub input_side: Option<u32>,
}

fn one() -> usize {
    1
}

impl FrozenEncoder {
    /// `spec` is `dinov2:DIR` (a transformers `Dinov2Model` folder) or `resnet18:FILE` (a
    /// torchvision state dict as safetensors); images are fed at `side` x `side`.
    pub fn open(spec: &str, side: usize, device: &Device) -> Result<Self> {
        let (kind, path) = spec.split_once(':').ok_or_else(|| {
            invalid(
                "encoder",
                "dinov2:<transformers folder> or resnet18:<safetensors file>",
                spec,
            )
        })?;
        let path = Path::new(path);
        let (model, weights) = match kind {
            "dinov2" => {
                let (model, weights) = Dinov2::from_pretrained(path, device)?;
                (EncoderModel::Dinov2(model), weights)
            }
            "resnet18" => {
                let weights = WeightFile::open(path)?;
                (
                    EncoderModel::ResNet18(ResNet18::from_torchvision(&weights, device)?),
                    weights,
                )
            }
            other => return Err(invalid("encoder kind", "dinov2 or resnet18", other)),
        };
        let encoder = FrozenEncoder {
            model,
            kind: kind.to_owned(),
            weights_sha256: weights.sha256().to_owned(),
            side,
            grid: None,
        };
        let patch = encoder.patch_size();
        if side < patch || !side.is_multiple_of(patch) {
            return Err(invalid(
                "encoder side",
                format!("a positive multiple of {patch} for {kind}"),
                side,
            ));
        }
        Ok(encoder)
    }

    /// Keeps each image's patch tokens too, average-pooled to `grid` x `grid` (DINOv2's 16 x 16
    /// patches of a 224-pixel image, ResNet18's 7 x 7 `layer4` map): the fusion transformer
    /// then attends to where in the image something is, not only to the pooled summary.
    pub fn with_patch_grid(mut self, grid: usize) -> Result<Self> {
        let patches = self.side / self.patch_size();
        if grid == 0 || grid > patches {
            return Err(invalid(
                "patch grid",
                format!(
                    "1 to {patches} (the {} patches per side at {} px)",
                    self.kind, self.side
                ),
                grid,
            ));
        }
        self.grid = Some(grid);
        Ok(self)
    }

    fn patch_size(&self) -> usize {
        match &self.model {
            EncoderModel::Dinov2(m) => m.patch_size(),
            EncoderModel::ResNet18(_) => 32,
        }
    }

    /// Tokens per image.
    pub fn tokens(&self) -> usize {
        1 + self.grid.map_or(0, |g| g * g)
    }

    /// Values per token.
    pub fn width(&self) -> usize {
        match &self.model {
            EncoderModel::Dinov2(m) => m.width(),
            EncoderModel::ResNet18(_) => ResNet18::WIDTH,
        }
    }

    /// The attachment entry of a table this encoder writes.
    pub fn info(&self) -> EmbeddingsInfo {
        EmbeddingsInfo {
            kind: self.kind.clone(),
            weights_sha256: self.weights_sha256.clone(),
            side: self.side,
            width: self.width(),
            tokens: self.tokens(),
            grid: self.grid,
            input_side: None,
        }
    }

    /// Embeddings of RGB images, `[n, tokens, width]` row-major: the pooled embedding
    /// (DINOv2's CLS token, ResNet18's average-pooled `layer4`), then with a patch grid the
    /// patch tokens average-pooled to it. Each image is resized to the encoder's side (as the
    /// sampler resizes) and normalised with ImageNet's statistics.
    pub fn embed(&self, images: &[&touchline_store::RgbImage], device: &Device) -> Result<Vec<f32>> {
        if images.is_empty() {
            return Ok(Vec::new());
        }
        let s = self.side;
        let side = u32::try_from(s).map_err(|e| invalid("encoder side", "a u32", e))?;
        let mut planar = vec![0f32; images.len() * 3 * s * s];
        for (image, out) in images.iter().zip(planar.chunks_exact_mut(3 * s * s)) {
            let resized;
            let pixels = if image.width() == side && image.height() == side {
                image.pixels()
            } else {
                resized = resize_rgb(image.pixels(), image.width(), image.height(), side)
                    .ok_or_else(|| invalid("image", "RGB bytes of its size", image.pixels().len()))?;
                resized.as_slice()
            };
            let (r, rest) = out.split_at_mut(s * s);
            let (g, b) = rest.split_at_mut(s * s);
            for (((rgb, r), g), b) in pixels.chunks_exact(3).zip(r).zip(g).zip(b) {
                if let [red, green, blue] = rgb {
                    *r = (f32::from(*red) / 255.0 - MEAN[0]) / STD[0];
                    *g = (f32::from(*green) / 255.0 - MEAN[1]) / STD[1];
                    *b = (f32::from(*blue) / 255.0 - MEAN[2]) / STD[2];
                }
            }
        }
        let x = Tensor::<4>::from_data(TensorData::new(planar, [images.len(), 3, s, s]), device);
        let (pooled, patches) = match &self.model {
            EncoderModel::Dinov2(m) => {
                let out = m.forward(x);
                let [b, t, d] = out.last_hidden_state.dims();
                (
                    out.pooled,
                    out.last_hidden_state.narrow(1, 1, t - 1).reshape([b, t - 1, d]),
                )
            }
            EncoderModel::ResNet18(m) => {
                let out = m.forward(x);
                (out.pooled, out.tokens)
            }
        };
        let Some(grid) = self.grid else {
            return values_of(pooled, "encoder embeddings");
        };
        let [b, p, d] = patches.dims();
        let side = (p as f64).sqrt().round() as usize;
        let map = patches.swap_dims(1, 2).reshape([b, d, side, side]);
        let pooled_patches = burn::tensor::module::adaptive_avg_pool2d(map, [grid, grid])
            .reshape([b, d, grid * grid])
            .swap_dims(1, 2);
        let tokens = Tensor::cat(vec![pooled.reshape([b, 1, d]), pooled_patches], 1);
        values_of(tokens, "encoder embeddings")
    }
}

/// The one square side of every image a table's embeddings came from: those embedded now
/// (`sizes`) and, for a table extended, those its entry recorded (an entry without a side, of
/// an earlier build, leaves it unknown).
fn input_side(
    sizes: &std::collections::BTreeSet<(u32, u32)>,
    existing: Option<&serde_json::Value>,
    extended: bool,
) -> Option<u32> {
    let mut sizes = sizes.iter();
    let (w, h) = *sizes.next()?;
    if w != h || sizes.next().is_some() {
        return None;
    }
    if !extended {
        return Some(w);
    }
    let before = existing
        .and_then(|e| e.get("input_side"))
        .and_then(serde_json::Value::as_u64);
    (before == Some(u64::from(w))).then_some(w)
}

/// A name may stand for one encoder (weights and side) only.
fn check_name(attachment: &serde_json::Value, key: &str, name: &StreamName, info: &EmbeddingsInfo) -> Result<()> {
    let Some(existing) = attachment.get(key) else {
        return Ok(());
    };
    let existing: EmbeddingsInfo = serde_json::from_value(existing.clone())
        .map_err(|e| invalid("embeddings attachment", "an encoder entry", e))?;
    // The images' side says what the encoder was fed, not which encoder it is: a table
    // extended with images of another size keeps the encoder and loses `input_side`.
    let same = EmbeddingsInfo {
        input_side: info.input_side,
        ..existing.clone()
    };
    if &same != info {
        return Err(invalid(
            "encoder name",
            format!("a name not already used by {key} ({existing:?})"),
            format!("{name} for {info:?}"),
        ));
    }
    Ok(())
}

/// One episode's embeddings rows, `batch` images per forward pass (`busy` adds the seconds
/// spent in the encoder).
fn embedding_rows(
    encoder: &FrozenEncoder,
    id: &EpisodeId,
    media: &[MediaRecord],
    batch: usize,
    device: &Device,
    busy: &mut f64,
) -> Result<RecordBatch> {
    let width = encoder.width() * encoder.tokens();
    let mut values: Vec<f32> = Vec::with_capacity(media.len() * width);
    for chunk in media.chunks(batch.max(1)) {
        let started = std::time::Instant::now();
        let refs: Vec<&touchline_store::RgbImage> = chunk.iter().map(|m| &m.image).collect();
        values.extend(encoder.embed(&refs, device)?);
        *busy += started.elapsed().as_secs_f64();
    }
    if values.len() != media.len() * width {
        return Err(invalid(
            "embeddings",
            format!("{width} values per image of {id}"),
            format!("{} for {} images", values.len(), media.len()),
        ));
    }
    let frames: Vec<touchline_store::FrameIndex> = media.iter().map(|m| m.index).collect();
    Ok(touchline_store::embeddings_to_batch(&[
        touchline_store::EpisodeEmbeddings {
            episode: id,
            frames: &frames,
            values: &values,
        },
    ])?)
}

/// What [`embed_store`] did.
#[derive(Debug, Clone, Serialize)]
pub struct EmbedReport {
    /// The version holding the embeddings (the new one, or the latest when nothing was new).
    pub version: u64,
    /// Tables written or extended.
    pub tables: Vec<String>,
    /// Images embedded now.
    pub images: usize,
    /// Images per second of the encoder (embedding only, no reading or writing).
    pub images_per_s: f64,
}

/// `streams` (empty: every media stream of `snapshot`), each of them one of its media streams.
fn selected_streams(snapshot: &touchline_store::Snapshot, streams: &[StreamName]) -> Result<Vec<StreamName>> {
    let available = snapshot.media_streams();
    if let Some(missing) = streams.iter().find(|s| !available.contains(s)) {
        return Err(invalid(
            "streams",
            format!(
                "media streams of version {}: {}",
                snapshot.version(),
                available.iter().map(StreamName::as_str).collect::<Vec<_>>().join(", ")
            ),
            missing.as_str(),
        ));
    }
    Ok(if streams.is_empty() {
        available
    } else {
        streams.to_vec()
    })
}

/// Embeds every frame of `streams` (empty: every media stream) that the latest version's
/// `embeddings.<stream>.<name>` tables lack, `batch` images at a time, and commits the tables
/// with their encoder's entry in the `embeddings` attachment. A name that already stands for
/// other weights or another side is refused; an up-to-date store is left as it is.
pub async fn embed_store(
    store: &Store,
    encoder: &FrozenEncoder,
    name: &StreamName,
    streams: &[StreamName],
    batch: usize,
    device: &Device,
) -> Result<EmbedReport> {
    let snapshot = store.snapshot(None).await?;
    let mut attachment = snapshot
        .manifest()
        .attachments
        .get(EMBEDDINGS_ATTACHMENT)
        .cloned()
        .unwrap_or_else(|| serde_json::json!({}));
    let streams = selected_streams(&snapshot, streams)?;
    let episodes = snapshot.episodes().await?;
    let info = encoder.info();
    let mut txn = store.begin().await?;
    let (mut tables, mut images, mut busy) = (Vec::new(), 0usize, 0f64);
    for stream in &streams {
        let table = TableName::Embeddings {
            stream: stream.clone(),
            encoder: name.clone(),
        };
        let key = table.to_string();
        check_name(&attachment, &key, name, &info)?;
        let done: std::collections::HashSet<EpisodeId> = match snapshot.manifest().tables.get(&table) {
            Some(state) => state
                .files
                .iter()
                .flat_map(|f| f.episodes.iter().map(|s| s.episode.clone()))
                .collect(),
            None => Default::default(),
        };
        let todo: Vec<&EpisodeId> = episodes
            .iter()
            .filter(|e| e.media_streams.contains(stream) && !done.contains(&e.id))
            .map(|e| &e.id)
            .collect();
        if todo.is_empty() {
            continue;
        }
        let mut writer = txn.table_writer(table.clone())?;
        let mut sizes = std::collections::BTreeSet::new();
        for id in todo {
            let media: Vec<MediaRecord> = snapshot.media(stream, id).await?;
            images += media.len();
            sizes.extend(media.iter().map(|m| (m.image.width(), m.image.height())));
            writer.write(&embedding_rows(encoder, id, &media, batch, device, &mut busy)?)?;
        }
        txn.finish_file(writer).await?;
        let entry = EmbeddingsInfo {
            input_side: input_side(
                &sizes,
                attachment.get(&key),
                snapshot.manifest().tables.contains_key(&table),
            ),
            ..info.clone()
        };
        if let Some(map) = attachment.as_object_mut() {
            map.insert(
                key.clone(),
                serde_json::to_value(&entry).map_err(|e| invalid("embeddings attachment", "JSON", e))?,
            );
        }
        tables.push(key);
    }
    let images_per_s = if busy > 0.0 { images as f64 / busy } else { 0.0 };
    if tables.is_empty() {
        return Ok(EmbedReport {
            version: snapshot.version(),
            tables,
            images,
            images_per_s,
        });
    }
    txn.attach(EMBEDDINGS_ATTACHMENT, attachment);
    let outcome = txn
        .commit(format!(
            "embeddings by {name} ({} {}) of {}",
            info.kind,
            &info.weights_sha256[..12.min(info.weights_sha256.len())],
            tables.join(", ")
        ))
        .await?;
    let version = match outcome {
        CommitOutcome::Committed { version } | CommitOutcome::AlreadyPresent { version, .. } => version,
    };
    Ok(EmbedReport {
        version,
        tables,
        images,
        images_per_s,
    })
}
