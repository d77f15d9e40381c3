//! What an upload is, from its bytes: an MCAP file, a zip or a tar. Archives are checked
//! entry by entry before anything is unpacked (no absolute or `..` paths, no links, no
//! device files, bounded entry count and size), and unpacked by hand, never by the archive
//! library's own extraction, so that nothing lands outside the job's directory.

use std::fs::File;
use std::io::{Read, Seek};
use std::path::{Component, Path, PathBuf};

use touchline_ingest::Limits;
use touchline_ingest::{SourceKind, Systems};
use touchline_store::CollectionSystem;

use crate::error::{ApiError, Result};

const MCAP_MAGIC: &[u8] = b"\x89MCAP0\r\n";

/// The container of an upload.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Container {
    /// One MCAP file (a ROS 2 bag of one file).
    Mcap,
    /// A zip archive.
    Zip,
    /// A tar archive (uncompressed).
    Tar,
}

impl Container {
    pub(crate) fn as_str(self) -> &'static str {
        match self {
            Container::Mcap => "mcap",
            Container::Zip => "zip",
            Container::Tar => "tar",
        }
    }

    pub(crate) fn parse(s: &str) -> Option<Self> {
        match s {
            "mcap" => Some(Container::Mcap),
            "zip" => Some(Container::Zip),
            "tar" => Some(Container::Tar),
            _ => None,
        }
    }
}

/// How a job turns the upload into a path that ingest reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Layout {
    /// Ingest the file as it is (an MCAP file, a zarr zip store).
    AsIs,
    /// Unpack the archive, then ingest the folder.
    Unpack,
}

impl Layout {
    pub(crate) fn as_str(self) -> &'static str {
        match self {
            Layout::AsIs => "as-is",
            Layout::Unpack => "unpack",
        }
    }

    pub(crate) fn parse(s: &str) -> Option<Self> {
        match s {
            "as-is" => Some(Layout::AsIs),
            "unpack" => Some(Layout::Unpack),
            _ => None,
        }
    }
}

/// What inspection found.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct Inspected {
    pub(crate) container: Container,
    /// The system the client named (checked against the format); none: the ingest files the
    /// episodes by the recording (its format, a LeRobot `robot_type`).
    pub(crate) system: Option<CollectionSystem>,
    /// The recording's format.
    pub(crate) format: SourceKind,
    pub(crate) layout: Layout,
    /// What the system was recognised by.
    pub(crate) evidence: String,
}

/// The container `head` (the first bytes of the upload) starts.
pub(crate) fn sniff(head: &[u8]) -> Option<Container> {
    if head.starts_with(MCAP_MAGIC) {
        return Some(Container::Mcap);
    }
    if head.starts_with(b"PK\x03\x04") || head.starts_with(b"PK\x05\x06") {
        return Some(Container::Zip);
    }
    if head.get(257..262) == Some(b"ustar") {
        return Some(Container::Tar);
    }
    None
}

fn refuse(entry: &str, why: &str) -> ApiError {
    ApiError::Unprocessable(format!("archive entry {entry:?}: {why}; nothing was stored"))
}

/// The entry's path as a relative path inside the archive, or why not.
fn safe_path(name: &str) -> Result<PathBuf> {
    if name.contains('\0') {
        return Err(refuse(name, "a path with a NUL byte"));
    }
    let path = Path::new(name);
    let mut clean = PathBuf::new();
    for component in path.components() {
        match component {
            Component::Normal(part) => clean.push(part),
            Component::CurDir => {}
            Component::ParentDir | Component::RootDir | Component::Prefix(_) => {
                return Err(refuse(name, "a path outside the archive (absolute or with `..`)"));
            }
        }
    }
    if name.starts_with('/') || name.starts_with('\\') || name.contains(":\\") {
        return Err(refuse(name, "a path outside the archive (absolute or with `..`)"));
    }
    Ok(clean)
}

/// One checked entry.
#[derive(Debug, Clone)]
struct Entry {
    name: String,
    path: PathBuf,
    is_dir: bool,
    size: u64,
}

struct Budget<'a> {
    limits: &'a Limits,
    entries: u64,
    bytes: u64,
}

