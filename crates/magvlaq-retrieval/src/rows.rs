//! Checks and helpers on flat row-major matrices (`[rows, dim]` in a `&[f32]`, or f16 rows
//! as [`RowData`]).

use crate::error::{Result, RetrievalError};

/// Norms below this are treated as zero by [`l2_normalise_rows`] (the row is left as is).
pub const MIN_NORM: f32 = 1e-12;

/// A borrowed block of descriptors: `data` is `[rows, dim]` row-major, `dim > 0`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Descriptors<'a> {
    data: &'a [f32],
    dim: usize,
    rows: usize,
}

impl<'a> Descriptors<'a> {
    /// Views `data` as rows of `dim` floats; fails when `dim = 0` or the length is not a
    /// multiple of `dim`. Values are checked for finiteness by the searches.
    pub fn new(data: &'a [f32], dim: usize) -> Result<Self> {
        let rows = row_count("descriptors", data, dim)?;
        Ok(Self { data, dim, rows })
    }

    /// A view of a buffer already known to hold whole rows of `dim > 0` floats.
    pub(crate) fn from_checked(data: &'a [f32], dim: usize) -> Self {
        Self { data, dim, rows: data.len() / dim.max(1) }
    }

    /// The flat `[rows, dim]` buffer.
    pub fn data(&self) -> &'a [f32] {
        self.data
    }

    /// Descriptor dimension D.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Number of rows.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Whether there are no rows.
    pub fn is_empty(&self) -> bool {
        self.rows == 0
    }
}

/// Number of rows of a `[rows, dim]` buffer, checking `dim > 0` and that the length is a
/// whole number of rows.
pub fn row_count(what: &'static str, data: &[f32], dim: usize) -> Result<usize> {
    if dim == 0 {
        return Err(RetrievalError::ZeroDimension);
    }
    if !data.len().is_multiple_of(dim) {
        return Err(RetrievalError::RaggedBuffer { what, len: data.len(), dim });
    }
    Ok(data.len() / dim)
}

/// Database rows in one of the supported storage types, `[N, dim]` row-major either way.
/// f16 rows are widened to f32 block by block when searched (exactly: every f16 is an f32).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RowData<'a> {
    /// f32 rows.
    F32(&'a [f32]),
    /// IEEE half-precision rows.
    F16(&'a [half::f16]),
    /// int8 rows with one scale per row ([`crate::quant`]).
    I8 {
        /// `[N, dim]`.
        q: &'a [i8],
        /// `[N]`.
        scales: &'a [f32],
    },
}

impl RowData<'_> {
    /// Number of scalars (`N * dim`).
    pub fn len(&self) -> usize {
        match self {
            Self::F32(d) => d.len(),
            Self::F16(d) => d.len(),
            Self::I8 { q, .. } => q.len(),
        }
    }

    /// Whether there are no scalars.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Number of rows of dimension `dim`, checking `dim > 0` and whole rows.
    pub fn rows(&self, dim: usize) -> Result<usize> {
        if dim == 0 {
            return Err(RetrievalError::ZeroDimension);
        }
        let len = self.len();
        if !len.is_multiple_of(dim) {
            return Err(RetrievalError::RaggedBuffer { what: "database rows", len, dim });
        }
        Ok(len / dim)
    }

    /// Writes rows `rows` (`[rows.len(), dim]`) as f32 into `out[..rows.len() * dim]` and
    /// returns that prefix. f32 rows are borrowed, not copied (`out` is then untouched).
    ///
    /// # Panics
    /// When `rows` lies outside the data or `out` is too short: internal invariants of
    /// the callers in this crate, which check the shapes first.
    pub(crate) fn rows_f32<'s>(&'s self, rows: std::ops::Range<usize>, dim: usize, out: &'s mut [f32]) -> &'s [f32] {
        let span = rows.start * dim..rows.end * dim;
        match self {
            Self::F32(d) => &d[span],
            Self::F16(h) => {
                let out = &mut out[..span.len()];
                half::slice::HalfFloatSliceExt::convert_to_f32_slice(&h[span], out);
                out
            }
            Self::I8 { q, scales } => {
                let out = &mut out[..span.len()];
                crate::quant::dequantize_rows(&q[span], &scales[rows], dim, out);
                out
            }
        }
    }

    /// Whether reading rows as f32 needs a conversion buffer (f16 and int8 rows).
    pub(crate) fn widens(&self) -> bool {
        !matches!(self, Self::F32(_))
    }
}

/// Rows converted per block by [`squared_norms_rows`] (f16 data).
const NORM_BLOCK_ROWS: usize = 256;

/// Squared L2 norm of every row (`data`: `[N, dim]`) -> `[N]`, of the stored values (for f16,
/// the f16 values widened to f32), summed as [`squared_norms`] does. Fails on ragged data, a
/// zero dimension, and non-finite values or norms (such rows would make distances NaN).
pub fn squared_norms_rows(data: RowData<'_>, dim: usize) -> Result<Vec<f32>> {
    const WHAT: &str = "database rows";
    let n = data.rows(dim)?;
    match data {
        RowData::F32(d) => {
            check_finite(WHAT, d, dim)?;
            squared_norms(WHAT, d, dim)
        }
        RowData::F16(_) | RowData::I8 { .. } => {
            let mut out = Vec::with_capacity(n);
            let mut buf = vec![0.0f32; NORM_BLOCK_ROWS.min(n) * dim];
            let mut start = 0;
            while start < n {
                let end = (start + NORM_BLOCK_ROWS).min(n);
                let block = data.rows_f32(start..end, dim, &mut buf);
                let shift = |e: RetrievalError| match e {
                    RetrievalError::NotFinite { what, row, col, value } => {
                        RetrievalError::NotFinite { what, row: row + start, col, value }
                    }
                    RetrievalError::NormOverflow { what, row } => {
                        RetrievalError::NormOverflow { what, row: row + start }
                    }
                    other => other,
                };
                check_finite(WHAT, block, dim).map_err(shift)?;
                out.extend(squared_norms(WHAT, block, dim).map_err(shift)?);
                start = end;
            }
            Ok(out)
        }
    }
}

