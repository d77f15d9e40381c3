//! A zarr v2 reader for UMI replay buffers: a directory store or a zip (zarr's ZipStore),
//! numcodecs' Blosc and Zstd compressors and imagecodecs' JPEG XL for images.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};

use serde_json::Value as Json;

use crate::blosc;
use crate::config::Limits;
use crate::error::{IngestError, Result};

/// Where the keys of a zarr hierarchy live.
pub enum ZarrStore {
    /// A folder (`.zarr`).
    Dir {
        /// The folder.
        path: PathBuf,
        /// The bounds every key's size is checked against.
        limits: Limits,
    },
    /// A zip archive (`.zarr.zip`).
    Zip {
        /// The bounds every entry's size is checked against.
        limits: Limits,
        /// The archive.
        path: PathBuf,
        /// Its reader.
        archive: Box<zip::ZipArchive<std::fs::File>>,
        /// Entry index by key.
        names: BTreeMap<String, usize>,
    },
}

impl std::fmt::Debug for ZarrStore {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "ZarrStore({})", self.path().display())
    }
}

impl ZarrStore {
    /// Opens a `.zarr` directory or a `.zarr.zip`. A zip entry that escapes the archive
    /// (absolute or `..`), and an archive past `limits` (entry count, total uncompressed
    /// bytes, compression ratio of a large entry) are refused before anything is read.
    pub fn open(path: &Path, limits: &Limits) -> Result<Self> {
        if crate::sink::check_regular(path)?.is_dir() {
            return Ok(ZarrStore::Dir {
                path: path.to_owned(),
                limits: limits.clone(),
            });
        }
        let file = crate::sink::open_regular(path)?;
        let mut archive = zip::ZipArchive::new(file).map_err(|e| IngestError::codec(path, "zip archive", e))?;
        if archive.len() > limits.max_archive_entries {
            return Err(IngestError::over_limit(
                path,
                format!("the zip archive's {} entries", archive.len()),
                archive.len() as u64,
                "max_archive_entries",
                limits.max_archive_entries,
            ));
        }
        let mut names = BTreeMap::new();
        let mut total: u64 = 0;
        for index in 0..archive.len() {
            let entry = archive
                .by_index_raw(index)
                .map_err(|e| IngestError::codec(path, "zip entry", e))?;
            let name = entry.name().to_owned();
            if entry.enclosed_name().is_none()
                || name.starts_with('/')
                || name.split(['/', '\\']).any(|part| part == "..")
            {
                return Err(IngestError::UnsafeArchivePath {
                    path: path.to_owned(),
                    entry: name,
                });
            }
            let (size, packed) = (entry.size(), entry.compressed_size());
            total = total.saturating_add(size);
            if total > limits.max_archive_bytes {
                return Err(IngestError::over_limit(
                    path,
                    format!("the zip archive's entries, up to `{name}`, uncompressed"),
                    total,
                    "max_archive_bytes",
                    limits.max_archive_bytes,
                ));
            }
            if size > LARGE_ENTRY && size / packed.max(1) > limits.max_compression_ratio {
                return Err(IngestError::TooLarge {
                    path: path.to_owned(),
                    what: format!(
                        "zip entry `{name}` ({packed} bytes compressed, ratio {}:1 over the limit of {}:1 of ingest.limits.max_compression_ratio)",
                        size / packed.max(1),
                        limits.max_compression_ratio
                    ),
                    declared: size,
                    limit: format!(
                        "{} bytes at that ratio",
                        packed.saturating_mul(limits.max_compression_ratio)
                    ),
                });
            }
            names.insert(name.trim_start_matches("./").to_owned(), index);
        }
        Ok(ZarrStore::Zip {
            limits: limits.clone(),
            path: path.to_owned(),
            archive: Box::new(archive),
            names,
        })
    }

    /// The folder or archive.
    pub fn path(&self) -> &Path {
        match self {
            ZarrStore::Dir { path, .. } | ZarrStore::Zip { path, .. } => path,
        }
    }

    /// The bounds its keys are read under.
    pub fn limits(&self) -> &Limits {
        match self {
            ZarrStore::Dir { limits, .. } | ZarrStore::Zip { limits, .. } => limits,
        }
    }

