//! Where readers put episodes: a store transaction (one source = one commit) or memory.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};
use touchline_store::{
    CollectionSystem, CommitOutcome, EpisodeId, EpisodeRecord, FrameRecord, MediaRecord, SourceRecord, Store,
    StreamName, TableName, TableWriter, Transaction, VideoSampleRecord, frames_to_batch, media_to_batch,
    video_to_batch,
};

use crate::error::{IngestError, Result};

/// Receives episodes from a reader. Rows of one episode arrive contiguously per table, frame
/// indices from 0; the episode row comes last.
pub trait EpisodeSink {
    /// Frame rows of the current episode.
    fn frames(&mut self, rows: &[FrameRecord]) -> Result<()>;
    /// Media rows of one stream of the current episode.
    fn media(&mut self, stream: &StreamName, rows: &[MediaRecord]) -> Result<()>;
    /// The recorded video samples of one stream of the current episode (decode order,
    /// `sample_index` from 0), as the recorder wrote them.
    fn video(&mut self, stream: &StreamName, rows: &[VideoSampleRecord]) -> Result<()>;
    /// The episode row, after its frames and media.
    fn episode(&mut self, record: EpisodeRecord) -> Result<()>;
}

/// Collects everything in memory (tests, small tools).
#[derive(Debug, Default)]
pub struct MemorySink {
    /// Every frame row.
    pub frames: Vec<FrameRecord>,
    /// Media rows per stream.
    pub media: BTreeMap<StreamName, Vec<MediaRecord>>,
    /// Recorded video samples per stream.
    pub video: BTreeMap<StreamName, Vec<VideoSampleRecord>>,
    /// Every episode row.
    pub episodes: Vec<EpisodeRecord>,
}

impl EpisodeSink for MemorySink {
    fn frames(&mut self, rows: &[FrameRecord]) -> Result<()> {
        self.frames.extend_from_slice(rows);
        Ok(())
    }

    fn media(&mut self, stream: &StreamName, rows: &[MediaRecord]) -> Result<()> {
        self.media.entry(stream.clone()).or_default().extend_from_slice(rows);
        Ok(())
    }

    fn video(&mut self, stream: &StreamName, rows: &[VideoSampleRecord]) -> Result<()> {
        self.video.entry(stream.clone()).or_default().extend_from_slice(rows);
        Ok(())
    }

    fn episode(&mut self, record: EpisodeRecord) -> Result<()> {
        self.episodes.push(record);
        Ok(())
    }
}

/// Streams episodes into data files of one transaction; nothing is visible until
/// [`StoreSink::commit`], and a dropped sink leaves only unreferenced files for `gc`.
pub struct StoreSink {
    txn: Transaction,
    frames: Option<TableWriter>,
    media: BTreeMap<StreamName, BackgroundWriter>,
    /// Compressed samples are small beside the training copies: written where they arrive.
    video: BTreeMap<StreamName, TableWriter>,
    episodes: Vec<EpisodeRecord>,
}

/// A media table's writer on its own thread: encoding and compressing pixels (most of an
/// ingest's writing work) then runs beside the decoders instead of after them. A thread of
/// the ingest's CPU task, not a CPU task of its own: it waits on the reader that feeds it. At most
/// `QUEUE` batches wait, so memory stays bounded.
struct BackgroundWriter {
    tx: Option<std::sync::mpsc::SyncSender<touchline_store::arrow::array::RecordBatch>>,
    handle: Option<std::thread::JoinHandle<Result<TableWriter>>>,
}

impl BackgroundWriter {
    const QUEUE: usize = 2;

    fn spawn(mut writer: TableWriter) -> Self {
        let (tx, rx) = std::sync::mpsc::sync_channel::<touchline_store::arrow::array::RecordBatch>(Self::QUEUE);
        let handle = std::thread::spawn(move || -> Result<TableWriter> {
            for batch in rx {
                writer.write(&batch)?;
            }
            Ok(writer)
        });
        BackgroundWriter {
            tx: Some(tx),
            handle: Some(handle),
        }
    }

    fn write(&mut self, batch: touchline_store::arrow::array::RecordBatch) -> Result<()> {
        let sent = self.tx.as_ref().map(|tx| tx.send(batch).is_ok()).unwrap_or(false);
        if sent {
            return Ok(());
        }
        // The thread stopped: it failed, and its error is the one to report.
        self.join().map(|_| ())
    }

    fn join(&mut self) -> Result<TableWriter> {
        self.tx = None;
        match self.handle.take().map(std::thread::JoinHandle::join) {
            Some(Ok(result)) => result,
            Some(Err(_)) | None => Err(IngestError::format(
                "<media writer>",
                "writing a media table",
                "the writer thread stopped",
            )),
        }
    }
}