/// Fails on the first NaN or infinite entry of a `[rows, dim]` buffer (`dim > 0`).
pub fn check_finite(what: &'static str, data: &[f32], dim: usize) -> Result<()> {
    match data.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(i) => Err(RetrievalError::NotFinite { what, row: i / dim, col: i % dim, value: f64::from(data[i]) }),
    }
}

/// Dot product of two equal-length slices (the kernels crate's, 8 partial sums).
pub use magvlaq_kernels::knn::dot;

/// Squared L2 norm of every row of a `[rows, dim]` buffer: `[rows]`. Fails when a norm
/// overflows f32 (such rows would make distances NaN).
pub fn squared_norms(what: &'static str, data: &[f32], dim: usize) -> Result<Vec<f32>> {
    data.chunks_exact(dim)
        .enumerate()
        .map(|(row, r)| {
            let n = dot(r, r);
            if n.is_finite() {
                Ok(n)
            } else {
                Err(RetrievalError::NormOverflow { what, row })
            }
        })
        .collect()
}

/// Scales every row of a `[rows, dim]` buffer to unit L2 norm, in place. Rows with a norm
/// below [`MIN_NORM`] are left unchanged; their number is returned.
pub fn l2_normalise_rows(data: &mut [f32], dim: usize) -> usize {
    if dim == 0 {
        return 0;
    }
    let mut degenerate = 0;
    for r in data.chunks_exact_mut(dim) {
        let norm = f64::from(dot(r, r)).sqrt() as f32;
        if norm.is_finite() && norm >= MIN_NORM {
            let inv = 1.0 / norm;
            r.iter_mut().for_each(|v| *v *= inv);
        } else {
            degenerate += 1;
        }
    }
    degenerate
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_rows_and_rejects_ragged_or_zero_dim() {
        assert_eq!(row_count("x", &[0.0; 6], 3).unwrap(), 2);
        assert_eq!(row_count("x", &[], 3).unwrap(), 0);
        assert!(matches!(row_count("x", &[0.0; 5], 3), Err(RetrievalError::RaggedBuffer { len: 5, dim: 3, .. })));
        assert!(matches!(row_count("x", &[0.0; 5], 0), Err(RetrievalError::ZeroDimension)));
    }

    #[test]
    fn finds_non_finite_entry_position() {
        let err = check_finite("db", &[0.0, 1.0, 2.0, f32::NAN], 2).unwrap_err();
        assert!(matches!(err, RetrievalError::NotFinite { row: 1, col: 1, .. }));
    }

    #[test]
    fn dot_and_norms_match_naive_sums() {
        let a: Vec<f32> = (0..21).map(|i| i as f32 - 10.0).collect();
        let b: Vec<f32> = (0..21).map(|i| (i % 5) as f32).collect();
        let naive: f32 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
        assert_eq!(dot(&a, &b), naive);
        assert_eq!(squared_norms("q", &[3.0, 4.0, 1.0, 0.0], 2).unwrap(), vec![25.0, 1.0]);
        assert!(matches!(squared_norms("q", &[3e30, 0.0], 2), Err(RetrievalError::NormOverflow { row: 0, .. })));
    }

    #[test]
    fn row_data_norms_and_conversion() {
        use half::f16;
        let v = [3.0f32, 4.0, 0.5, 0.25, 1.0, 2.0];
        let h: Vec<f16> = v.iter().map(|&x| f16::from_f32(x)).collect();
        assert_eq!(squared_norms_rows(RowData::F32(&v), 2).unwrap(), vec![25.0, 0.3125, 5.0]);
        // Enough rows for several conversion blocks.
        let many: Vec<f16> = h.iter().cycle().take(6 * 200).copied().collect();
        let norms = squared_norms_rows(RowData::F16(&many), 2).unwrap();
        assert_eq!(norms.len(), 600);
        assert!(norms.chunks(3).all(|c| c == [25.0, 0.3125, 5.0]));
        let mut buf = vec![0.0f32; 4];
        assert_eq!(RowData::F16(&h).rows_f32(1..3, 2, &mut buf), &v[2..6]);
        assert!(matches!(RowData::F16(&h).rows(4), Err(RetrievalError::RaggedBuffer { .. })));
        assert!(matches!(RowData::F32(&v).rows(0), Err(RetrievalError::ZeroDimension)));
        let mut bad = many.clone();
        bad[2 * 300 + 1] = f16::INFINITY;
        let e = squared_norms_rows(RowData::F16(&bad), 2).unwrap_err();
        assert!(matches!(e, RetrievalError::NotFinite { row: 300, col: 1, .. }), "{e:?}");
    }

    #[test]
    fn normalises_rows_and_keeps_zero_rows() {
        let mut d = vec![3.0, 4.0, 0.0, 0.0];
        assert_eq!(l2_normalise_rows(&mut d, 2), 1);
        assert!((d[0] - 0.6).abs() < 1e-7 && (d[1] - 0.8).abs() < 1e-7);
        assert_eq!(&d[2..], &[0.0, 0.0]);
    }
}