    /// The bytes at `key`, or `None` when absent (a missing chunk is the fill value). A key
    /// larger than `max_record_bytes` is refused before it is read; a zip entry must hold
    /// exactly the bytes its header declares.
    pub fn get(&mut self, key: &str) -> Result<Option<Vec<u8>>> {
        match self {
            ZarrStore::Dir { path, limits } => {
                let file = path.join(key);
                match std::fs::metadata(&file) {
                    Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
                    _ => crate::sink::read_regular(&file, limits.max_record_bytes).map(Some),
                }
            }
            ZarrStore::Zip {
                path,
                archive,
                names,
                limits,
            } => {
                let Some(&index) = names.get(key) else { return Ok(None) };
                let entry = archive
                    .by_index(index)
                    .map_err(|e| IngestError::codec(&*path, format!("zip entry {key}"), e))?;
                let declared = entry.size();
                if declared > limits.max_record_bytes {
                    return Err(IngestError::over_limit(
                        path.clone(),
                        format!("zip entry `{key}`"),
                        declared,
                        "max_record_bytes",
                        limits.max_record_bytes,
                    ));
                }
                let mut out = Vec::with_capacity(declared as usize);
                entry
                    .take(declared + 1)
                    .read_to_end(&mut out)
                    .map_err(|e| IngestError::io(&*path, e))?;
                if out.len() as u64 != declared {
                    return Err(IngestError::field(
                        &*path,
                        format!("zip entry `{key}`"),
                        format!("the {declared} bytes its header declares"),
                        format!("{} bytes", out.len()),
                    ));
                }
                Ok(Some(out))
            }
        }
    }

    /// Names of the arrays under `group` (keys `group/<name>/.zarray`).
    pub fn arrays(&self, group: &str) -> Result<Vec<String>> {
        let prefix = format!("{group}/");
        let mut out = Vec::new();
        match self {
            ZarrStore::Dir { path: root, .. } => {
                let dir = root.join(group);
                let entries = std::fs::read_dir(&dir).map_err(|e| IngestError::io(&dir, e))?;
                for entry in entries.flatten() {
                    if entry.path().join(".zarray").exists() {
                        out.push(entry.file_name().to_string_lossy().into_owned());
                    }
                }
            }
            ZarrStore::Zip { names, .. } => {
                for key in names.keys() {
                    if let Some(rest) = key.strip_prefix(&prefix)
                        && let Some(name) = rest.strip_suffix("/.zarray")
                    {
                        out.push(name.to_owned());
                    }
                }
            }
        }
        out.sort();
        Ok(out)
    }
}

/// Element types read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dtype {
    /// `|u1`.
    U8,
    /// `<i4`.
    I32,
    /// `<i8`.
    I64,
    /// `<f4`.
    F32,
    /// `<f8`.
    F64,
}

impl Dtype {
    fn size(self) -> usize {
        match self {
            Dtype::U8 => 1,
            Dtype::I32 | Dtype::F32 => 4,
            Dtype::I64 | Dtype::F64 => 8,
        }
    }
}

/// Chunk compressors read.
#[derive(Debug, Clone, PartialEq)]
pub enum Compressor {
    /// Uncompressed.
    None,
    /// numcodecs Blosc.
    Blosc,
    /// numcodecs Zstd.
    Zstd,
    /// imagecodecs JPEG XL (UMI's camera arrays).
    Jpegxl,
}

/// A `.zarray` document.
#[derive(Debug, Clone)]
pub struct ArrayMeta {
    /// The array's key.
    pub name: String,
    /// Its shape.
    pub shape: Vec<usize>,
    /// Its chunk shape.
    pub chunks: Vec<usize>,
    /// Its element type.
    pub dtype: Dtype,
    /// Its compressor.
    pub compressor: Compressor,
    separator: String,
}

impl ArrayMeta {
    /// Reads the `.zarray` of `name`.
    pub fn open(store: &mut ZarrStore, name: &str) -> Result<Self> {
        let key = format!("{name}/.zarray");
        let path = store.path().join(&key);
        let bytes = store.get(&key)?.ok_or_else(|| IngestError::Missing {
            path: store.path().to_owned(),
            what: "zarr array",
            expected: name.to_owned(),
            available: "see the replay buffer's data/ group".into(),
        })?;
        Self::parse(&path, name, &bytes, store.limits())
    }