impl std::fmt::Debug for StoreSink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StoreSink")
            .field("episodes", &self.episodes.len())
            .finish()
    }
}

impl StoreSink {
    /// A sink writing into a new transaction on the latest version.
    pub async fn begin(store: &Store) -> Result<Self> {
        let txn = store.begin().await?;
        Ok(StoreSink {
            txn,
            frames: None,
            media: BTreeMap::new(),
            video: BTreeMap::new(),
            episodes: Vec::new(),
        })
    }

    /// The version this ingest builds on.
    pub fn base(&self) -> &touchline_store::Manifest {
        self.txn.base()
    }

    /// Episodes written so far.
    pub fn episodes(&self) -> &[EpisodeRecord] {
        &self.episodes
    }

    /// Uploads the data files and commits them with the source record.
    pub async fn commit(mut self, source: SourceRecord, message: String) -> Result<CommitOutcome> {
        if let Some(frames) = self.frames.take() {
            self.txn.finish_file(frames).await?;
        }
        for (_, mut writer) in std::mem::take(&mut self.media) {
            let writer = writer.join()?;
            self.txn.finish_file(writer).await?;
        }
        for (_, writer) in std::mem::take(&mut self.video) {
            self.txn.finish_file(writer).await?;
        }
        self.txn.write_episodes(&self.episodes).await?;
        self.txn.record_source(source);
        Ok(self.txn.commit(message).await?)
    }
}

impl EpisodeSink for StoreSink {
    fn frames(&mut self, rows: &[FrameRecord]) -> Result<()> {
        if rows.is_empty() {
            return Ok(());
        }
        let writer = match &mut self.frames {
            Some(writer) => writer,
            slot => slot.insert(self.txn.table_writer(TableName::Frames)?),
        };
        writer.write(&frames_to_batch(rows)?)?;
        Ok(())
    }

    fn media(&mut self, stream: &StreamName, rows: &[MediaRecord]) -> Result<()> {
        if rows.is_empty() {
            return Ok(());
        }
        if !self.media.contains_key(stream) {
            let writer = self.txn.table_writer(TableName::Media(stream.clone()))?;
            self.media.insert(stream.clone(), BackgroundWriter::spawn(writer));
        }
        if let Some(writer) = self.media.get_mut(stream) {
            writer.write(media_to_batch(rows)?)?;
        }
        Ok(())
    }

    fn video(&mut self, stream: &StreamName, rows: &[VideoSampleRecord]) -> Result<()> {
        if rows.is_empty() {
            return Ok(());
        }
        let writer = match self.video.entry(stream.clone()) {
            std::collections::btree_map::Entry::Occupied(e) => e.into_mut(),
            std::collections::btree_map::Entry::Vacant(e) => {
                e.insert(self.txn.table_writer(TableName::Video(stream.clone()))?)
            }
        };
        writer.write(&video_to_batch(rows)?)?;
        Ok(())
    }

    fn episode(&mut self, record: EpisodeRecord) -> Result<()> {
        self.episodes.push(record);
        Ok(())
    }
}

/// One recording as uploaded: its files, their combined sha256, and a display name.
#[derive(Debug, Clone)]
pub struct SourceInfo {
    /// Display name (its file or folder name).
    pub name: String,
    /// Its folder (or file).
    pub root: PathBuf,
    /// Its files, sorted.
    pub files: Vec<PathBuf>,
    /// sha256 over the files' relative names and contents.
    pub sha256: String,
    /// Their size.
    pub bytes: u64,
}

impl SourceInfo {
    /// Hashes the files (sorted by path relative to `root`, each name then content).
    pub fn hash(root: &Path, mut files: Vec<PathBuf>) -> Result<Self> {
        files.sort();
        let mut hasher = Sha256::new();
        let mut bytes = 0;
        let mut buffer = vec![0u8; 1 << 20];
        for file in &files {
            let relative = file.strip_prefix(root).unwrap_or(file);
            hasher.update(relative.to_string_lossy().as_bytes());
            hasher.update([0]);
            let mut reader = open_regular(file)?;
            loop {
                let n = std::io::Read::read(&mut reader, &mut buffer).map_err(|e| IngestError::io(file, e))?;
                if n == 0 {
                    break;
                }
                bytes += n as u64;
                hasher.update(buffer.get(..n).unwrap_or(&buffer));
            }
        }
        let name = root
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| root.display().to_string());
        Ok(SourceInfo {
            name,
            root: root.to_owned(),
            files,
            sha256: hex::encode(hasher.finalize()),
            bytes,
        })
    }

    /// `tacumi-<12 hex of the source sha>-<k>`: the same bytes give the same ids.
    pub fn episode_id(&self, system: CollectionSystem, k: usize) -> Result<EpisodeId> {
        Ok(EpisodeId::new(format!(
            "{}-{}-{k:03}",
            system.as_str(),
            &self.sha256[..12]
        ))?)
    }

    /// The manifest's record of this source.
    pub fn record(&self, system: CollectionSystem, episodes: Vec<EpisodeId>) -> SourceRecord {
        SourceRecord {
            sha256: self.sha256.clone(),
            name: self.name.clone(),
            system,
            episodes,
            added_in: 0,
            bytes: Some(self.bytes),
            upload: None,
        }
    }
}

