//! The descriptor store: rows of f32 descriptors with their tile ids and positions.

use magvlaq_geo::UtmZone;

use crate::error::{Result, RetrievalError};
use crate::knn::{knn_with_norms, KnnConfig, KnnResult};
use crate::rows::{check_finite, l2_normalise_rows, row_count, squared_norms, Descriptors};

/// A database of descriptors: `data` is `[len, dim]` row-major; row `i` belongs to the
/// tile `ids[i]` at UTM `utm[i]` (`[easting, northing]`, metres), optionally in zone
/// `zones[i]` (mixed-zone databases such as nuScenes-AG: Singapore 48N and Boston 19T).
///
/// Every constructor and mutator keeps these invariants: `dim > 0`, `data.len() = len *
/// dim`, one id, one position (and one zone, when zoned) per row, every value finite. The
/// squared norms of the rows are cached for L2 search.
#[derive(Debug, Clone, PartialEq)]
pub struct DescriptorStore {
    dim: usize,
    data: Vec<f32>,
    ids: Vec<String>,
    utm: Vec<[f64; 2]>,
    zones: Option<Vec<UtmZone>>,
    sq_norms: Vec<f32>,
}

const WHAT_DB: &str = "database descriptors";

fn check_count(what: &'static str, expected: usize, found: usize) -> Result<()> {
    if expected == found {
        Ok(())
    } else {
        Err(RetrievalError::CountMismatch { what, expected, found })
    }
}

fn check_positions(utm: &[[f64; 2]], first_row: usize) -> Result<()> {
    for (i, p) in utm.iter().enumerate() {
        if let Some(col) = p.iter().position(|v| !v.is_finite()) {
            return Err(RetrievalError::NotFinite { what: "UTM positions", row: first_row + i, col, value: p[col] });
        }
    }
    Ok(())
}

impl DescriptorStore {
    /// An empty store of `dim`-dimensional descriptors without zones.
    pub fn empty(dim: usize) -> Result<Self> {
        Self::new(dim, Vec::new(), Vec::new(), Vec::new())
    }

    /// An empty store whose rows each carry a UTM zone.
    pub fn empty_zoned(dim: usize) -> Result<Self> {
        Self::with_zones(dim, Vec::new(), Vec::new(), Vec::new(), Vec::new())
    }

    /// A store from `data` (`[rows, dim]` row-major), one id and one position per row, all
    /// positions in one UTM zone.
    pub fn new(dim: usize, data: Vec<f32>, ids: Vec<String>, utm: Vec<[f64; 2]>) -> Result<Self> {
        Self::build(dim, data, ids, utm, None)
    }

    /// As [`DescriptorStore::new`], with one UTM zone per row.
    pub fn with_zones(
        dim: usize,
        data: Vec<f32>,
        ids: Vec<String>,
        utm: Vec<[f64; 2]>,
        zones: Vec<UtmZone>,
    ) -> Result<Self> {
        Self::build(dim, data, ids, utm, Some(zones))
    }

    fn build(
        dim: usize,
        data: Vec<f32>,
        ids: Vec<String>,
        utm: Vec<[f64; 2]>,
        zones: Option<Vec<UtmZone>>,
    ) -> Result<Self> {
        let rows = row_count(WHAT_DB, &data, dim)?;
        check_count("ids", rows, ids.len())?;
        check_count("UTM positions", rows, utm.len())?;
        if let Some(z) = &zones {
            check_count("UTM zones", rows, z.len())?;
        }
        check_finite(WHAT_DB, &data, dim)?;
        check_positions(&utm, 0)?;
        let sq_norms = squared_norms(WHAT_DB, &data, dim)?;
        Ok(Self { dim, data, ids, utm, zones, sq_norms })
    }

    /// Appends one row. `zone` must be `Some` exactly when the store is zoned.
    pub fn append(
        &mut self,
        descriptor: &[f32],
        id: impl Into<String>,
        utm: [f64; 2],
        zone: Option<UtmZone>,
    ) -> Result<()> {
        if descriptor.len() != self.dim {
            return Err(RetrievalError::DimMismatch {
                what: "appended row",
                expected: self.dim,
                found: descriptor.len(),
            });
        }
        self.append_rows(descriptor, vec![id.into()], vec![utm], zone.map(|z| vec![z]))
    }