    /// Parses the bytes of a `.zarray` document (`path` names it in errors), checking that
    /// its chunks are within `limits` (sans-IO: what [`ArrayMeta::open`] and the fuzz target
    /// call).
    pub fn parse(path: &Path, name: &str, bytes: &[u8], limits: &Limits) -> Result<Self> {
        let json: Json = serde_json::from_slice(bytes).map_err(|e| IngestError::codec(path, ".zarray", e))?;
        let field = |f: &str, expected: &str, got: String| IngestError::field(path, f, expected, got);
        if json.get("zarr_format").and_then(Json::as_u64) != Some(2) {
            return Err(field(
                "zarr_format",
                "2",
                json.get("zarr_format").map(ToString::to_string).unwrap_or_default(),
            ));
        }
        let sizes = |f: &str| -> Result<Vec<usize>> {
            let list = json
                .get(f)
                .ok_or_else(|| field(f, "a list of sizes", "missing".into()))?;
            let values = list
                .as_array()
                .ok_or_else(|| field(f, "a list of sizes", list.to_string()))?;
            values
                .iter()
                .map(|v| {
                    v.as_u64()
                        .and_then(|v| usize::try_from(v).ok())
                        .ok_or_else(|| field(f, "a list of non-negative integers", list.to_string()))
                })
                .collect()
        };
        let shape = sizes("shape")?;
        let chunks = sizes("chunks")?;
        if chunks.len() != shape.len() || chunks.contains(&0) {
            return Err(field(
                "chunks",
                &format!("{} positive sizes", shape.len()),
                format!("{chunks:?}"),
            ));
        }
        let dtype_text = json.get("dtype").and_then(Json::as_str).unwrap_or("");
        let dtype = match dtype_text {
            "|u1" | "<u1" | "u1" => Dtype::U8,
            "<i4" => Dtype::I32,
            "<i8" => Dtype::I64,
            "<f4" => Dtype::F32,
            "<f8" => Dtype::F64,
            other => {
                return Err(field(
                    "dtype",
                    "|u1, <i4, <i8, <f4 or <f8 (little endian)",
                    other.to_owned(),
                ));
            }
        };
        if json.get("order").and_then(Json::as_str).unwrap_or("C") != "C" {
            return Err(field("order", "C", "F".into()));
        }
        if let Some(filters) = json.get("filters").filter(|f| !f.is_null()) {
            return Err(field("filters", "null", filters.to_string()));
        }
        let compressor = match json.get("compressor") {
            None | Some(Json::Null) => Compressor::None,
            Some(c) => match c.get("id").and_then(Json::as_str) {
                Some("blosc") => Compressor::Blosc,
                Some("zstd") => Compressor::Zstd,
                Some("imagecodecs_jpegxl") | Some("jpegxl") => Compressor::Jpegxl,
                other => {
                    return Err(field(
                        "compressor.id",
                        "blosc, zstd or imagecodecs_jpegxl",
                        other.unwrap_or("").to_owned(),
                    ));
                }
            },
        };
        check_bounds(path, &shape, &chunks, dtype, limits)?;
        Ok(ArrayMeta {
            name: name.to_owned(),
            shape,
            chunks,
            dtype,
            compressor,
            separator: json
                .get("dimension_separator")
                .and_then(Json::as_str)
                .unwrap_or(".")
                .to_owned(),
        })
    }

    /// Length of the first dimension.
    pub fn rows(&self) -> usize {
        self.shape.first().copied().unwrap_or(0)
    }

    /// Values per row (the product of the trailing dimensions).
    pub fn row_len(&self) -> usize {
        self.shape.iter().skip(1).product()
    }

    /// Decoded bytes of the chunk at `index` (full chunk size, C order).
    pub fn chunk(&self, store: &mut ZarrStore, index: &[usize]) -> Result<Vec<u8>> {
        let key = format!(
            "{}/{}",
            self.name,
            index
                .iter()
                .map(ToString::to_string)
                .collect::<Vec<_>>()
                .join(&self.separator)
        );
        let expected = self.chunks.iter().product::<usize>() * self.dtype.size();
        let path = store.path().join(&key);
        let Some(raw) = store.get(&key)? else {
            return Ok(vec![0; expected]);
        };
        let bytes = match self.compressor {
            Compressor::None => raw,
            Compressor::Blosc => {
                blosc::decompress_limited(&raw, expected).map_err(|e| IngestError::codec(&path, "blosc chunk", e))?
            }
            Compressor::Zstd => {
                zstd::bulk::decompress(&raw, expected).map_err(|e| IngestError::codec(&path, "zstd chunk", e))?
            }
            Compressor::Jpegxl => decode_jxl(&path, &raw, expected)?,
        };
        if bytes.len() != expected {
            return Err(IngestError::field(
                &path,
                "chunk",
                format!("{expected} bytes ({:?} of {:?})", self.chunks, self.dtype),
                format!("{} bytes", bytes.len()),
            ));
        }
        Ok(bytes)
    }

