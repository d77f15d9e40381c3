//! A recording written as it is read: episode by episode, its .rrd bytes handed out as the
//! encoder writes them. What is held at a time is one episode's frames (or a window of one of
//! its image streams), what the Rerun SDK has in flight (bounded: `IN_FLIGHT_BYTES`) and a
//! piece of bytes, however many episodes the recording draws (docs/SERVICE.md, "Recordings").
//!
//! The bytes are one .rrd stream, as [`crate::rrd_bytes`] writes it: one header, the messages,
//! one footer whose manifest indexes every chunk by its offset in the whole stream. (The SDK's
//! `BinaryStreamStorage` would not do: each `read` encodes a complete .rrd of its own, header
//! and footer, so pieces read per episode would be concatenated streams whose last footer
//! indexes only the last piece, at offsets counted from that piece's start.)

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::time::Duration;

use re_sdk::RecordingStream;
use re_sdk::external::re_log_encoding::{CrateVersion, Encoder, EncodingOptions};
use re_sdk::log::{ChunkBatcherConfig, LogMsg};
use re_sdk::sink::{LogSink, SinkFlushError};
use touchline_store::{EpisodeId, EpisodeRecord, FrameIndex, MediaRecord, Snapshot, StreamName};
use touchline_transforms::QualityConfig;

use crate::error::{Result, VizError};
use crate::recording::{
    APPLICATION_ID, Logged, RecordingSummary, finish_views, log_comparison, log_episode, log_stream, record_root,
};
use crate::views::{EpisodeView, PlannedEpisode, load_view};

/// Encoded bytes gathered before they are handed out as one piece: a piece is many messages,
/// and a reader that is slow holds a few of them.
const PIECE_BYTES: usize = 1 << 20;

/// What the SDK may hold between logging and encoding (its batcher's input and output
/// channels share it; its default is 100 MiB): past it, logging waits for the encoder, and
/// the encoder waits for the reader.
const IN_FLIGHT_BYTES: u64 = 16 << 20;

/// Frames whose images are read at once: a window of an image stream is held, not the
/// stream (a 224 px training copy is 150 KB, its recorded JPEG or PNG beside it).
const IMAGE_WINDOW: u32 = 64;

/// How the stream is named in errors.
const TARGET: &str = "the streamed .rrd";

/// Where the pieces go: `true` if taken, `false` if the reader is gone.
type Emit = Box<dyn FnMut(Vec<u8>) -> bool + Send>;

/// The encoder's output: bytes gathered into pieces and handed to `emit`.
struct Pieces {
    pending: Vec<u8>,
    emit: Emit,
    /// Set when `emit` refused a piece (the reader went away) or the stream was given up:
    /// nothing more is handed out.
    closed: Arc<AtomicBool>,
}

fn gone() -> std::io::Error {
    std::io::Error::new(std::io::ErrorKind::BrokenPipe, "the reader went away")
}

impl Pieces {
    fn hand_over(&mut self) -> std::io::Result<()> {
        if self.pending.is_empty() {
            return Ok(());
        }
        if self.closed.load(Ordering::Acquire) {
            self.pending = Vec::new();
            return Err(gone());
        }
        let piece = std::mem::take(&mut self.pending);
        if (self.emit)(piece) {
            Ok(())
        } else {
            self.closed.store(true, Ordering::Release);
            Err(gone())
        }
    }
}

impl std::io::Write for Pieces {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        if self.closed.load(Ordering::Acquire) {
            return Err(gone());
        }
        self.pending.extend_from_slice(buf);
        if self.pending.len() >= PIECE_BYTES {
            self.hand_over()?;
        }
        Ok(buf.len())
    }

    /// Hands out what is gathered: the encoder flushes when the SDK does, after each episode.
    fn flush(&mut self) -> std::io::Result<()> {
        self.hand_over()
    }
}

/// The one encoder of the stream, shared by the sink (the SDK's thread appends each message
/// as the batcher makes it) and the [`RrdStream`] (which writes the footer at the end).
struct Output {
    encoder: Encoder<Pieces>,
    /// Why encoding stopped, where it did (a message the sink cannot report to its sender).
    failed: Option<String>,
}

