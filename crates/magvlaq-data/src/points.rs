//! LiDAR point files: little-endian float32 records (`.bin`, `.pcd.bin`).

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{DataError, Result};
use crate::types::PointFormat;

/// The largest coordinate (metres from the sensor, on any axis) a scan may hold: no LiDAR
/// sees 10 km, and far beyond it the voxel grid's integer cell indices would wrap.
pub const MAX_POINT_COORD_M: f32 = 10_000.0;

/// The first point of `xyz` beyond [`MAX_POINT_COORD_M`] on an axis: (index, |coordinate|).
pub fn first_out_of_range(xyz: &[[f32; 3]]) -> Option<(usize, f32)> {
    xyz.iter().enumerate().find_map(|(i, p)| {
        let far = p.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        (far > MAX_POINT_COORD_M).then_some((i, far))
    })
}

/// A point cloud as plain arrays, in the sensor frame (metres).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct PointCloud {
    /// Point coordinates `[N][x, y, z]`.
    pub xyz: Vec<[f32; 3]>,
    /// Per-point intensity when the format carries it (`[N]`).
    pub intensity: Option<Vec<f32>>,
}

impl PointCloud {
    pub fn len(&self) -> usize {
        self.xyz.len()
    }
    pub fn is_empty(&self) -> bool {
        self.xyz.is_empty()
    }
}

/// Checks a point file's length against its record size without reading it; returns
/// the number of points.
pub fn check_point_file(path: &Path, format: PointFormat) -> Result<usize> {
    let len = std::fs::metadata(path).map_err(|e| DataError::io(path, e))?.len();
    if len == 0 {
        return Err(DataError::EmptyPoints { path: path.to_path_buf() });
    }
    let record = format.record_bytes();
    if len % record as u64 != 0 {
        return Err(DataError::TruncatedPoints { path: path.to_path_buf(), len, record, floats: format.floats() });
    }
    Ok((len / record as u64) as usize)
}

/// Decodes a point buffer of the given format.
pub fn decode_points(path: &Path, bytes: &[u8], format: PointFormat) -> Result<PointCloud> {
    if bytes.is_empty() {
        return Err(DataError::EmptyPoints { path: path.to_path_buf() });
    }
    let record = format.record_bytes();
    if !bytes.len().is_multiple_of(record) {
        return Err(DataError::TruncatedPoints {
            path: path.to_path_buf(),
            len: bytes.len() as u64,
            record,
            floats: format.floats(),
        });
    }
    let n = bytes.len() / record;
    let mut xyz = Vec::with_capacity(n);
    let with_intensity = format.floats() >= 4;
    let mut intensity = with_intensity.then(|| Vec::with_capacity(n));
    for (i, rec) in bytes.chunks_exact(record).enumerate() {
        let f = |k: usize| f32::from_le_bytes([rec[4 * k], rec[4 * k + 1], rec[4 * k + 2], rec[4 * k + 3]]);
        let p = [f(0), f(1), f(2)];
        if !p.iter().all(|v| v.is_finite()) {
            return Err(DataError::NonFinitePoint { path: path.to_path_buf(), index: i });
        }
        if let Some((_, distance)) = first_out_of_range(&[p]) {
            return Err(DataError::PointOutOfRange {
                path: path.to_path_buf(),
                index: i,
                distance,
                limit: MAX_POINT_COORD_M,
            });
        }
        xyz.push(p);
        if let Some(v) = intensity.as_mut() {
            v.push(f(3));
        }
    }
    Ok(PointCloud { xyz, intensity })
}

/// Reads a point file.
pub fn read_points(path: &Path, format: PointFormat) -> Result<PointCloud> {
    let bytes = std::fs::read(path).map_err(|e| DataError::io(path, e))?;
    decode_points(path, &bytes, format)
}

/// Encodes points as little-endian float32 records (writers and test fixtures).
/// Formats with more fields than xyz take intensity (or 0) and zeros after it.
pub fn encode_points(cloud: &PointCloud, format: PointFormat) -> Vec<u8> {
    let mut out = Vec::with_capacity(cloud.len() * format.record_bytes());
    for (i, p) in cloud.xyz.iter().enumerate() {
        for v in p {
            out.extend_from_slice(&v.to_le_bytes());
        }
        if format.floats() >= 4 {
            let it = cloud.intensity.as_ref().and_then(|v| v.get(i)).copied().unwrap_or(0.0);
            out.extend_from_slice(&it.to_le_bytes());
        }
        for _ in 4..format.floats() {
            out.extend_from_slice(&0f32.to_le_bytes());
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    #[test]
    fn far_points_are_refused_with_their_index() {
        // A huge but finite coordinate wrapped the voxel grid's i32 indices (HTTP 500).
        let far = PointCloud { xyz: vec![[1.0, 2.0, 3.0], [0.0, -3.0e30, 0.0]], intensity: None };
        let bytes = encode_points(&far, PointFormat::Xyz);
        let e = decode_points(Path::new("scan.bin"), &bytes, PointFormat::Xyz).unwrap_err();
        assert!(matches!(e, DataError::PointOutOfRange { index: 1, .. }), "{e}");
        assert!(e.to_string().contains("scan.bin") && e.to_string().contains("point 1"), "{e}");
        let edge = PointCloud { xyz: vec![[MAX_POINT_COORD_M, -MAX_POINT_COORD_M, 0.0]], intensity: None };
        let bytes = encode_points(&edge, PointFormat::Xyz);
        assert!(decode_points(Path::new("edge.bin"), &bytes, PointFormat::Xyz).is_ok());
        assert_eq!(first_out_of_range(&[[0.0, 0.0, 10_001.0]]), Some((0, 10_001.0)));
    }

    fn cloud() -> PointCloud {
        PointCloud { xyz: vec![[1.0, -2.0, 3.5], [0.25, 8.0, -1.0]], intensity: Some(vec![0.5, 0.75]) }
    }

    #[test]
    fn round_trips_every_format() {
        let p = PathBuf::from("x.bin");
        let c = cloud();
        let xyz = decode_points(&p, &encode_points(&c, PointFormat::Xyz), PointFormat::Xyz).unwrap();
        assert_eq!(xyz.xyz, c.xyz);
        assert!(xyz.intensity.is_none());
        for f in [PointFormat::Xyzi, PointFormat::NuScenes5] {
            let bytes = encode_points(&c, f);
            assert_eq!(bytes.len(), 2 * f.record_bytes());
            assert_eq!(decode_points(&p, &bytes, f).unwrap(), c);
        }
    }

    #[test]
    fn truncation_and_nan_are_named() {
        let p = PathBuf::from("/data/0000000001.bin");
        let mut bytes = encode_points(&cloud(), PointFormat::Xyz);
        bytes.pop();
        let e = decode_points(&p, &bytes, PointFormat::Xyz).unwrap_err().to_string();
        assert!(e.contains("0000000001.bin") && e.contains("23 bytes") && e.contains("12-byte"), "{e}");
        // An empty file (issue 18: it passed `inspect --deep` and failed later, unnamed).
        let e = decode_points(&p, &[], PointFormat::Xyzi).unwrap_err();
        assert!(matches!(e, DataError::EmptyPoints { .. }) && e.to_string().contains("0000000001.bin"), "{e}");
        let bad = PointCloud { xyz: vec![[0.0, f32::NAN, 0.0]], intensity: None };
        let e = decode_points(&p, &encode_points(&bad, PointFormat::Xyz), PointFormat::Xyz).unwrap_err();
        assert!(matches!(e, DataError::NonFinitePoint { index: 0, .. }));
    }
}
