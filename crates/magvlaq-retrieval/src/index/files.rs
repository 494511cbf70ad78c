//! Reading and writing the files of one index generation: values as raw little-endian
//! rows, tile metadata as JSON lines, every file written atomically with its sha256 and
//! read back against it.

use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use half::f16;
use sha2::{Digest, Sha256};

use super::schema::{Dtype, FileEntry};
use super::tiles::TileMeta;
use crate::atomic::{write_atomic, write_atomic_with};
use crate::error::{Result, RetrievalError};

/// Values converted per write.
const WRITE_CHUNK_VALUES: usize = 1 << 20;
/// Bytes read per chunk when loading (hashed and converted as they arrive).
const READ_CHUNK: usize = 8 << 20;

/// Stored descriptor values of one index.
#[derive(Debug, Clone, PartialEq)]
pub enum Values {
    F32(Vec<f32>),
    F16(Vec<f16>),
    /// int8 rows of width `dim` with one scale per row ([`crate::quant`]).
    I8 {
        q: Vec<i8>,
        scales: Vec<f32>,
        dim: usize,
    },
}

impl Values {
    /// Stores `rows` (`[n, dim]` f32) as `dtype`.
    pub fn from_f32(rows: &[f32], dim: usize, dtype: Dtype) -> Self {
        let mut v = Self::empty(dtype, dim, rows.len());
        v.extend_f32(rows);
        v
    }

    /// No values yet, room for `capacity`.
    fn empty(dtype: Dtype, dim: usize, capacity: usize) -> Self {
        match dtype {
            Dtype::F32 => Self::F32(Vec::with_capacity(capacity)),
            Dtype::F16 => Self::F16(Vec::with_capacity(capacity)),
            Dtype::I8 => {
                Self::I8 { q: Vec::with_capacity(capacity), scales: Vec::with_capacity(capacity / dim.max(1)), dim }
            }
        }
    }

    pub fn dtype(&self) -> Dtype {
        match self {
            Self::F32(_) => Dtype::F32,
            Self::F16(_) => Dtype::F16,
            Self::I8 { .. } => Dtype::I8,
        }
    }