/// What a file that is neither a regular file nor a folder is, in words.
fn special_kind(kind: std::fs::FileType) -> &'static str {
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        if kind.is_fifo() {
            return "FIFO";
        }
        if kind.is_socket() {
            return "socket";
        }
        if kind.is_char_device() {
            return "character device";
        }
        if kind.is_block_device() {
            return "block device";
        }
    }
    let _ = kind;
    "special file"
}

/// Refuses anything that is not a regular file or a folder (following symlinks), before
/// anything opens it: opening a FIFO blocks until a writer comes.
pub(crate) fn check_regular(path: &Path) -> Result<std::fs::Metadata> {
    let metadata = std::fs::metadata(path).map_err(|e| IngestError::io(path, e))?;
    if metadata.is_file() || metadata.is_dir() {
        Ok(metadata)
    } else {
        Err(IngestError::NotRegularFile {
            path: path.to_owned(),
            kind: special_kind(metadata.file_type()),
        })
    }
}

/// Opens a regular file (through symlinks); FIFOs, sockets, devices and folders are refused.
pub(crate) fn open_regular(path: &Path) -> Result<std::fs::File> {
    if check_regular(path)?.is_dir() {
        return Err(IngestError::io(
            path,
            std::io::Error::new(std::io::ErrorKind::IsADirectory, "is a directory, expected a file"),
        ));
    }
    std::fs::File::open(path).map_err(|e| IngestError::io(path, e))
}

/// Largest metadata file read whole (info.json, episodes.jsonl, camera_trajectory.csv: an
/// hour of a 60 fps trajectory is about 25 MB).
pub(crate) const METADATA_BYTES: u64 = 256 << 20;

/// Reads a whole regular file of at most `limit` bytes (metadata, CSV, JSON).
pub(crate) fn read_regular(path: &Path, limit: u64) -> Result<Vec<u8>> {
    let file = open_regular(path)?;
    let size = file.metadata().map_err(|e| IngestError::io(path, e))?.len();
    if size > limit {
        return Err(IngestError::TooLarge {
            path: path.to_owned(),
            what: "the file".into(),
            declared: size,
            limit: format!("{limit} (the most a metadata file is read whole)"),
        });
    }
    let mut out = Vec::with_capacity(size as usize);
    std::io::Read::read_to_end(&mut std::io::Read::take(file, limit + 1), &mut out)
        .map_err(|e| IngestError::io(path, e))?;
    Ok(out)
}

/// [`read_regular`] as UTF-8 text.
pub(crate) fn read_regular_text(path: &Path, limit: u64) -> Result<String> {
    String::from_utf8(read_regular(path, limit)?).map_err(|e| {
        IngestError::field(
            path,
            "file",
            "UTF-8 text",
            format!("invalid UTF-8 at byte {}", e.utf8_error().valid_up_to()),
        )
    })
}

/// Every file under `dir`, recursively, sorted. Symlinks are followed (a Hugging Face cache
/// is a folder of links into `blobs/`) and listed under the link's own path, so a source's
/// identity is its layout and its content wherever the bytes live; a link cycle is read once.
/// FIFOs, sockets and devices are refused, not skipped: a dataset missing a file it lists
/// would otherwise fail later with a misleading error, or block.
pub fn files_under(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    let mut seen = std::collections::HashSet::new();
    let mut pending = vec![dir.to_owned()];
    while let Some(current) = pending.pop() {
        let real = std::fs::canonicalize(&current).map_err(|e| IngestError::io(&current, e))?;
        if !seen.insert(real) {
            continue;
        }
        for entry in std::fs::read_dir(&current).map_err(|e| IngestError::io(&current, e))? {
            let entry = entry.map_err(|e| IngestError::io(&current, e))?;
            let path = entry.path();
            let mut kind = entry.file_type().map_err(|e| IngestError::io(&path, e))?;
            if kind.is_symlink() {
                kind = std::fs::metadata(&path)
                    .map_err(|e| IngestError::io(&path, e))?
                    .file_type();
            }
            if kind.is_dir() {
                pending.push(path);
            } else if kind.is_file() {
                out.push(path);
            } else {
                return Err(IngestError::NotRegularFile {
                    path,
                    kind: special_kind(kind),
                });
            }
        }
    }
    out.sort();
    Ok(out)
}