fn lock(output: &Mutex<Output>) -> MutexGuard<'_, Output> {
    // A panic on the SDK's thread while it held the lock ends that thread: the next flush
    // fails and the stream is cut there. The lock is still good for finishing up.
    output.lock().unwrap_or_else(PoisonError::into_inner)
}

/// The SDK's sink of a streamed recording: each message is encoded as it comes.
struct StreamSink(Arc<Mutex<Output>>);

impl LogSink for StreamSink {
    fn send(&self, msg: LogMsg) {
        let mut output = lock(&self.0);
        if output.failed.is_some() {
            return;
        }
        if let Err(e) = output.encoder.append(&msg) {
            output.failed = Some(e.to_string());
        }
    }

    fn flush_blocking(&self, _timeout: Duration) -> std::result::Result<(), SinkFlushError> {
        let mut output = lock(&self.0);
        if let Some(why) = &output.failed {
            return Err(SinkFlushError::failed(why.clone()));
        }
        output
            .encoder
            .flush_blocking()
            .map_err(|e| SinkFlushError::failed(e.to_string()))
    }
}

/// A Rerun recording written episode by episode into one .rrd stream whose bytes go to a
/// callback as they are encoded: the same entities, blueprint and summary as
/// [`crate::rrd_bytes`] of the same episodes, without holding more than one of them.
///
/// `emit` gets the pieces in order (the first, the stream's header, at once); it returns
/// `false` when the reader went away, and then every later call is
/// [`VizError::ReaderGone`]. It runs on the SDK's thread and on the thread calling these
/// methods, never in an async context, and may block: that is how a slow reader holds the
/// writing back.
pub struct RrdStream {
    rec: RecordingStream,
    output: Arc<Mutex<Output>>,
    closed: Arc<AtomicBool>,
    logged: Logged,
}

impl std::fmt::Debug for RrdStream {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RrdStream")
            .field("episodes", &self.logged.summary.episodes)
            .field("closed", &self.closed.load(Ordering::Acquire))
            .finish_non_exhaustive()
    }
}

impl RrdStream {
    /// A new stream; its header goes to `emit` before this returns.
    pub fn new(emit: impl FnMut(Vec<u8>) -> bool + Send + 'static) -> Result<Self> {
        // Buffered until the sink is set: the store's info waits there, nothing is lost.
        let rec = re_sdk::RecordingStreamBuilder::new(APPLICATION_ID)
            .batcher_config(ChunkBatcherConfig {
                max_bytes_in_flight: IN_FLIGHT_BYTES,
                ..ChunkBatcherConfig::DEFAULT
            })
            .buffered()
            .map_err(|e| VizError::rerun(TARGET, e))?;
        let closed = Arc::new(AtomicBool::new(false));
        let pieces = Pieces {
            pending: Vec::new(),
            emit: Box::new(emit),
            closed: Arc::clone(&closed),
        };
        // What `rrd_bytes` writes with (`Encoder::local`): this build's version, compressed.
        let mut encoder = Encoder::new_eager(CrateVersion::LOCAL, EncodingOptions::PROTOBUF_COMPRESSED, pieces)
            .map_err(|e| VizError::rerun(TARGET, e))?;
        // The header at once: the reader has its first bytes before any episode is read.
        let header = encoder.flush_blocking().map_err(|e| e.to_string());
        let output = Arc::new(Mutex::new(Output { encoder, failed: None }));
        rec.set_sink(Box::new(StreamSink(Arc::clone(&output))));
        let stream = RrdStream {
            rec,
            output,
            closed,
            logged: Logged::default(),
        };
        stream.check(header)?;
        Ok(stream)
    }

    /// Logs `view` (with the images it holds) and its path of the aligned comparison, and
    /// hands out its bytes; of it, only its counts and scores' means are kept.
    pub fn episode(&mut self, view: &EpisodeView) -> Result<()> {
        log_episode(&self.rec, view, &mut self.logged.summary, &mut self.logged.entities)?;
        log_comparison(&self.rec, view, &mut self.logged.entities)?;
        self.logged.note(view);
        self.hand_over()
    }