    /// Appends a batch: `data` is `[b, dim]`, with `b` ids, positions and (for a zoned
    /// store) zones. Nothing is appended when any check fails.
    pub fn append_rows(
        &mut self,
        data: &[f32],
        ids: Vec<String>,
        utm: Vec<[f64; 2]>,
        zones: Option<Vec<UtmZone>>,
    ) -> Result<()> {
        let rows = row_count("appended rows", data, self.dim)?;
        check_count("ids", rows, ids.len())?;
        check_count("UTM positions", rows, utm.len())?;
        match (&self.zones, &zones) {
            (Some(_), None) => return Err(RetrievalError::ZoneMismatch { store: "has", row: "has none" }),
            (None, Some(_)) => return Err(RetrievalError::ZoneMismatch { store: "has no", row: "has one" }),
            (Some(_), Some(z)) => check_count("UTM zones", rows, z.len())?,
            (None, None) => {}
        }
        check_finite(WHAT_DB, data, self.dim).map_err(|e| shift_row(e, self.len()))?;
        check_positions(&utm, self.len())?;
        let norms = squared_norms(WHAT_DB, data, self.dim).map_err(|e| shift_row(e, self.len()))?;
        self.data.extend_from_slice(data);
        self.ids.extend(ids);
        self.utm.extend(utm);
        if let (Some(mine), Some(z)) = (&mut self.zones, zones) {
            mine.extend(z);
        }
        self.sq_norms.extend(norms);
        Ok(())
    }

    /// Scales every row to unit L2 norm; rows of (near) zero norm are left unchanged and
    /// counted in the return value.
    pub fn l2_normalise(&mut self) -> usize {
        let degenerate = l2_normalise_rows(&mut self.data, self.dim);
        // Unit rows cannot overflow; recompute the cache from the new values.
        self.sq_norms = self.data.chunks_exact(self.dim).map(|r| crate::rows::dot(r, r)).collect();
        degenerate
    }

    /// Exact k nearest rows of each query (`queries` is `[q, dim]`), see [`crate::knn`];
    /// uses the cached norms. Map the rows to tile ids with [`DescriptorStore::ids_of`].
    pub fn search(&self, queries: Descriptors<'_>, k: usize, config: &KnnConfig) -> Result<KnnResult> {
        knn_with_norms(self.descriptors(), &self.sq_norms, queries, k, config)
    }

    /// The descriptors as a borrowed `[len, dim]` view.
    pub fn descriptors(&self) -> Descriptors<'_> {
        Descriptors::from_checked(&self.data, self.dim)
    }

    /// The tile ids of a search result, `[q][<= k]`.
    pub fn ids_of<'a>(&'a self, result: &KnnResult) -> Vec<Vec<&'a str>> {
        result.indices.iter().map(|row| row.iter().filter_map(|&i| self.id(i)).collect()).collect()
    }

    /// Descriptor dimension D.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Number of rows N.
    pub fn len(&self) -> usize {
        self.ids.len()
    }

    /// Whether the store holds no rows.
    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }

    /// Row `i` (`[dim]`), or `None` past the end.
    pub fn row(&self, i: usize) -> Option<&[f32]> {
        self.data.get(i * self.dim..(i + 1) * self.dim)
    }

    /// Id of row `i`.
    pub fn id(&self, i: usize) -> Option<&str> {
        self.ids.get(i).map(String::as_str)
    }

    /// All descriptors, `[len, dim]` row-major.
    pub fn data(&self) -> &[f32] {
        &self.data
    }

    /// All ids, `[len]`.
    pub fn ids(&self) -> &[String] {
        &self.ids
    }

    /// All UTM positions, `[len]`.
    pub fn utm(&self) -> &[[f64; 2]] {
        &self.utm
    }

    /// The zone of every row, when the store is zoned.
    pub fn zones(&self) -> Option<&[UtmZone]> {
        self.zones.as_deref()
    }

    /// Cached squared L2 norm of every row, `[len]`.
    pub fn squared_norms(&self) -> &[f32] {
        &self.sq_norms
    }
}

/// Turns a row number relative to an appended batch into one relative to the store.
fn shift_row(e: RetrievalError, offset: usize) -> RetrievalError {
    match e {
        RetrievalError::NotFinite { what, row, col, value } => {
            RetrievalError::NotFinite { what, row: row + offset, col, value }
        }
        RetrievalError::NormOverflow { what, row } => RetrievalError::NormOverflow { what, row: row + offset },
        other => other,
    }
}

#[cfg(test)]
mod tests {
    use magvlaq_geo::Hemisphere;

    use super::*;

    fn ids(n: usize) -> Vec<String> {
        (0..n).map(|i| format!("tile_{i:04}")).collect()
    }

