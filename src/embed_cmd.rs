//! `touchline embed`: frozen-encoder embeddings of every frame, as store tables.

use std::process::ExitCode;

use burn::prelude::*;

use crate::Context;

/// `touchline embed`: frozen-encoder embeddings of every frame, as store tables.
#[derive(Debug, clap::Args)]
pub struct EmbedArgs {
    /// The frozen encoder: `dinov2:DIR` (a transformers `Dinov2Model` folder, e.g. a
    /// download of facebook/dinov2-small) or `resnet18:FILE` (a torchvision state dict saved
    /// as safetensors).
    #[arg(long)]
    pub encoder: String,
    /// The name the tables go by (`embeddings.<stream>.<name>`; a pair spec's `embeddings`).
    #[arg(long)]
    pub name: String,
    /// Streams to embed (comma-separated); default: every media stream.
    #[arg(long, value_delimiter = ',')]
    pub streams: Vec<String>,
    /// Square side the images are fed at (a multiple of the patch size; DINOv2 and
    /// torchvision's ResNet18 are trained at 224).
    #[arg(long, default_value_t = 224)]
    pub side: usize,
    /// Images per forward pass.
    #[arg(long, default_value_t = 32)]
    pub batch: usize,
    /// Keep each image's patch tokens too, average-pooled to this grid (e.g. 4: 16 tokens
    /// beside the pooled one); the fusion transformer takes them as tokens.
    #[arg(long)]
    pub patch_grid: Option<usize>,
}

pub async fn embed(context: &Context, args: EmbedArgs) -> anyhow::Result<ExitCode> {
    let store = context.open_store().await?;
    let device = Device::flex();
    let mut encoder = touchline_train::FrozenEncoder::open(&args.encoder, args.side, &device)?;
    if let Some(grid) = args.patch_grid {
        encoder = encoder.with_patch_grid(grid)?;
    }
    let name = touchline_store::StreamName::new(args.name.as_str())?;
    let streams = args
        .streams
        .iter()
        .map(|s| touchline_store::StreamName::new(s.as_str()))
        .collect::<Result<Vec<_>, _>>()?;
    let report = touchline_train::embed_store(&store, &encoder, &name, &streams, args.batch, &device).await?;
    if context.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else if report.tables.is_empty() {
        println!("embeddings by {name} are up to date in version {}", report.version);
    } else {
        println!(
            "embedded {} images ({:.1} images/s, {} {}: {} tokens of width {} each) into version {}: {}",
            report.images,
            report.images_per_s,
            encoder.kind,
            &encoder.weights_sha256[..12],
            encoder.tokens(),
            encoder.width(),
            report.version,
            report.tables.join(", ")
        );
    }
    Ok(ExitCode::SUCCESS)
}
