//! A zarr v2 reader for UMI replay buffers: a directory store or a zip (zarr's ZipStore),
//! numcodecs' Blosc and Zstd compressors and imagecodecs' JPEG XL for images.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};

use serde_json::Value as Json;

use crate::blosc;
use crate::error::{IngestError, Result};

/// Where the keys of a zarr hierarchy live.
pub enum ZarrStore {
    /// A folder (`.zarr`).
    Dir(PathBuf),
    /// A zip archive (`.zarr.zip`).
    Zip {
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
    /// Opens a `.zarr` directory or a `.zarr.zip`; a zip entry that escapes the archive
    /// (absolute or `..`) is refused before anything is read.
    pub fn open(path: &Path) -> Result<Self> {
        if path.is_dir() {
            return Ok(ZarrStore::Dir(path.to_owned()));
        }
        let file = std::fs::File::open(path).map_err(|e| IngestError::io(path, e))?;
        let mut archive = zip::ZipArchive::new(file).map_err(|e| IngestError::codec(path, "zip archive", e))?;
        let mut names = BTreeMap::new();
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
            names.insert(name.trim_start_matches("./").to_owned(), index);
        }
        Ok(ZarrStore::Zip {
            path: path.to_owned(),
            archive: Box::new(archive),
            names,
        })
    }

    /// The folder or archive.
    pub fn path(&self) -> &Path {
        match self {
            ZarrStore::Dir(path) | ZarrStore::Zip { path, .. } => path,
        }
    }

    /// The bytes at `key`, or `None` when absent (a missing chunk is the fill value).
    pub fn get(&mut self, key: &str) -> Result<Option<Vec<u8>>> {
        match self {
            ZarrStore::Dir(root) => {
                let file = root.join(key);
                match std::fs::read(&file) {
                    Ok(bytes) => Ok(Some(bytes)),
                    Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
                    Err(e) => Err(IngestError::io(file, e)),
                }
            }
            ZarrStore::Zip { path, archive, names } => {
                let Some(&index) = names.get(key) else { return Ok(None) };
                let mut entry = archive
                    .by_index(index)
                    .map_err(|e| IngestError::codec(&*path, format!("zip entry {key}"), e))?;
                let mut out = Vec::with_capacity(entry.size().min(1 << 26) as usize);
                entry.read_to_end(&mut out).map_err(|e| IngestError::io(&*path, e))?;
                Ok(Some(out))
            }
        }
    }

    /// Names of the arrays under `group` (keys `group/<name>/.zarray`).
    pub fn arrays(&self, group: &str) -> Result<Vec<String>> {
        let prefix = format!("{group}/");
        let mut out = Vec::new();
        match self {
            ZarrStore::Dir(root) => {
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
                    if let Some(rest) = key.strip_prefix(&prefix) {
                        if let Some(name) = rest.strip_suffix("/.zarray") {
                            out.push(name.to_owned());
                        }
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
        let json: Json = serde_json::from_slice(&bytes).map_err(|e| IngestError::codec(&path, ".zarray", e))?;
        let field = |f: &str, expected: &str, got: String| IngestError::field(&path, f, expected, got);
        if json.get("zarr_format").and_then(Json::as_u64) != Some(2) {
            return Err(field(
                "zarr_format",
                "2",
                json.get("zarr_format").map(ToString::to_string).unwrap_or_default(),
            ));
        }
        let sizes = |f: &str| -> Result<Vec<usize>> {
            json.get(f)
                .and_then(Json::as_array)
                .map(|a| a.iter().filter_map(Json::as_u64).map(|v| v as usize).collect())
                .ok_or_else(|| field(f, "a list of sizes", "missing".into()))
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
            Compressor::Blosc => blosc::decompress(&raw).map_err(|e| IngestError::codec(&path, "blosc chunk", e))?,
            Compressor::Zstd => {
                zstd::bulk::decompress(&raw, expected).map_err(|e| IngestError::codec(&path, "zstd chunk", e))?
            }
            Compressor::Jpegxl => decode_jxl(&path, &raw)?,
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
fn decode_jxl(path: &Path, bytes: &[u8]) -> Result<Vec<u8>> {
    let image = jxl_oxide::JxlImage::builder()
        .read(bytes)
        .map_err(|e| IngestError::codec(path, "JPEG XL chunk", e))?;
    let render = image
        .render_frame(0)
        .map_err(|e| IngestError::codec(path, "JPEG XL chunk", e))?;
    let mut stream = render.stream_no_alpha();
    let mut out = vec![0u8; stream.width() as usize * stream.height() as usize * stream.channels() as usize];
    stream.write_to_buffer(&mut out);
    Ok(out)
}
/// The first `N` bytes of `value` (zero-padded were it shorter).
fn le_bytes<const N: usize>(value: &[u8]) -> [u8; N] {
    let mut out = [0u8; N];
    for (o, v) in out.iter_mut().zip(value) {
        *o = *v;
    }
    out
}