    #[test]
    fn builds_and_reads_rows() {
        let s = DescriptorStore::new(2, vec![1.0, 2.0, 3.0, 4.0], ids(2), vec![[0.0, 0.0], [1.0, 1.0]]).unwrap();
        assert_eq!((s.len(), s.dim(), s.is_empty()), (2, 2, false));
        assert_eq!(s.row(1), Some(&[3.0, 4.0][..]));
        assert_eq!(s.row(2), None);
        assert_eq!(s.id(0), Some("tile_0000"));
        assert_eq!(s.squared_norms(), &[5.0, 25.0]);
        assert!(s.zones().is_none());
    }

    #[test]
    fn constructor_errors_name_the_problem() {
        let e = DescriptorStore::new(0, vec![], vec![], vec![]).unwrap_err();
        assert!(matches!(e, RetrievalError::ZeroDimension));
        let e = DescriptorStore::new(2, vec![1.0; 3], ids(1), vec![[0.0; 2]]).unwrap_err();
        assert!(matches!(e, RetrievalError::RaggedBuffer { len: 3, dim: 2, .. }));
        let e = DescriptorStore::new(2, vec![1.0; 4], ids(1), vec![[0.0; 2]; 2]).unwrap_err();
        assert!(matches!(e, RetrievalError::CountMismatch { what: "ids", expected: 2, found: 1 }));
        let e = DescriptorStore::new(2, vec![1.0; 4], ids(2), vec![[0.0; 2]]).unwrap_err();
        assert!(matches!(e, RetrievalError::CountMismatch { what: "UTM positions", .. }));
        let e = DescriptorStore::new(2, vec![1.0, 1.0, f32::INFINITY, 1.0], ids(2), vec![[0.0; 2]; 2]).unwrap_err();
        assert!(matches!(e, RetrievalError::NotFinite { row: 1, col: 0, .. }));
        let e = DescriptorStore::new(1, vec![1.0], ids(1), vec![[0.0, f64::NAN]]).unwrap_err();
        assert!(matches!(e, RetrievalError::NotFinite { what: "UTM positions", row: 0, col: 1, .. }));
        let z = UtmZone::new(32, Hemisphere::North).unwrap();
        let e = DescriptorStore::with_zones(1, vec![1.0], ids(1), vec![[0.0; 2]], vec![z, z]).unwrap_err();
        assert!(matches!(e, RetrievalError::CountMismatch { what: "UTM zones", .. }));
        assert!(e.to_string().contains("UTM zones"));
    }

    #[test]
    fn append_checks_and_is_all_or_nothing() {
        let mut s = DescriptorStore::empty(2).unwrap();
        s.append(&[1.0, 0.0], "a", [1.0, 2.0], None).unwrap();
        assert!(matches!(s.append(&[1.0], "b", [0.0; 2], None), Err(RetrievalError::DimMismatch { .. })));
        let z = UtmZone::new(48, Hemisphere::North).unwrap();
        assert!(matches!(s.append(&[1.0, 0.0], "b", [0.0; 2], Some(z)), Err(RetrievalError::ZoneMismatch { .. })));
        let e = s.append_rows(&[0.0, 0.0, f32::NAN, 0.0], ids(2), vec![[0.0; 2]; 2], None).unwrap_err();
        assert!(matches!(e, RetrievalError::NotFinite { row: 2, .. }));
        assert_eq!(s.len(), 1);
        s.append_rows(&[0.0, 2.0, 3.0, 0.0], ids(2), vec![[0.0; 2]; 2], None).unwrap();
        assert_eq!((s.len(), s.squared_norms()), (3, &[1.0, 4.0, 9.0][..]));

        let mut zs = DescriptorStore::empty_zoned(1).unwrap();
        assert!(matches!(zs.append(&[1.0], "a", [0.0; 2], None), Err(RetrievalError::ZoneMismatch { .. })));
        zs.append(&[1.0], "a", [0.0; 2], Some(z)).unwrap();
        assert_eq!(zs.zones(), Some(&[z][..]));
    }

    #[test]
    fn normalise_updates_norm_cache() {
        let mut s = DescriptorStore::new(2, vec![3.0, 4.0, 0.0, 0.0], ids(2), vec![[0.0; 2]; 2]).unwrap();
        assert_eq!(s.l2_normalise(), 1);
        assert!((s.squared_norms()[0] - 1.0).abs() < 1e-6);
        assert_eq!(s.squared_norms()[1], 0.0);
    }
}