    /// The whole array as f64, row-major (low-dimensional arrays only).
    pub fn read_f64(&self, store: &mut ZarrStore) -> Result<Vec<f64>> {
        if self.shape.len() > 2 {
            return Err(IngestError::field(
                store.path().join(&self.name),
                "shape",
                "1 or 2 dimensions",
                format!("{:?}", self.shape),
            ));
        }
        let row_len = self.row_len();
        let Some(rows_per_chunk) = self.chunks.first().copied().filter(|&c| c > 0) else {
            return Err(IngestError::field(
                store.path().join(&self.name),
                "chunks",
                "a positive number of rows per chunk",
                format!("{:?}", self.chunks),
            ));
        };
        let chunk_cols = self.chunks.get(1).copied().unwrap_or(1);
        if chunk_cols != row_len.max(1) && self.shape.len() == 2 {
            return Err(IngestError::field(
                store.path().join(&self.name),
                "chunks",
                "whole rows per chunk",
                format!("{:?}", self.chunks),
            ));
        }
        let whole = (self.rows() as u64)
            .saturating_mul(row_len.max(1) as u64)
            .saturating_mul(8);
        if whole > store.limits().max_array_bytes {
            return Err(IngestError::over_limit(
                store.path().join(&self.name),
                format!("array of shape {:?}, decoded whole as f64", self.shape),
                whole,
                "max_array_bytes",
                store.limits().max_array_bytes,
            ));
        }
        let mut out = Vec::with_capacity(self.rows() * row_len);
        let size = self.dtype.size();
        for c in 0..self.rows().div_ceil(rows_per_chunk) {
            let mut index = vec![c];
            if self.shape.len() == 2 {
                index.push(0);
            }
            let bytes = self.chunk(store, &index)?;
            let rows_here = rows_per_chunk.min(self.rows() - c * rows_per_chunk);
            for value in bytes.chunks_exact(size).take(rows_here * row_len.max(1)) {
                // `chunks_exact(size)`: every value has the dtype's size.
                out.push(match self.dtype {
                    Dtype::U8 => f64::from(u8::from_le_bytes(le_bytes(value))),
                    Dtype::I32 => f64::from(i32::from_le_bytes(le_bytes(value))),
                    Dtype::I64 => i64::from_le_bytes(le_bytes(value)) as f64,
                    Dtype::F32 => f64::from(f32::from_le_bytes(le_bytes(value))),
                    Dtype::F64 => f64::from_le_bytes(le_bytes(value)),
                });
            }
        }
        Ok(out)
    }
}

/// Decodes one JPEG XL codestream to interleaved u8 samples.
/// Its dimensions must give `expected` bytes, checked before anything is decoded.
fn decode_jxl(path: &Path, bytes: &[u8], expected: usize) -> Result<Vec<u8>> {
    let image = jxl_oxide::JxlImage::builder()
        .read(bytes)
        .map_err(|e| IngestError::codec(path, "JPEG XL chunk", e))?;
    let (width, height) = (image.width(), image.height());
    let declared = u64::from(width) * u64::from(height) * 3;
    if declared != expected as u64 {
        return Err(IngestError::field(
            path,
            "JPEG XL chunk",
            format!("an RGB image of {expected} bytes (the array's chunk shape)"),
            format!("a {width} x {height} image"),
        ));
    }
    let render = image
        .render_frame(0)
        .map_err(|e| IngestError::codec(path, "JPEG XL chunk", e))?;
    let mut stream = render.stream_no_alpha();
    let mut out = vec![0u8; stream.width() as usize * stream.height() as usize * stream.channels() as usize];
    stream.write_to_buffer(&mut out);
    Ok(out)
}
/// Zip entries past this size must not compress more than `max_compression_ratio`.
const LARGE_ENTRY: u64 = 16 << 20;

/// Refuses a `.zarray` whose chunks are larger than `max_record_bytes` or more than
/// `max_chunks`, with the products computed without overflow (a shape of 2^62 is data).
fn check_bounds(path: &Path, shape: &[usize], chunks: &[usize], dtype: Dtype, limits: &Limits) -> Result<()> {
    let chunk_bytes = chunks
        .iter()
        .try_fold(dtype.size() as u64, |acc, &c| acc.checked_mul(c as u64))
        .unwrap_or(u64::MAX);
    if chunk_bytes > limits.max_record_bytes {
        return Err(IngestError::over_limit(
            path,
            format!("field chunks: a chunk of {chunks:?} x {} bytes", dtype.size()),
            chunk_bytes,
            "max_record_bytes",
            limits.max_record_bytes,
        ));
    }
    let count = shape
        .iter()
        .zip(chunks)
        .try_fold(1u64, |acc, (&s, &c)| acc.checked_mul(s.div_ceil(c) as u64))
        .unwrap_or(u64::MAX);
    if count > limits.max_chunks {
        return Err(IngestError::over_limit(
            path,
            format!("field shape: {shape:?} in chunks of {chunks:?} is {count} chunks, which"),
            count,
            "max_chunks",
            limits.max_chunks,
        ));
    }
    Ok(())
}

/// The first `N` bytes of `value` (zero-padded were it shorter).
fn le_bytes<const N: usize>(value: &[u8]) -> [u8; N] {
    let mut out = [0u8; N];
    for (o, v) in out.iter_mut().zip(value) {
        *o = *v;
    }
    out
}