    /// Logs rows of one image stream (all of it, or a window of it, in order) of an episode
    /// given to [`Self::episode`] without its images, each row dropped once logged, and hands
    /// out their bytes. The first episode whose images come gets the blueprint's image views,
    /// as the first with media does in [`crate::view_specs`].
    pub fn images(&mut self, record: &EpisodeRecord, stream: &StreamName, rows: Vec<MediaRecord>) -> Result<()> {
        log_stream(
            &self.rec,
            record,
            stream,
            rows,
            &mut self.logged.summary,
            &mut self.logged.entities,
        )?;
        self.rec.reset_time();
        self.logged.note_images(&record_root(record), stream);
        self.hand_over()
    }

    /// Logs what follows the episodes (the figure over whole episodes, the blueprint), writes
    /// the footer and hands out the rest.
    pub fn finish(mut self) -> Result<RecordingSummary> {
        let summary = finish_views(&self.rec, std::mem::take(&mut self.logged))?;
        self.hand_over()?;
        let mut output = lock(&self.output);
        let written = match output.encoder.finish() {
            Ok(()) => output.encoder.flush_blocking(),
            Err(e) => Err(e),
        };
        drop(output);
        self.check(written.map_err(|e| e.to_string()))?;
        Ok(summary)
    }

    /// Everything logged so far through the encoder and out to `emit`.
    fn hand_over(&self) -> Result<()> {
        let flushed = self.rec.flush_blocking().map_err(|e| e.to_string());
        self.check(flushed)
    }

    /// Where writing stopped: the reader gone, the encoder failed, or `flushed` did.
    fn check(&self, flushed: std::result::Result<(), String>) -> Result<()> {
        if self.closed.load(Ordering::Acquire) {
            return Err(VizError::ReaderGone);
        }
        if let Some(why) = &lock(&self.output).failed {
            return Err(VizError::rerun(TARGET, why));
        }
        flushed.map_err(|why| VizError::rerun(TARGET, why))
    }
}

impl Drop for RrdStream {
    fn drop(&mut self) {
        // Whatever the SDK and the encoder still write after this (a stream given up on an
        // error leaves its footer to the encoder's own drop) is not handed out: the reader's
        // stream ends where it failed, and the caller says why.
        self.closed.store(true, Ordering::Release);
    }
}

/// Waits for a future on the calling thread: how [`stream_rrd`], which runs on a thread of its
/// own (it blocks while the reader catches up), reads the store, whose API is async. The
/// service's is tokio's `Handle::block_on` from a blocking-pool thread.
pub trait BlockOn {
    /// Runs `future` to completion on the calling thread.
    fn block_on<F: std::future::Future>(&self, future: F) -> F::Output;
}

/// Writes the recording of `plan` ([`crate::plan_recording`]) of `snapshot` as one .rrd stream
/// (an [`RrdStream`] over `emit`): per episode, its frames are read, logged and dropped, then,
/// where its images are drawn, each image stream in windows of 64 frames. The
/// recording equals [`crate::rrd_bytes`] of [`crate::load_views`] of the same selection.
/// Returns what was written, or [`VizError::ReaderGone`] where `emit` refused a piece.
pub fn stream_rrd(
    snapshot: &Snapshot,
    plan: &[PlannedEpisode],
    config: &QualityConfig,
    runtime: &impl BlockOn,
    emit: impl FnMut(Vec<u8>) -> bool + Send + 'static,
) -> Result<RecordingSummary> {
    let mut out = RrdStream::new(emit)?;
    for planned in plan {
        let view = runtime.block_on(load_view(snapshot, planned.record.clone(), false, config))?;
        out.episode(&view)?;
        // The frames go before the images come: one of them is held at a time.
        drop(view);
        if planned.images {
            for stream in &planned.record.media_streams {
                stream_images(snapshot, &planned.record, stream, runtime, &mut out)?;
            }
        }
    }
    out.finish()
}