impl Budget<'_> {
    fn add(&mut self, name: &str, size: u64, compressed: Option<u64>) -> Result<()> {
        self.entries += 1;
        if self.entries > self.limits.max_archive_entries as u64 {
            return Err(refuse(
                name,
                &format!(
                    "the archive has more than {} entries (ingest.limits.max_archive_entries)",
                    self.limits.max_archive_entries
                ),
            ));
        }
        self.bytes = self.bytes.saturating_add(size);
        if self.bytes > self.limits.max_archive_bytes {
            return Err(refuse(
                name,
                &format!(
                    "the archive expands past {} bytes (ingest.limits.max_archive_bytes)",
                    self.limits.max_archive_bytes
                ),
            ));
        }
        if let Some(compressed) = compressed
            && size > 16 << 20
            && size / compressed.max(1) > self.limits.max_compression_ratio
        {
            return Err(refuse(
                name,
                &format!(
                    "expands {}-fold, past ingest.limits.max_compression_ratio = {}",
                    size / compressed.max(1),
                    self.limits.max_compression_ratio
                ),
            ));
        }
        Ok(())
    }
}

const S_IFMT: u32 = 0o170_000;
const S_IFREG: u32 = 0o100_000;
const S_IFDIR: u32 = 0o040_000;
const S_IFLNK: u32 = 0o120_000;

fn zip_entries<R: Read + Seek>(reader: R, limits: &Limits) -> Result<Vec<Entry>> {
    let mut archive = zip::ZipArchive::new(reader)
        .map_err(|e| ApiError::Unprocessable(format!("not a readable zip archive: {e}")))?;
    let mut budget = Budget {
        limits,
        entries: 0,
        bytes: 0,
    };
    let mut entries = Vec::with_capacity(archive.len().min(1 << 16));
    for i in 0..archive.len() {
        let file = archive
            .by_index_raw(i)
            .map_err(|e| ApiError::Unprocessable(format!("zip entry {i}: {e}")))?;
        let name = file.name().to_owned();
        let path = safe_path(&name)?;
        let mode = file.unix_mode().map(|m| m & S_IFMT);
        match mode {
            Some(S_IFLNK) => return Err(refuse(&name, "a symbolic link")),
            Some(m) if m != 0 && m != S_IFREG && m != S_IFDIR => {
                return Err(refuse(&name, "a device file, FIFO or socket"));
            }
            _ => {}
        }
        budget.add(&name, file.size(), Some(file.compressed_size()))?;
        entries.push(Entry {
            is_dir: file.is_dir(),
            name,
            path,
            size: file.size(),
        });
    }
    Ok(entries)
}

fn tar_entries<R: Read>(reader: R, limits: &Limits) -> Result<Vec<Entry>> {
    let mut archive = tar::Archive::new(reader);
    let mut budget = Budget {
        limits,
        entries: 0,
        bytes: 0,
    };
    let mut entries = Vec::new();
    let all = archive
        .entries()
        .map_err(|e| ApiError::Unprocessable(format!("not a readable tar archive: {e}")))?;
    for entry in all {
        let entry = entry.map_err(|e| ApiError::Unprocessable(format!("not a readable tar archive: {e}")))?;
        let name = String::from_utf8_lossy(&entry.path_bytes()).into_owned();
        let path = safe_path(&name)?;
        let kind = entry.header().entry_type();
        let is_dir = match kind {
            tar::EntryType::Regular | tar::EntryType::Continuous => false,
            tar::EntryType::Directory => true,
            tar::EntryType::XGlobalHeader | tar::EntryType::XHeader => continue,
            tar::EntryType::Symlink | tar::EntryType::Link => {
                return Err(refuse(&name, "a symbolic or hard link"));
            }
            tar::EntryType::Char | tar::EntryType::Block | tar::EntryType::Fifo => {
                return Err(refuse(&name, "a device file or FIFO"));
            }
            other => return Err(refuse(&name, &format!("an entry of type {other:?}"))),
        };
        let size = entry.size();
        budget.add(&name, size, None)?;
        entries.push(Entry {
            name,
            path,
            is_dir,
            size,
        });
    }
    Ok(entries)
}

