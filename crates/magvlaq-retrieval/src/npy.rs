//! `.npy` files of 2-D little-endian float32 descriptors (NumPy format 1.0), so any tool
//! can read what `magvlaq embed` writes.

use std::path::Path;

use crate::atomic::write_atomic;
use crate::error::{Result, RetrievalError};

const MAGIC: &[u8] = b"\x93NUMPY";
/// Header + preamble length is padded to a multiple of this (the format's rule).
const ALIGN: usize = 64;
const PREAMBLE: usize = 10;

/// Encodes `[rows, cols]` f32 values as `.npy` bytes.
pub fn encode_npy(data: &[f32], rows: usize, cols: usize) -> Vec<u8> {
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': ({rows}, {cols}), }}");
    let total = PREAMBLE + header.len() + 1;
    header.push_str(&" ".repeat((ALIGN - total % ALIGN) % ALIGN));
    header.push('\n');
    let mut out = Vec::with_capacity(PREAMBLE + header.len() + data.len() * 4);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&[1, 0]);
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for v in data {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

/// Writes `[rows, cols]` f32 values atomically.
pub fn write_npy(path: &Path, data: &[f32], rows: usize, cols: usize) -> Result<()> {
    if data.len() != rows * cols {
        return Err(RetrievalError::Npy {
            path: path.to_path_buf(),
            reason: format!("{} values for shape ({rows}, {cols})", data.len()),
        });
    }
    write_atomic(path, &encode_npy(data, rows, cols))
}

/// Reads a 2-D `<f4` C-order `.npy` file: values and `(rows, cols)`.
pub fn read_npy(path: &Path) -> Result<(Vec<f32>, usize, usize)> {
    let bad = |reason: String| RetrievalError::Npy { path: path.to_path_buf(), reason };
    let bytes = std::fs::read(path).map_err(|e| RetrievalError::Io { path: path.to_path_buf(), source: e })?;
    if bytes.len() < PREAMBLE || &bytes[..6] != MAGIC {
        return Err(bad("missing the \\x93NUMPY magic".into()));
    }
    let (hlen, start) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, PREAMBLE),
        2 | 3 if bytes.len() >= 12 => (u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize, 12),
        v => return Err(bad(format!("unsupported format version {v}"))),
    };
    let header = bytes.get(start..start + hlen).ok_or_else(|| bad("truncated header".into()))?;
    let header = String::from_utf8_lossy(header);
    if !header.contains("'descr': '<f4'") {
        return Err(bad(format!("dtype is not <f4: {}", header.trim())));
    }
    if header.contains("'fortran_order': True") {
        return Err(bad("Fortran order is not supported".into()));
    }
    let shape =
        header.split("'shape': (").nth(1).and_then(|s| s.split(')').next()).ok_or_else(|| bad("no shape".into()))?;
    let dims: Vec<usize> = shape
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse().map_err(|_| bad(format!("bad shape entry {s:?}"))))
        .collect::<Result<_>>()?;
    let (rows, cols) = match dims.as_slice() {
        [r, c] => (*r, *c),
        _ => return Err(bad(format!("shape {dims:?} is not 2-D"))),
    };
    let body = &bytes[start + hlen..];
    if body.len() != rows * cols * 4 {
        return Err(bad(format!("{} data bytes for shape ({rows}, {cols})", body.len())));
    }
    let data = body.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    Ok((data, rows, cols))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_alignment() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("d.npy");
        let data: Vec<f32> = (0..12).map(|i| i as f32 * 0.5 - 1.0).collect();
        write_npy(&p, &data, 3, 4).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        let hlen = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
        assert_eq!((PREAMBLE + hlen) % ALIGN, 0, "header aligned to 64 bytes");
        assert!(String::from_utf8_lossy(&bytes[10..10 + hlen]).contains("'shape': (3, 4)"));
        assert_eq!(read_npy(&p).unwrap(), (data, 3, 4));
    }

    #[test]
    fn malformed_files_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bad.npy");
        std::fs::write(&p, b"not numpy at all").unwrap();
        assert!(read_npy(&p).unwrap_err().to_string().contains("bad.npy"));
        let mut b = encode_npy(&[1.0, 2.0], 1, 2);
        b.pop();
        std::fs::write(&p, b).unwrap();
        assert!(read_npy(&p).unwrap_err().to_string().contains("data bytes"));
        assert!(write_npy(&p, &[1.0], 2, 2).is_err());
    }
}