    /// Number of stored values.
    pub fn len(&self) -> usize {
        match self {
            Self::F32(v) => v.len(),
            Self::F16(v) => v.len(),
            Self::I8 { q, .. } => q.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Appends `rows` (f32), converted to the stored type.
    pub fn extend_f32(&mut self, rows: &[f32]) {
        match self {
            Self::F32(v) => v.extend_from_slice(rows),
            Self::F16(v) => v.extend(rows.iter().map(|&x| f16::from_f32(x))),
            Self::I8 { q, scales, dim } => crate::quant::quantize_rows(rows, *dim, q, scales),
        }
    }

    /// Appends values of the same type (converting otherwise, through f32 rows).
    pub fn extend_values(&mut self, other: &Values) {
        match (&mut *self, other) {
            (Self::F32(a), Self::F32(b)) => a.extend_from_slice(b),
            (Self::F16(a), Self::F16(b)) => a.extend_from_slice(b),
            (Self::I8 { q, scales, .. }, Self::I8 { q: bq, scales: bs, .. }) => {
                q.extend_from_slice(bq);
                scales.extend_from_slice(bs);
            }
            (_, other) => {
                // Mixed types: through f32 rows of the int8 side's width (any width
                // serves f32 and f16).
                let dim = [&*self, other].iter().find_map(|v| v.row_width()).unwrap_or(1);
                let wide: Vec<f32> = (0..other.len() / dim).flat_map(|r| other.row_f32(r, dim)).collect();
                self.extend_f32(&wide);
            }
        }
    }

    /// The row width the values carry (int8 only).
    fn row_width(&self) -> Option<usize> {
        match self {
            Self::I8 { dim, .. } => Some(*dim),
            _ => None,
        }
    }

    /// Keeps the first `n` values (whole rows for int8).
    pub fn truncate(&mut self, n: usize) {
        match self {
            Self::F32(v) => v.truncate(n),
            Self::F16(v) => v.truncate(n),
            Self::I8 { q, scales, dim } => {
                q.truncate(n);
                scales.truncate(n / (*dim).max(1));
            }
        }
    }

    /// Row `r` as f32 (`dim` values).
    pub fn row_f32(&self, r: usize, dim: usize) -> Vec<f32> {
        match self {
            Self::F32(v) => v[r * dim..(r + 1) * dim].to_vec(),
            Self::F16(v) => v[r * dim..(r + 1) * dim].iter().map(|x| x.to_f32()).collect(),
            Self::I8 { q, scales, .. } => q[r * dim..(r + 1) * dim].iter().map(|&b| b as f32 * scales[r]).collect(),
        }
    }

    /// Writes the little-endian bytes of the file, chunk by chunk.
    fn write_le(&self, out: &mut dyn Write) -> std::io::Result<()> {
        let mut buf = Vec::with_capacity(WRITE_CHUNK_VALUES * 4);
        match self {
            Self::F32(v) => {
                for chunk in v.chunks(WRITE_CHUNK_VALUES) {
                    buf.clear();
                    buf.extend(chunk.iter().flat_map(|x| x.to_le_bytes()));
                    out.write_all(&buf)?;
                }
            }
            Self::F16(v) => {
                for chunk in v.chunks(WRITE_CHUNK_VALUES) {
                    buf.clear();
                    buf.extend(chunk.iter().flat_map(|x| x.to_le_bytes()));
                    out.write_all(&buf)?;
                }
            }
            Self::I8 { q, scales, .. } => {
                for chunk in q.chunks(WRITE_CHUNK_VALUES) {
                    buf.clear();
                    buf.extend(chunk.iter().map(|&b| b as u8));
                    out.write_all(&buf)?;
                }
                for chunk in scales.chunks(WRITE_CHUNK_VALUES) {
                    buf.clear();
                    buf.extend(chunk.iter().flat_map(|x| x.to_le_bytes()));
                    out.write_all(&buf)?;
                }
            }
        }
        Ok(())
    }
}

/// Lower-case hex sha256.
pub fn sha256_hex(bytes: &[u8]) -> String {
    hex(&Sha256::digest(bytes))
}

fn hex(digest: &[u8]) -> String {
    digest.iter().map(|b| format!("{b:02x}")).collect()
}

/// File name of a generation's file: `descriptors-000003.f32`.
pub fn generation_name(stem: &str, generation: u64, ext: &str) -> String {
    format!("{stem}-{generation:06}.{ext}")
}

/// Writes `bytes` as `dir/name` atomically and returns its entry.
pub fn write_entry(dir: &Path, name: &str, bytes: &[u8]) -> Result<FileEntry> {
    write_atomic(dir.join(name), bytes)?;
    Ok(FileEntry { name: name.to_string(), bytes: bytes.len() as u64, sha256: sha256_hex(bytes) })
}

/// Writes the descriptor values, streamed (hashed as written, no copy of the matrix).
pub fn write_values(dir: &Path, name: &str, values: &Values) -> Result<FileEntry> {
    let mut hasher = Sha256::new();
    let mut bytes = 0u64;
    write_atomic_with(dir.join(name), &mut |file: &mut dyn Write| {
        values.write_le(&mut HashingWriter { inner: file, hasher: &mut hasher, bytes: &mut bytes })
    })?;
    Ok(FileEntry { name: name.to_string(), bytes, sha256: hex(&hasher.finalize()) })
}

/// Passes bytes through to `inner`, hashing and counting them.
struct HashingWriter<'a, 'b> {
    inner: &'a mut dyn Write,
    hasher: &'b mut Sha256,
    bytes: &'b mut u64,
}

impl Write for HashingWriter<'_, '_> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.hasher.update(&buf[..n]);
        *self.bytes += n as u64;
        Ok(n)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}

/// Writes the tile metadata, one JSON object per line.
pub fn write_tiles(dir: &Path, name: &str, tiles: &[TileMeta]) -> Result<FileEntry> {
    let mut out = Vec::with_capacity(tiles.len() * 160);
    for t in tiles {
        serde_json::to_writer(&mut out, t)?;
        out.push(b'\n');
    }
    write_entry(dir, name, &out)
}

fn corrupt(path: &Path, reason: impl Into<String>) -> RetrievalError {
    RetrievalError::IndexCorrupt { path: path.to_path_buf(), reason: reason.into() }
}

/// Opens `dir/entry.name`, checking that its size is the recorded one.
fn open_checked(dir: &Path, entry: &FileEntry) -> Result<(PathBuf, std::fs::File)> {
    check_name(dir, &entry.name)?;
    let path = dir.join(&entry.name);
    let file = std::fs::File::open(&path).map_err(|e| match e.kind() {
        std::io::ErrorKind::NotFound => corrupt(&path, "the file named by schema.json is missing"),
        _ => RetrievalError::Io { path: path.clone(), source: e },
    })?;
    let len = file.metadata().map_err(|e| RetrievalError::Io { path: path.clone(), source: e })?.len();
    if len != entry.bytes {
        return Err(corrupt(
            &path,
            format!("{len} bytes, schema.json records {} (truncated or replaced)", entry.bytes),
        ));
    }
    Ok((path, file))
}

/// A schema names files inside its own folder only.
fn check_name(dir: &Path, name: &str) -> Result<()> {
    let ok = !name.is_empty() && !name.contains(['/', '\\']) && name != "." && name != "..";
    if ok {
        Ok(())
    } else {
        Err(corrupt(&dir.join(super::schema::SCHEMA_FILE), format!("file name {name:?} is not a plain name")))
    }
}

fn check_digest(path: &Path, entry: &FileEntry, hasher: Sha256) -> Result<()> {
    let found = hex(&hasher.finalize());
    if found != entry.sha256 {
        return Err(corrupt(
            path,
            format!("checksum mismatch (sha256 {found}, schema.json records {}): the file is damaged", entry.sha256),
        ));
    }
    Ok(())
}

/// Reads a whole file, verifying size and sha256.
pub fn read_entry(dir: &Path, entry: &FileEntry) -> Result<Vec<u8>> {
    let (path, mut file) = open_checked(dir, entry)?;
    let mut bytes = Vec::with_capacity(entry.bytes as usize);
    file.read_to_end(&mut bytes).map_err(|e| RetrievalError::Io { path: path.clone(), source: e })?;
    let mut h = Sha256::new();
    h.update(&bytes);
    check_digest(&path, entry, h)?;
    Ok(bytes)
}

/// Reads the descriptor values (`rows` x `dim` of `dtype`, and the row scales of int8),
/// verifying size and sha256 while streaming, without holding the raw bytes and the
/// values at once.
pub fn read_values(dir: &Path, entry: &FileEntry, dtype: Dtype, rows: usize, dim: usize) -> Result<Values> {
    let (path, mut file) = open_checked(dir, entry)?;
    let values = rows.checked_mul(dim).ok_or_else(|| corrupt(&path, "rows x dim overflows"))?;
    let expected = dtype
        .file_bytes(rows, dim)
        .ok_or_else(|| corrupt(&path, format!("{values} values of {} bytes overflow a file size", dtype.bytes())))?;
    if entry.bytes != expected {
        return Err(corrupt(&path, format!("{} bytes, rows x dim needs {expected}", entry.bytes)));
    }
    let mut h = Sha256::new();
    let mut out = Values::empty(dtype, dim, values);
    // int8: the first `values` bytes are the rows, the rest the scales.
    let mut scale_bytes: Vec<u8> = Vec::new();
    let mut buf = vec![0u8; READ_CHUNK];
    loop {
        let n = read_full(&mut file, &mut buf).map_err(|e| RetrievalError::Io { path: path.clone(), source: e })?;
        if n == 0 {
            break;
        }
        let chunk = &buf[..n];
        h.update(chunk);
        // READ_CHUNK is a multiple of both element sizes and read_full fills whole
        // chunks, so only the last chunk may be short, and the size was checked above.
        match &mut out {
            Values::F32(v) => {
                v.extend(chunk.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])));
            }
            Values::F16(v) => v.extend(chunk.chunks_exact(2).map(|b| f16::from_le_bytes([b[0], b[1]]))),
            Values::I8 { q, .. } => {
                let take = (values - q.len()).min(chunk.len());
                q.extend(chunk[..take].iter().map(|&b| b as i8));
                scale_bytes.extend_from_slice(&chunk[take..]);
            }
        }
    }
    check_digest(&path, entry, h)?;
    if let Values::I8 { scales, .. } = &mut out {
        scales.extend(scale_bytes.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])));
        if scales.len() != rows {
            return Err(corrupt(&path, format!("read {} row scales, expected {rows}", scales.len())));
        }
    }
    if out.len() != values {
        return Err(corrupt(&path, format!("read {} values, expected {values}", out.len())));
    }
    Ok(out)
}