/// An MCAP file ends with its magic after the footer; a file cut short does not.
fn check_mcap_end(path: &Path) -> Result<()> {
    use std::io::SeekFrom;
    let mut file = open(path)?;
    let len = file.seek(SeekFrom::End(0)).map_err(ApiError::io(path))?;
    let mut tail = [0u8; 8];
    if len >= 2 * MCAP_MAGIC.len() as u64 {
        file.seek(SeekFrom::End(-8)).map_err(ApiError::io(path))?;
        file.read_exact(&mut tail).map_err(ApiError::io(path))?;
    }
    if tail != MCAP_MAGIC {
        return Err(ApiError::Unprocessable(format!(
            "the MCAP file is truncated: its {len} bytes do not end with the MCAP magic (a footer and \\x89MCAP0\\r\\n); \
             upload it whole or resume the upload; nothing was stored"
        )));
    }
    Ok(())
}

fn open(path: &Path) -> Result<File> {
    File::open(path).map_err(ApiError::io(path))
}

/// Checks the upload at `path` (a file whose first bytes sniffed as `container`) and says
/// which format it is; `claimed` is the system the client named, if any, which must record
/// that format (`systems`: every system alike, a lab's own included).
pub(crate) fn inspect(
    path: &Path,
    container: Container,
    claimed: Option<CollectionSystem>,
    systems: Systems<'_>,
    limits: &Limits,
) -> Result<Inspected> {
    let (format, layout, evidence) = match container {
        Container::Mcap => {
            check_mcap_end(path)?;
            (SourceKind::Bag, Layout::AsIs, "an MCAP file".to_owned())
        }
        Container::Zip | Container::Tar => {
            let entries = if container == Container::Zip {
                zip_entries(std::io::BufReader::new(open(path)?), limits)?
            } else {
                tar_entries(std::io::BufReader::new(open(path)?), limits)?
            };
            recognise(container, &entries)?
        }
    };
    if let Some(claimed) = claimed
        && let Some(why) = systems.refuse(claimed, format)
    {
        return Err(ApiError::Unprocessable(format!(
            "system={claimed}, but {why} ({evidence}); nothing was stored"
        )));
    }
    Ok(Inspected {
        container,
        system: claimed,
        format,
        layout,
        evidence,
    })
}

fn recognise(container: Container, entries: &[Entry]) -> Result<(SourceKind, Layout, String)> {
    let files = || entries.iter().filter(|e| !e.is_dir);
    let has = |suffix: &str| {
        files().find(|e| {
            let name = e.path.to_string_lossy();
            name == suffix.trim_start_matches('/') || name.ends_with(suffix)
        })
    };
    // A zarr zip store (UMI's replay_buffer.zarr.zip): the archive itself is the dataset.
    let root_zgroup = files().any(|e| e.path == Path::new(".zgroup"));
    if container == Container::Zip
        && root_zgroup
        && files().any(|e| e.path.starts_with("data") || e.path.starts_with("meta"))
    {
        return Ok((SourceKind::ReplayBuffer, Layout::AsIs, "a zarr zip store".into()));
    }
    if let Some(e) = has("/meta/info.json") {
        return Ok((SourceKind::LeRobot, Layout::Unpack, format!("found {}", e.name)));
    }
    if let Some(e) = has("/.zgroup") {
        return Ok((SourceKind::ReplayBuffer, Layout::Unpack, format!("found {}", e.name)));
    }
    if let Some(e) = has("/camera_trajectory.csv") {
        return Ok((SourceKind::Trajectory, Layout::Unpack, format!("found {}", e.name)));
    }
    if let Some(e) = files().find(|e| e.path.extension().is_some_and(|x| x == "mcap")) {
        return Ok((SourceKind::Bag, Layout::Unpack, format!("found {}", e.name)));
    }
    Err(ApiError::Unprocessable(format!(
        "the {} archive holds no LeRobot dataset (meta/info.json), UMI replay buffer (.zgroup), \
         SLAM-UMI output (camera_trajectory.csv) or MCAP file; nothing was stored",
        container.as_str()
    )))
}

fn write_entry(dest: &Path, entry: &Entry, reader: &mut dyn Read, written: &mut u64, limits: &Limits) -> Result<()> {
    let target = dest.join(&entry.path);
    if entry.is_dir {
        return std::fs::create_dir_all(&target).map_err(ApiError::io(target));
    }
    if let Some(parent) = target.parent() {
        std::fs::create_dir_all(parent).map_err(ApiError::io(parent))?;
    }
    let mut out = File::create(&target).map_err(ApiError::io(&target))?;
    // The header's size was checked against the limits; the bytes are bounded by it as they
    // are written, in case the header lied.
    let bound = entry.size.min(limits.max_archive_bytes.saturating_sub(*written));
    let copied = std::io::copy(&mut reader.take(bound.saturating_add(1)), &mut out).map_err(ApiError::io(&target))?;
    *written += copied;
    if copied > bound {
        return Err(refuse(&entry.name, "expands past what its header says"));
    }
    Ok(())
}

