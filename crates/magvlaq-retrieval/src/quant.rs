//! int8 descriptor rows: each row stored as signed bytes with one f32 scale,
//! `x[j] ~ scale * q[j]`, `scale = max_j |x[j]| / 127`, `q[j] = round(x[j] / scale)`
//! (symmetric, per row: a unit-norm 256-d descriptor keeps about 7 bits on its largest
//! components, where a fixed scale would leave its typical ~0.06 components 3 bits).
//! Searched after conversion to f32 block by block, as f16 rows are; a quarter of f32's
//! bytes (plus 4 per row).

/// The largest stored magnitude.
pub const Q_MAX: f32 = 127.0;

/// Quantises one row into `out` (`row.len()` values) and returns its scale. A zero row
/// gets scale 0 (and zeros).
pub fn quantize_row(row: &[f32], out: &mut [i8]) -> f32 {
    let max = row.iter().fold(0f32, |m, v| m.max(v.abs()));
    if max == 0.0 || !max.is_finite() {
        out.iter_mut().for_each(|q| *q = 0);
        // A non-finite row keeps its NaN / inf in the scale, so the finiteness checks of
        // the search refuse it as they would the f32 row.
        return if max.is_finite() { 0.0 } else { f32::NAN };
    }
    let inv = Q_MAX / max;
    for (q, &v) in out.iter_mut().zip(row) {
        *q = (v * inv).round().clamp(-Q_MAX, Q_MAX) as i8;
    }
    max / Q_MAX
}

/// Quantises rows `[n, dim]`, appending the bytes to `q` and the scales to `scales`.
pub fn quantize_rows(rows: &[f32], dim: usize, q: &mut Vec<i8>, scales: &mut Vec<f32>) {
    let start = q.len();
    q.resize(start + rows.len(), 0);
    for (row, out) in rows.chunks_exact(dim).zip(q[start..].chunks_exact_mut(dim)) {
        scales.push(quantize_row(row, out));
    }
}

/// Rows `q` `[n, dim]` with their `scales` `[n]` as f32, into `out` (`n * dim` values).
pub fn dequantize_rows(q: &[i8], scales: &[f32], dim: usize, out: &mut [f32]) {
    for ((row, &s), o) in q.chunks_exact(dim).zip(scales).zip(out.chunks_exact_mut(dim)) {
        for (v, &b) in o.iter_mut().zip(row) {
            *v = b as f32 * s;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn known_rows_quantise_as_computed_by_hand() {
        let mut q = [0i8; 4];
        // max 0.5: scale 0.5 / 127; 0.25 -> 63.5 -> 64 (round half away from zero).
        let s = quantize_row(&[0.5, -0.25, 0.0, 0.1], &mut q);
        assert_eq!(s, 0.5 / 127.0);
        assert_eq!(q, [127, -64, 0, 25]);
        assert_eq!(quantize_row(&[0.0; 4], &mut q), 0.0);
        assert_eq!(q, [0; 4]);
        assert!(quantize_row(&[1.0, f32::INFINITY, 0.0, 0.0], &mut q).is_nan());
    }

    #[test]
    fn round_trip_error_is_at_most_half_a_step() {
        let dim = 256;
        let rows: Vec<f32> = (0..dim * 5).map(|i| ((i * 37 % 101) as f32 - 50.0) / 211.0).collect();
        let (mut q, mut s) = (Vec::new(), Vec::new());
        quantize_rows(&rows, dim, &mut q, &mut s);
        assert_eq!((q.len(), s.len()), (rows.len(), 5));
        let mut back = vec![0f32; rows.len()];
        dequantize_rows(&q, &s, dim, &mut back);
        for (r, (row, b)) in rows.chunks_exact(dim).zip(back.chunks_exact(dim)).enumerate() {
            let max = row.iter().fold(0f32, |m, v| m.max(v.abs()));
            for (x, y) in row.iter().zip(b) {
                assert!((x - y).abs() <= 0.5 * max / Q_MAX * (1.0 + 1e-5), "row {r}: {x} -> {y}");
            }
        }
    }
}