/// One image stream of `record`, a window of frames at a time. A stream's row `k` is frame
/// `k` (docs/FORMAT.md), so the windows over the episode's frames read every row in order;
/// [`Snapshot::take`] reads only the pages that hold a window (and the window's frame rows,
/// which are dropped at once).
fn stream_images(
    snapshot: &Snapshot,
    record: &EpisodeRecord,
    stream: &StreamName,
    runtime: &impl BlockOn,
    out: &mut RrdStream,
) -> Result<()> {
    let streams = std::slice::from_ref(stream);
    let mut first: u32 = 0;
    loop {
        let last = first.saturating_add(IMAGE_WINDOW).min(record.frame_count);
        let window: Vec<(EpisodeId, FrameIndex)> = (first..last).map(|k| (record.id.clone(), FrameIndex(k))).collect();
        let rows: Vec<MediaRecord> = if window.is_empty() {
            Vec::new()
        } else {
            runtime
                .block_on(snapshot.take(&window, streams))?
                .into_iter()
                .flat_map(|sample| sample.media)
                .map(|(_, row)| row)
                .collect()
        };
        // Also with no rows: the stream's entity and image view are there as `load_views`
        // makes them for a stream without rows.
        out.images(record, stream, rows)?;
        if last >= record.frame_count {
            return Ok(());
        }
        first = last;
    }
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;

    use re_sdk::external::re_log_encoding::{DecoderApp, RawRrdManifest};
    use touchline_store::RgbImage;
    use touchline_store::arrow::array::{Array, UInt64Array};

    use super::*;
    use crate::recording::tests::view;
    use crate::rrd_bytes;

    /// An .rrd byte stream as a reader sees it, fed to the decoder piece by piece.
    #[derive(Debug, Default, PartialEq)]
    struct ReadBack {
        /// Rows per entity of the recording store.
        rows: BTreeMap<String, usize>,
        /// Chunks of the recording store.
        recording_chunks: usize,
        /// Chunks of the blueprint store.
        blueprint_chunks: usize,
        /// Chunks per store kind (recording, blueprint) as the footers' manifests index them.
        indexed: BTreeMap<bool, usize>,
        /// Footers' manifests.
        manifests: usize,
    }

    fn read_back(pieces: &[Vec<u8>]) -> ReadBack {
        let total: usize = pieces.iter().map(Vec::len).sum();
        let mut decoder = DecoderApp::new();
        let mut out = ReadBack::default();
        for piece in pieces {
            decoder.push_byte_chunk(piece.clone());
            while let Some(msg) = decoder.try_read().unwrap() {
                if let LogMsg::ArrowMsg(store, arrow) = &msg {
                    let chunk = re_sdk::log::Chunk::from_arrow_msg(arrow).unwrap();
                    if store.is_blueprint() {
                        out.blueprint_chunks += 1;
                    } else {
                        out.recording_chunks += 1;
                        *out.rows.entry(chunk.entity_path().to_string()).or_default() += chunk.num_rows();
                    }
                }
            }
        }
        let manifests = decoder.rrd_manifests().unwrap();
        out.manifests = manifests.len();
        for manifest in &manifests {
            *out.indexed.entry(manifest.store_id.is_blueprint()).or_default() += manifest.data.num_rows();
            // Every chunk the footer indexes lies inside the stream, in order: offsets count
            // from the start of the whole stream, not of a piece.
            let column = |name: &str| {
                manifest
                    .data
                    .column_by_name(name)
                    .and_then(|c| c.as_any().downcast_ref::<UInt64Array>())
                    .unwrap()
                    .values()
                    .to_vec()
            };
            let offsets = column(RawRrdManifest::FIELD_CHUNK_BYTE_OFFSET);
            let sizes = column(RawRrdManifest::FIELD_CHUNK_BYTE_SIZE);
            assert!(offsets.windows(2).all(|w| w[0] < w[1]), "{offsets:?}");
            for (offset, size) in offsets.iter().zip(&sizes) {
                assert!((offset + size) as usize <= total, "{offset} + {size} past {total}");
            }
        }
        out
    }

    type Collected = Arc<Mutex<Vec<Vec<u8>>>>;

    /// The pieces an [`RrdStream`] hands out.
    fn collector() -> (Collected, impl FnMut(Vec<u8>) -> bool + Send + 'static) {
        let pieces = Arc::new(Mutex::new(Vec::new()));
        let sink = Arc::clone(&pieces);
        (pieces, move |piece| {
            sink.lock().unwrap().push(piece);
            true
        })
    }

    /// The test episode with a camera stream of `n` frames (its training copy only, so each
    /// is encoded as JPEG on the way).
    fn with_camera(n: u32) -> (EpisodeView, StreamName, Vec<MediaRecord>) {
        let mut v = view();
        let stream = StreamName::new("wrist").unwrap();
        v.record.media_streams = vec![stream.clone()];
        let rows: Vec<MediaRecord> = (0..n)
            .map(|k| MediaRecord {
                episode: EpisodeId::new("tacumi-test-000".to_owned()).unwrap(),
                index: FrameIndex(k),
                timestamp_s: f64::from(k) / 30.0,
                encoding: None,
                original: None,
                source_height: 8,
                source_width: 8,
                image: RgbImage::new(8, 8, vec![k as u8; 8 * 8 * 3]).unwrap(),
            })
            .collect();
        (v, stream, rows)
    }

    #[test]
    fn the_streamed_pieces_are_one_rrd_that_reads_back_as_the_whole_buffer() {
        let (mut whole_view, stream, rows) = with_camera(5);
        whole_view.media = vec![(stream.clone(), rows.clone())];
        let (bytes, whole) = rrd_bytes(std::slice::from_ref(&whole_view)).unwrap();

        let (pieces, emit) = collector();
        let mut out = RrdStream::new(emit).unwrap();
        // The header is out before any episode is logged (and, apart, the store's info).
        let after_new = pieces.lock().unwrap().len();
        assert!(after_new >= 1);
        assert!(pieces.lock().unwrap()[0].starts_with(b"RRF2"));
        let mut streamed_view = whole_view.clone();
        streamed_view.media.clear();
        out.episode(&streamed_view).unwrap();
        let after_episode = pieces.lock().unwrap().len();
        assert!(
            after_episode > after_new,
            "the episode's bytes are out before the stream ends"
        );
        out.images(&streamed_view.record, &stream, rows).unwrap();
        let streamed = out.finish().unwrap();

        let pieces = pieces.lock().unwrap().clone();
        assert!(pieces.len() > after_episode);
        assert_eq!(streamed, whole, "the same summary, entities and views");
        let (from_pieces, from_whole) = (read_back(&pieces), read_back(&[bytes]));
        assert_eq!(from_pieces.rows, from_whole.rows);
        assert_eq!(
            from_pieces.rows.get("/tacumi/vase_wiping/tacumi-test-000/camera/wrist"),
            Some(&5)
        );
        assert!(from_pieces.blueprint_chunks > 0);
        assert_eq!(from_pieces.blueprint_chunks, from_whole.blueprint_chunks);
        // One footer, as the whole buffer has, indexing every chunk the stream holds.
        assert_eq!(from_pieces.manifests, from_whole.manifests);
        assert_eq!(from_pieces.recording_chunks, from_pieces.indexed[&false]);
        assert_eq!(from_pieces.blueprint_chunks, from_pieces.indexed[&true]);
    }

    #[test]
    fn a_reader_that_goes_away_stops_the_stream() {
        let here = Arc::new(AtomicBool::new(true));
        let refused = Arc::new(Mutex::new(0usize));
        let (reader, count) = (Arc::clone(&here), Arc::clone(&refused));
        let mut out = RrdStream::new(move |_| {
            if reader.load(Ordering::SeqCst) {
                return true;
            }
            *count.lock().unwrap() += 1;
            false
        })
        .unwrap();
        // The reader goes away after the stream's start.
        here.store(false, Ordering::SeqCst);
        let v = view();
        assert!(matches!(out.episode(&v), Err(VizError::ReaderGone)));
        assert!(matches!(out.episode(&v), Err(VizError::ReaderGone)));
        assert!(matches!(out.finish(), Err(VizError::ReaderGone)));
        assert_eq!(*refused.lock().unwrap(), 1, "nothing offered after the refusal");
    }
}