/// Unpacks the checked archive at `path` into `dest` (which must be empty).
pub(crate) fn unpack(path: &Path, container: Container, dest: &Path, limits: &Limits) -> Result<()> {
    std::fs::create_dir_all(dest).map_err(ApiError::io(dest))?;
    let mut written = 0u64;
    match container {
        Container::Mcap => Ok(()),
        Container::Zip => {
            let entries = zip_entries(std::io::BufReader::new(open(path)?), limits)?;
            let mut archive = zip::ZipArchive::new(std::io::BufReader::new(open(path)?))
                .map_err(|e| ApiError::Unprocessable(format!("not a readable zip archive: {e}")))?;
            for (i, entry) in entries.iter().enumerate() {
                let mut file = archive
                    .by_index(i)
                    .map_err(|e| ApiError::Unprocessable(format!("zip entry {:?}: {e}", entry.name)))?;
                write_entry(dest, entry, &mut file, &mut written, limits)?;
            }
            Ok(())
        }
        Container::Tar => {
            let mut archive = tar::Archive::new(std::io::BufReader::new(open(path)?));
            let all = archive
                .entries()
                .map_err(|e| ApiError::Unprocessable(format!("not a readable tar archive: {e}")))?;
            let mut budget = Budget {
                limits,
                entries: 0,
                bytes: 0,
            };
            for entry in all {
                let mut entry =
                    entry.map_err(|e| ApiError::Unprocessable(format!("not a readable tar archive: {e}")))?;
                let name = String::from_utf8_lossy(&entry.path_bytes()).into_owned();
                let kind = entry.header().entry_type();
                if matches!(kind, tar::EntryType::XGlobalHeader | tar::EntryType::XHeader) {
                    continue;
                }
                // Checked again here: the file could have changed since inspection.
                let checked = Entry {
                    path: safe_path(&name)?,
                    is_dir: match kind {
                        tar::EntryType::Regular | tar::EntryType::Continuous => false,
                        tar::EntryType::Directory => true,
                        _ => return Err(refuse(&name, "a link, device file or FIFO")),
                    },
                    size: entry.size(),
                    name,
                };
                budget.add(&checked.name, checked.size, None)?;
                write_entry(dest, &checked, &mut entry, &mut written, limits)?;
            }
            Ok(())
        }
    }
}

