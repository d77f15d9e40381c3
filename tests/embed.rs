//! `touchline embed` as a user runs it: a frozen DINOv2 (the tiny transformers-written model
//! of train/fixtures/dinov2_tiny) embeds every frame into store tables with its weight hash;
//! the sampler serves those embeddings instead of pixels; the CPM trains from them.

#![allow(clippy::too_many_lines, clippy::unwrap_used, clippy::expect_used, clippy::panic)] // tests may fail loudly

mod support;

use std::path::{Path, PathBuf};
use std::process::Command;

use burn::prelude::*;
use sha2::Digest as _;
use touchline_store::arrow::array::{Array, AsArray};
use touchline_store::arrow::datatypes::Float32Type;
use touchline_store::arrow::datatypes::UInt32Type;
use touchline_store::{FrameIndex, StreamName, TableName};
use touchline_transforms::{PairSampler, PairSpec};

fn dinov2_tiny() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("train/fixtures/dinov2_tiny")
}

fn touchline(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_touchline"))
        .args(args)
        .output()
        .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn frozen_embeddings_are_stored_once_served_and_trained_on() {
    let dir = tempfile::tempdir().unwrap();
    let store_dir = dir.path().join("store");
    let store = support::lerobot_store(&store_dir).await;
    let before = store.latest_version().await.unwrap();
    let encoder = format!("dinov2:{}", dinov2_tiny().display());
    let store_s = store_dir.to_str().unwrap().to_owned();
    let run = |args: Vec<String>| {
        let store_s = store_s.clone();
        tokio::task::spawn_blocking(move || {
            let mut all = vec!["--store".to_owned(), store_s, "--json".to_owned()];
            all.extend(args);
            touchline(&all.iter().map(String::as_str).collect::<Vec<_>>())
        })
    };
    let embed_args = |side: &str| -> Vec<String> {
        [
            "embed",
            "--encoder",
            &encoder,
            "--name",
            "tiny",
            "--side",
            side,
            "--batch",
            "8",
        ]
        .iter()
        .map(|s| (*s).to_owned())
        .collect()
    };
    let out = run(embed_args("56")).await.unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(report["version"], before + 1);

    // One table per stream, each named with its encoder's weights in the attachment.
    let snapshot = store.snapshot(None).await.unwrap();
    let streams = snapshot.media_streams();
    assert!(!streams.is_empty());
    let weights_sha = hex::encode(sha2::Sha256::digest(
        std::fs::read(dinov2_tiny().join("model.safetensors")).unwrap(),
    ));
    let episodes = snapshot.episodes().await.unwrap();
    let device = Device::flex();
    let frozen = touchline_train::FrozenEncoder::open(&encoder, 56, &device).unwrap();
    for stream in &streams {
        let table = TableName::Embeddings {
            stream: stream.clone(),
            encoder: StreamName::new("tiny").unwrap(),
        };
        let info = &snapshot.manifest().attachments["embeddings"][table.to_string()];
        assert_eq!(info["weights_sha256"], weights_sha.as_str(), "{info}");
        assert_eq!((info["width"].as_u64(), info["side"].as_u64()), (Some(32), Some(56)));
        // The stored images it was fed: ingest's square training copies.
        assert_eq!(info["input_side"].as_u64(), Some(224), "{info}");
        // Every frame has its row, and a row is the encoder's output for that frame's image.
        for episode in &episodes {
            let last = FrameIndex(episode.frame_count - 1);
            let rows = snapshot
                .take_columns(&table, &[(episode.id.clone(), last)], &["embedding"])
                .await
                .unwrap();
            let row = rows[0].as_ref().expect("a row for the last frame");
            let list = row.column_by_name("embedding").unwrap().as_list::<i32>().value(0);
            let stored = list.as_primitive::<Float32Type>().values().to_vec();
            let media = snapshot.media(stream, &episode.id).await.unwrap();
            let expected = frozen.embed(&[&media.last().unwrap().image], &device).unwrap();
            assert_eq!(stored, expected, "{table} {} frame {}", episode.id, last.0);
        }
    }

    // Unchanged store, same encoder: nothing to do. The name for another side: refused.
    let out = run(embed_args("56")).await.unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let again: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(
        (again["version"].clone(), again["images"].clone()),
        (report["version"].clone(), 0.into())
    );
    let out = run(embed_args("28")).await.unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("a name not already used"), "{stderr}");

    // The sampler serves the stored vectors instead of pixels.
    let spec = PairSpec {
        embeddings: Some(StreamName::new("tiny").unwrap().into()),
        chunk: touchline_transforms::ChunkSpec {
            n_obs_steps: 2,
            ..Default::default()
        },
        batch_size: 8,
        group_size: 4,
        min_dt: 2,
        max_dt: 6,
        ..PairSpec::default()
    };
    let sampler = PairSampler::new(store.snapshot(None).await.unwrap(), spec.clone())
        .await
        .unwrap();
    let plan = sampler.plan(0).unwrap();
    let batch = sampler.batch(&plan, 0..plan.samples.len().min(8)).await.unwrap();
    let schema = batch.schema();
    assert!(
        schema
            .fields()
            .iter()
            .all(|f| !f.name().starts_with("observation.images."))
    );
    let stream = &streams[0];
    let column = format!("observation.embeddings.{stream}");
    let field = schema.field_with_name(&column).unwrap();
    assert_eq!(field.metadata()["shape"], "[2,32]");
    // The column names the encoder that made it, for a model trained on it to record.
    let identity: serde_json::Value = serde_json::from_str(&field.metadata()["encoder"]).unwrap();
    assert_eq!(
        (identity["kind"].as_str(), identity["weights_sha256"].as_str()),
        (Some("dinov2"), Some(weights_sha.as_str()))
    );
    let served = batch.column_by_name(&column).unwrap().as_fixed_size_list();
    let (episode, frame) = (
        batch
            .column_by_name("episode_id")
            .unwrap()
            .as_string::<i32>()
            .value(0)
            .to_owned(),
        batch
            .column_by_name("frame_index")
            .unwrap()
            .as_primitive::<UInt32Type>()
            .value(0),
    );
    let obs_frames = batch
        .column_by_name("observation.frame_index")
        .unwrap()
        .as_fixed_size_list()
        .value(0);
    let last_obs = obs_frames.as_primitive::<UInt32Type>().value(obs_frames.len() - 1);
    assert_eq!(last_obs, frame, "the last observation step is the sample's frame");
    let table = TableName::Embeddings {
        stream: stream.clone(),
        encoder: StreamName::new("tiny").unwrap(),
    };
    let rows = store
        .snapshot(None)
        .await
        .unwrap()
        .take_columns(
            &table,
            &[(touchline_store::EpisodeId::new(episode).unwrap(), FrameIndex(frame))],
            &["embedding"],
        )
        .await
        .unwrap();
    let stored = rows[0]
        .as_ref()
        .unwrap()
        .column_by_name("embedding")
        .unwrap()
        .as_list::<i32>()
        .value(0);
    let first = served.value(0);
    let served_values = first.as_primitive::<Float32Type>().values();
    assert_eq!(&served_values[32..64], stored.as_primitive::<Float32Type>().values());

    // The service serves the same: `POST /v1/batches` with the spec's `embeddings` streams
    // the bytes the sampler writes itself.
    let (_, server) = support::serve_fresh(&store, dir.path(), "sqlite", Default::default()).await;
    let version = store.latest_version().await.unwrap();
    let request = touchline_api::BatchRequest {
        spec: spec.clone(),
        cursor: touchline_api::Cursor {
            version: Some(version),
            ..Default::default()
        },
    };
    let response = server
        .client(&server.tokens.reader)
        .batch_bytes(&request)
        .await
        .unwrap();
    assert_eq!(response.status(), 200);
    let served = response.bytes().await.unwrap().to_vec();
    let mut direct = Vec::new();
    touchline_transforms::draw_pairs(
        store.snapshot(Some(version)).await.unwrap(),
        spec.clone(),
        &touchline_transforms::DrawOptions::default(),
        Some(&mut direct),
    )
    .await
    .unwrap();
    assert!(
        served == direct,
        "served {} bytes, the sampler {}",
        served.len(),
        direct.len()
    );
    let first = support::decode(&served).remove(0);
    assert!(first.column_by_name(&column).is_some(), "{:?}", first.schema());
    server.stop().await;

    // And the CPM trains from them: its image tokens are projections of the embeddings.
    let config = dir.path().join("embedded.toml");
    std::fs::write(
        &config,
        "epochs = 1\nsteps_per_epoch = 3\nvalidation_fraction = 0.0\ncheckpoint_every = 3\n\
         [spec]\nbatch_size = 8\ngroup_size = 4\nmin_dt = 2\nmax_dt = 6\nembeddings = \"tiny\"\n\
         [spec.chunk]\nhorizon = 8\n\
         [cpm]\nd_model = 16\nheads = 2\nlayers = 1\nembed_dim = 8\naction_channels = 8\n",
    )
    .unwrap();
    let out_dir = dir.path().join("run");
    let out = run(vec![
        "train".into(),
        "cpm".into(),
        "--config".into(),
        config.to_str().unwrap().into(),
        "--out".into(),
        out_dir.to_str().unwrap().into(),
    ])
    .await
    .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let meta: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out_dir.join("checkpoints/step-00000003/checkpoint.json")).unwrap())
            .unwrap();
    // Each stream with its own projection of its 32-wide pooled embedding.
    let cpm = &meta["config"]["cpm"];
    assert_eq!(cpm["image_streams"], streams.len());
    for (entry, stream) in cpm["streams"].as_array().unwrap().iter().zip(&streams) {
        assert_eq!(
            entry,
            &serde_json::json!({
                "name": stream.as_str(),
                "input": {"kind": "embeddings", "width": 32, "tokens": 1},
                "frozen_encoder": {"kind": "dinov2", "weights_sha256": weights_sha, "side": 56, "width": 32,
                                   "tokens": 1, "input_side": 224},
            }),
            "{cpm}"
        );
    }
    assert_eq!(cpm["streams"].as_array().unwrap().len(), streams.len());

    // Patch tokens: the pooled embedding, then the 4 x 4 patches of a 56-pixel image pooled
    // to 2 x 2, under another name (a grid is another encoder output: the name `tiny` for it
    // is refused, as for another side).
    let grid_args = |name: &str, grid: &str| -> Vec<String> {
        let mut args = embed_args("56");
        args[4] = name.to_owned();
        args.extend(["--patch-grid".to_owned(), grid.to_owned()]);
        args
    };
    let out = run(grid_args("tiny", "2")).await.unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && stderr.contains("a name not already used"),
        "{stderr}"
    );
    let out = run(grid_args("tiny_grid", "5")).await.unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && stderr.contains("1 to 4"), "{stderr}");
    let out = run(grid_args("tiny_grid", "2")).await.unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let snapshot = store.snapshot(None).await.unwrap();
    let grid_table = TableName::Embeddings {
        stream: stream.clone(),
        encoder: StreamName::new("tiny_grid").unwrap(),
    };
    let info = &snapshot.manifest().attachments["embeddings"][grid_table.to_string()];
    assert_eq!(
        (info["width"].as_u64(), info["tokens"].as_u64(), info["grid"].as_u64()),
        (Some(32), Some(5), Some(2)),
        "{info}"
    );
    let episode = &episodes[0];
    let media = snapshot.media(stream, &episode.id).await.unwrap();
    let row = snapshot
        .take_columns(&grid_table, &[(episode.id.clone(), FrameIndex(0))], &["embedding"])
        .await
        .unwrap();
    let list = row[0]
        .as_ref()
        .unwrap()
        .column_by_name("embedding")
        .unwrap()
        .as_list::<i32>()
        .value(0);
    let tokens = list.as_primitive::<Float32Type>().values().to_vec();
    assert_eq!(tokens.len(), 5 * 32);
    // Checked against the encoder's own last hidden state, pooled here by hand.
    let pooled = frozen.embed(&[&media[0].image], &device).unwrap();
    assert_eq!(&tokens[..32], pooled.as_slice(), "token 0 is the pooled embedding");
    let (dinov2, _) = touchline_train::Dinov2::from_pretrained(&dinov2_tiny(), &device).unwrap();
    let resized = touchline_transforms::resize_rgb(
        media[0].image.pixels(),
        media[0].image.width(),
        media[0].image.height(),
        56,
    )
    .unwrap();
    let (mean, std) = ([0.485f32, 0.456, 0.406], [0.229f32, 0.224, 0.225]);
    let mut planar = vec![0f32; 3 * 56 * 56];
    for (i, rgb) in resized.chunks_exact(3).enumerate() {
        for c in 0..3 {
            planar[c * 56 * 56 + i] = (f32::from(rgb[c]) / 255.0 - mean[c]) / std[c];
        }
    }
    let hidden: Vec<f32> = dinov2
        .forward(Tensor::from_data(TensorData::new(planar, [1, 3, 56, 56]), &device))
        .last_hidden_state
        .into_data()
        .try_to_vec()
        .unwrap();
    for (cell, token) in tokens[32..].chunks_exact(32).enumerate() {
        let (gy, gx) = (cell / 2, cell % 2);
        for d in 0..32 {
            let mut sum = 0.0;
            for (py, px) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
                let patch = (2 * gy + py) * 4 + (2 * gx + px);
                sum += hidden[(1 + patch) * 32 + d];
            }
            assert!(
                (token[d] - sum / 4.0).abs() < 1e-5,
                "cell {cell} value {d}: {} vs {}",
                token[d],
                sum / 4.0
            );
        }
    }
    // What a grid costs in the store: the tables' bytes per frame, pooled and 2 x 2.
    let bytes = |table: &TableName| -> u64 { snapshot.manifest().tables[table].files.iter().map(|f| f.size).sum() };
    let frames: u64 = episodes.iter().map(|e| u64::from(e.frame_count)).sum();
    let (pooled_bytes, grid_bytes) = (bytes(&table), bytes(&grid_table));
    eprintln!(
        "store cost per frame and stream: pooled {} B, 2 x 2 grid {} B (tiny DINOv2, width 32)",
        pooled_bytes / frames,
        grid_bytes / frames
    );
    assert!(grid_bytes > 3 * pooled_bytes, "{grid_bytes} vs {pooled_bytes}");

    // Per stream: the first stream's patch tokens, the others as pixels.
    let mut mixed = spec.clone();
    mixed.embeddings = Some(touchline_transforms::EmbeddingChoice::PerStream(
        [(stream.clone(), StreamName::new("tiny_grid").unwrap())].into(),
    ));
    mixed.image_side = Some(32);
    let sampler = PairSampler::new(store.snapshot(None).await.unwrap(), mixed.clone())
        .await
        .unwrap();
    let plan = sampler.plan(0).unwrap();
    let batch = sampler.batch(&plan, 0..plan.samples.len().min(8)).await.unwrap();
    let schema = batch.schema();
    assert_eq!(schema.field_with_name(&column).unwrap().metadata()["shape"], "[2,5,32]");
    for other in &streams[1..] {
        let images = format!("observation.images.{other}");
        assert_eq!(
            schema.field_with_name(&images).unwrap().metadata()["shape"],
            "[2,32,32,3]"
        );
    }
    // A stream the observation does not have is refused naming it.
    let mut unknown = mixed.clone();
    unknown.embeddings = Some(touchline_transforms::EmbeddingChoice::PerStream(
        [(
            StreamName::new("no_such_cam").unwrap(),
            StreamName::new("tiny").unwrap(),
        )]
        .into(),
    ));
    let error = PairSampler::new(store.snapshot(None).await.unwrap(), unknown)
        .await
        .unwrap_err()
        .to_string();
    assert!(
        error.contains("no_such_cam") && error.contains("streams of the observation"),
        "{error}"
    );
}