/// Reads until `buf` is full or the file ends; returns the bytes read.
fn read_full(file: &mut std::fs::File, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match file.read(&mut buf[n..]) {
            Ok(0) => break,
            Ok(m) => n += m,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(n)
}

/// Reads and parses the tile metadata.
pub fn read_tiles(dir: &Path, entry: &FileEntry, rows: usize) -> Result<Vec<TileMeta>> {
    let bytes = read_entry(dir, entry)?;
    let path = dir.join(&entry.name);
    let text = std::str::from_utf8(&bytes).map_err(|e| corrupt(&path, format!("not UTF-8: {e}")))?;
    let mut tiles = Vec::with_capacity(rows);
    for (i, line) in text.lines().enumerate() {
        let t: TileMeta = serde_json::from_str(line).map_err(|e| corrupt(&path, format!("line {}: {e}", i + 1)))?;
        // The checksum only says the file is as written; a file edited with its checksum
        // recomputed must still hold rows the writer would have accepted.
        if let Some(reason) = t.problem() {
            return Err(corrupt(&path, format!("line {}: {reason}", i + 1)));
        }
        tiles.push(t);
    }
    if tiles.len() != rows {
        return Err(corrupt(&path, format!("{} tiles, schema.json records {rows} rows", tiles.len())));
    }
    Ok(tiles)
}