/// The folder ingest should read in an unpacked archive: the only folder at its top where
/// there is exactly one and nothing else, else the top itself.
pub(crate) fn dataset_root(dest: &Path) -> Result<PathBuf> {
    let mut children = std::fs::read_dir(dest)
        .map_err(ApiError::io(dest))?
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            !p.file_name()
                .is_some_and(|n| n.to_string_lossy().starts_with("__MACOSX"))
        });
    match (children.next(), children.next()) {
        (Some(only), None) if only.is_dir() => Ok(only),
        _ => Ok(dest.to_owned()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write as _;

    fn zip_of(entries: &[(&str, &[u8])]) -> Vec<u8> {
        let mut out = std::io::Cursor::new(Vec::new());
        let mut zip = zip::ZipWriter::new(&mut out);
        for (name, bytes) in entries {
            zip.start_file(*name, zip::write::SimpleFileOptions::default()).unwrap();
            zip.write_all(bytes).unwrap();
        }
        zip.finish().unwrap();
        out.into_inner()
    }

    #[test]
    fn sniffs_the_three_containers() {
        assert_eq!(sniff(b"\x89MCAP0\r\n\x01"), Some(Container::Mcap));
        assert_eq!(sniff(&zip_of(&[("a", b"x")])), Some(Container::Zip));
        let mut tar = tar::Builder::new(Vec::new());
        let mut header = tar::Header::new_ustar();
        header.set_size(1);
        tar.append_data(&mut header, "a", &b"x"[..]).unwrap();
        assert_eq!(sniff(&tar.into_inner().unwrap()), Some(Container::Tar));
        assert_eq!(sniff(b"garbage, not a recording"), None);
    }

    #[test]
    fn zip_slip_and_absolute_paths_are_refused_by_name() {
        let limits = Limits::default();
        for name in ["../evil.txt", "ds/../../evil.txt", "/etc/passwd"] {
            let bytes = zip_of(&[("ds/meta/info.json", b"{}"), (name, b"x")]);
            let err = zip_entries(std::io::Cursor::new(bytes), &limits).unwrap_err();
            assert!(matches!(err, ApiError::Unprocessable(_)), "{err}");
            assert!(
                err.to_string().contains(name) && err.to_string().contains("outside the archive"),
                "{err}"
            );
        }
    }

    #[test]
    fn too_many_entries_or_bytes_are_refused() {
        let limits = Limits {
            max_archive_entries: 2,
            ..Limits::default()
        };
        let bytes = zip_of(&[("a", b"1"), ("b", b"2"), ("c", b"3")]);
        let err = zip_entries(std::io::Cursor::new(bytes), &limits).unwrap_err();
        assert!(
            err.to_string().contains("\"c\"") && err.to_string().contains("max_archive_entries"),
            "{err}"
        );
        let limits = Limits {
            max_archive_bytes: 10,
            ..Limits::default()
        };
        let bytes = zip_of(&[("a", b"123456"), ("b", b"123456")]);
        let err = zip_entries(std::io::Cursor::new(bytes), &limits).unwrap_err();
        assert!(err.to_string().contains("max_archive_bytes"), "{err}");
    }

    #[test]
    fn tar_links_and_devices_are_refused() {
        let mut tar = tar::Builder::new(Vec::new());
        let mut header = tar::Header::new_ustar();
        header.set_entry_type(tar::EntryType::Symlink);
        header.set_size(0);
        tar.append_link(&mut header, "ds/meta/info.json", "/etc/passwd")
            .unwrap();
        let bytes = tar.into_inner().unwrap();
        let err = tar_entries(std::io::Cursor::new(bytes), &Limits::default()).unwrap_err();
        assert!(
            err.to_string().contains("ds/meta/info.json") && err.to_string().contains("link"),
            "{err}"
        );
        let mut tar = tar::Builder::new(Vec::new());
        let mut header = tar::Header::new_ustar();
        header.set_entry_type(tar::EntryType::Fifo);
        header.set_size(0);
        tar.append_data(&mut header, "pipe", std::io::empty()).unwrap();
        let err = tar_entries(std::io::Cursor::new(tar.into_inner().unwrap()), &Limits::default()).unwrap_err();
        assert!(err.to_string().contains("FIFO"), "{err}");
    }

    #[test]
    fn systems_are_recognised_from_entry_names() {
        let limits = Limits::default();
        let check = |entries: &[(&str, &[u8])]| {
            let found = zip_entries(std::io::Cursor::new(zip_of(entries)), &limits).unwrap();
            recognise(Container::Zip, &found).map(|(s, l, _)| (s, l))
        };
        assert_eq!(
            check(&[("pick/meta/info.json", b"{}")]).unwrap(),
            (SourceKind::LeRobot, Layout::Unpack)
        );
        assert_eq!(
            check(&[(".zgroup", b"{}"), ("data/.zgroup", b"{}")]).unwrap(),
            (SourceKind::ReplayBuffer, Layout::AsIs)
        );
        assert_eq!(
            check(&[("run/camera_trajectory.csv", b"")]).unwrap(),
            (SourceKind::Trajectory, Layout::Unpack)
        );
        assert_eq!(
            check(&[("bag/bag_0.mcap", b"")]).unwrap(),
            (SourceKind::Bag, Layout::Unpack)
        );
        let err = check(&[("notes.txt", b"hi")]).unwrap_err();
        assert!(err.to_string().contains("holds no LeRobot dataset"), "{err}");
    }

    #[test]
    fn unpacking_stays_inside_the_destination() {
        let dir = tempfile::tempdir().unwrap();
        let archive = dir.path().join("a.zip");
        std::fs::write(
            &archive,
            zip_of(&[("ds/meta/info.json", b"{}"), ("ds/data/x.bin", b"abc")]),
        )
        .unwrap();
        let dest = dir.path().join("out");
        unpack(&archive, Container::Zip, &dest, &Limits::default()).unwrap();
        assert_eq!(std::fs::read(dest.join("ds/data/x.bin")).unwrap(), b"abc");
        assert_eq!(dataset_root(&dest).unwrap(), dest.join("ds"));
    }
}
