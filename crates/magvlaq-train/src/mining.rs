//! The reference's "partial" mining (REFERENCE.md section 3). Positions decide who may be
//! a positive (within 10 m) or a negative (beyond 25 m); descriptors decide which: at each
//! cache refresh a chunk of queries and a random sample of tiles are embedded with the
//! current model, each query's positive is its nearest (in descriptor space) tile within
//! the positive radius, and its negatives are the nearest sampled tiles beyond the
//! negative radius (the hardest ones).

use magvlaq_geo::{MiningRadii, PositionMiner, UtmZone};
use serde::{Deserialize, Serialize};

use crate::error::{Result, TrainError};

/// Which queries can be trained on and with which tiles (by position; fixed for a run).
#[derive(Debug, Clone, PartialEq)]
pub struct MiningPlan {
    /// Query rows that have at least one positive tile.
    pub queries: Vec<usize>,
    /// Positive tile rows of each kept query (aligned with `queries`).
    pub positives: Vec<Vec<usize>>,
    /// Tile rows within the negative radius of each kept query (never negatives).
    pub non_negatives: Vec<Vec<usize>>,
    /// Query rows dropped because no tile lies within the positive radius.
    pub dropped: Vec<usize>,
    /// Tiles in the database.
    pub tiles: usize,
}

impl MiningPlan {
    /// Plans mining of `query_utm` against `tile_utm`, per UTM zone when zones are given.
    pub fn new(
        query_utm: &[[f64; 2]],
        query_zones: Option<&[UtmZone]>,
        tile_utm: &[[f64; 2]],
        tile_zones: Option<&[UtmZone]>,
        radii: MiningRadii,
    ) -> Result<Self> {
        let geo = |e: magvlaq_geo::GeoError| TrainError::Invalid(format!("mining: {e}"));
        let index = match tile_zones {
            Some(z) => magvlaq_geo::RadiusIndex::new_zoned(tile_utm, z).map_err(geo)?,
            None => magvlaq_geo::RadiusIndex::new(tile_utm).map_err(geo)?,
        };
        let miner = PositionMiner::with_index(index, radii).map_err(geo)?;
        let mined = miner.mine(query_utm, query_zones).map_err(geo)?;
        let kept_utm: Vec<[f64; 2]> = mined.kept.iter().map(|&q| query_utm[q]).collect();
        let kept_zones: Option<Vec<UtmZone>> = query_zones.map(|z| mined.kept.iter().map(|&q| z[q]).collect());
        let mut non_negatives = miner.non_negatives(&kept_utm, kept_zones.as_deref()).map_err(geo)?;
        for n in &mut non_negatives {
            n.sort_unstable();
        }
        Ok(Self {
            queries: mined.kept,
            positives: mined.positives,
            non_negatives,
            dropped: mined.dropped,
            tiles: tile_utm.len(),
        })
    }
}

/// One training tuple: rows of the split.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Triplet {
    pub query: usize,
    pub positive: usize,
    /// Hardest first.
    pub negatives: Vec<usize>,
}

/// Descriptor rows, `[n][dim]` row-major.
#[derive(Debug, Clone, Copy)]
pub struct Rows<'a> {
    pub data: &'a [f32],
    pub dim: usize,
}

impl Rows<'_> {
    fn row(&self, i: usize) -> &[f32] {
        &self.data[i * self.dim..(i + 1) * self.dim]
    }
}

fn sq_dist(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum()
}

/// What a refresh needs embedded: `tiles` are the union of the sampled negative
/// candidates and the chunk's positives, sorted.
pub fn tiles_to_embed(plan: &MiningPlan, chunk: &[usize], sampled: &[usize]) -> Vec<usize> {
    let mut all: Vec<usize> = sampled.to_vec();
    for &k in chunk {
        all.extend(&plan.positives[k]);
    }
    all.sort_unstable();
    all.dedup();
    all
}

/// How the negatives of a query are picked among the sampled candidates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum NegativeMining {
    /// The nearest candidates in descriptor space (the reference).
    #[default]
    Hardest,
    /// The nearest candidates farther than the positive, then the others (Schroff et al.,
    /// FaceNet 2015: hardest negatives "can result in a collapsed model" early on).
    SemiHard,
    /// Uniformly random candidates and the positive nearest by position: nothing is
    /// embedded (ours, a baseline for the cost of mining: the demo mines once, with the
    /// untrained model).
    Random,
}

/// The triplets of a chunk of kept queries without descriptors (`NegativeMining::Random`):
/// each query's positive is its nearest positive tile by position, its negatives `negs`
/// candidates of `sampled` beyond the negative radius in an order drawn from `rng` (a
/// query with fewer repeats them cyclically; one with none is skipped and returned in
/// the second list).
pub fn random_triplets(
    plan: &MiningPlan,
    chunk: &[usize],
    sampled: &[usize],
    negs: usize,
    rng: &mut crate::rng::Rng,
) -> Result<(Vec<Triplet>, Vec<usize>)> {
    let mut out = Vec::with_capacity(chunk.len());
    let mut skipped = Vec::new();
    for &k in chunk {
        let positive = *plan.positives[k]
            .first()
            .ok_or_else(|| TrainError::Invalid(format!("mining: query {} has no positive", plan.queries[k])))?;
        let mut cands: Vec<usize> =
            sampled.iter().copied().filter(|t| plan.non_negatives[k].binary_search(t).is_err()).collect();
        if cands.is_empty() {
            skipped.push(plan.queries[k]);
            continue;
        }
        rng.shuffle(&mut cands);
        let negatives = (0..negs).map(|i| cands[i % cands.len()]).collect();
        out.push(Triplet { query: plan.queries[k], positive, negatives });
    }
    Ok((out, skipped))
}

/// Selects the triplets of a chunk of kept queries (`chunk`: indices into
/// `plan.queries`). `queries` holds the chunk's descriptors in chunk order; `tiles` the
/// descriptors of `tile_rows` (the output of [`tiles_to_embed`]), `sampled` the negative
/// candidates. Ties go to the lower tile row. A query with fewer than `negs` negatives
/// among the candidates repeats its first ones cyclically; one with none is skipped
/// (returned in the second list).
#[allow(clippy::too_many_arguments)]
pub fn select_triplets(
    plan: &MiningPlan,
    chunk: &[usize],
    queries: Rows<'_>,
    tile_rows: &[usize],
    tiles: Rows<'_>,
    sampled: &[usize],
    negs: usize,
    mode: NegativeMining,
) -> Result<(Vec<Triplet>, Vec<usize>)> {
    if queries.data.len() != chunk.len() * queries.dim || tiles.data.len() != tile_rows.len() * tiles.dim {
        return Err(TrainError::Invalid("mining: descriptor rows do not match the rows listed".into()));
    }
    let slot = |row: usize| tile_rows.binary_search(&row).ok();
    let mut out = Vec::with_capacity(chunk.len());
    let mut skipped = Vec::new();
    for (qi, &k) in chunk.iter().enumerate() {
        let q = queries.row(qi);
        let mut best: Option<(f32, usize)> = None;
        for &p in &plan.positives[k] {
            let s = slot(p).ok_or_else(|| TrainError::Invalid(format!("mining: positive tile {p} not embedded")))?;
            let d = sq_dist(q, tiles.row(s));
            if best.is_none_or(|(bd, bp)| d < bd || (d == bd && p < bp)) {
                best = Some((d, p));
            }
        }
        let Some((best_d, positive)) = best else {
            return Err(TrainError::Invalid(format!("mining: query {} has no positive", plan.queries[k])));
        };
        let mut cands: Vec<(f32, usize)> = sampled
            .iter()
            .filter(|t| plan.non_negatives[k].binary_search(t).is_err())
            .map(|&t| {
                let s = slot(t).ok_or_else(|| TrainError::Invalid(format!("mining: tile {t} not embedded")))?;
                Ok((sq_dist(q, tiles.row(s)), t))
            })
            .collect::<Result<_>>()?;
        if cands.is_empty() {
            skipped.push(plan.queries[k]);
            continue;
        }
        cands.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        if mode == NegativeMining::SemiHard {
            // FaceNet's semi-hard order: the nearest negatives farther than the positive
            // first, then the ones inside it, farthest of those first.
            let split = cands.partition_point(|c| c.0 <= best_d);
            let (inside, outside) = cands.split_at(split);
            cands = outside.iter().chain(inside.iter().rev()).copied().collect();
        }
        let negatives = (0..negs).map(|i| cands[i % cands.len()].1).collect();
        out.push(Triplet { query: plan.queries[k], positive, negatives });
    }
    Ok((out, skipped))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan() -> MiningPlan {
        // Tiles every 10 m on a line; queries at 0, 21 and 500 m (the last has no positive).
        let tiles: Vec<[f64; 2]> = (0..8).map(|i| [i as f64 * 10.0, 0.0]).collect();
        let queries = [[0.0, 0.0], [21.0, 0.0], [500.0, 0.0]];
        MiningPlan::new(&queries, None, &tiles, None, MiningRadii::new(10.0, 25.0).expect("radii")).expect("plan")
    }

    #[test]
    fn plan_keeps_aligned_lists_and_drops_queries_without_positives() {
        let p = plan();
        assert_eq!(p.queries, vec![0, 1]);
        assert_eq!(p.dropped, vec![2]);
        assert_eq!(p.positives, vec![vec![0, 1], vec![2, 3]]);
        // Within 25 m of 21 m: tiles at 0..=40 m except none beyond -> rows 0..=4.
        assert_eq!(p.non_negatives[1], vec![0, 1, 2, 3, 4]);
    }

    #[test]
    fn triplets_match_brute_force() {
        let p = plan();
        let dim = 2;
        // Tile descriptors: tile t at (t, 0) except tile 3 near query 1's descriptor.
        let mut tdesc: Vec<[f32; 2]> = (0..8).map(|t| [t as f32, 0.0]).collect();
        tdesc[3] = [0.1, 5.0];
        let qdesc = [[0.0f32, 0.0], [0.0, 5.0]];
        let sampled = vec![1, 4, 5, 6, 7];
        let chunk = [0usize, 1];
        let rows = tiles_to_embed(&p, &chunk, &sampled);
        assert_eq!(rows, vec![0, 1, 2, 3, 4, 5, 6, 7]);
        let tiles: Vec<f32> = rows.iter().flat_map(|&r| tdesc[r]).collect();
        let q: Vec<f32> = qdesc.iter().flatten().copied().collect();
        let (tr, skipped) = select_triplets(
            &p,
            &chunk,
            Rows { data: &q, dim },
            &rows,
            Rows { data: &tiles, dim },
            &sampled,
            3,
            NegativeMining::Hardest,
        )
        .expect("triplets");
        assert!(skipped.is_empty());
        // Query 0 at descriptor (0,0): positive tile 0 (distance 0); negatives beyond 25 m
        // among the sample: 4, 5, 6, 7 at descriptor distance 4, 5, 6, 7 -> 4, 5, 6.
        assert_eq!(tr[0], Triplet { query: 0, positive: 0, negatives: vec![4, 5, 6] });
        // Query 1 at (0,5): positive 3 (descriptor (0.1,5)); candidates 5, 6, 7 (4 is
        // within 25 m): sq distances 25+25, 36+25, 49+25 -> 5, 6, 7.
        assert_eq!(tr[1], Triplet { query: 1, positive: 3, negatives: vec![5, 6, 7] });
        // Too few candidates: cycle.
        let (tr, _) = select_triplets(
            &p,
            &chunk[1..],
            Rows { data: &q[2..], dim },
            &rows,
            Rows { data: &tiles, dim },
            &[7, 4],
            3,
            NegativeMining::Hardest,
        )
        .expect("cycle");
        assert_eq!(tr[0].negatives, vec![7, 7, 7]);
        // No candidate at all: skipped.
        let (tr, skipped) = select_triplets(
            &p,
            &chunk[1..],
            Rows { data: &q[2..], dim },
            &rows,
            Rows { data: &tiles, dim },
            &[4],
            3,
            NegativeMining::Hardest,
        )
        .expect("skip");
        assert!(tr.is_empty());
        assert_eq!(skipped, vec![1]);
    }

    #[test]
    fn random_negatives_lie_beyond_the_radius_and_follow_the_seed() {
        let p = plan();
        let chunk: Vec<usize> = (0..p.queries.len()).collect();
        let sampled: Vec<usize> = (0..p.tiles).collect();
        let draw = |seed| random_triplets(&p, &chunk, &sampled, 3, &mut crate::rng::Rng::new(seed)).expect("triplets");
        let (a, skipped) = draw(1);
        assert!(skipped.is_empty());
        assert_eq!(a.len(), chunk.len());
        for (k, tr) in a.iter().enumerate() {
            assert_eq!(tr.positive, p.positives[k][0], "the nearest positive by position");
            assert_eq!(tr.negatives.len(), 3);
            for n in &tr.negatives {
                assert!(p.non_negatives[k].binary_search(n).is_err(), "negative {n} within the radius");
            }
        }
        assert_eq!(draw(1).0, a, "same seed, same triplets");
        let other: Vec<_> = (2..6).map(|s| draw(s).0).collect();
        assert!(other.iter().any(|o| *o != a), "the order follows the seed");
        // Nothing beyond the radius: the query is skipped.
        let near: Vec<usize> = p.non_negatives[0].clone();
        let (t, skipped) = random_triplets(&p, &[0], &near, 3, &mut crate::rng::Rng::new(1)).expect("triplets");
        assert!(t.is_empty() && skipped == vec![p.queries[0]]);
    }

    #[test]
    fn semi_hard_takes_negatives_beyond_the_positive_first() {
        let p = plan();
        let dim = 1;
        // Query 0 at 0; its positive tile 0 at 3 (sq dist 9); candidates 4..7 at sq
        // distances 1, 16, 4, 25: beyond the positive 5 (16) and 7 (25) come first, then the
        // ones inside it from the farthest: 6 (4), 4 (1).
        let tdesc = [3.0f32, 3.0, 0.0, 0.0, 1.0, 4.0, 2.0, 5.0];
        let sampled = vec![4, 5, 6, 7];
        let chunk = [0usize];
        let rows = tiles_to_embed(&p, &chunk, &sampled);
        let tiles: Vec<f32> = rows.iter().map(|&r| tdesc[r]).collect();
        let q = [0.0f32];
        let rows_q = Rows { data: &q, dim };
        let rows_t = Rows { data: &tiles, dim };
        let pick = |mode| select_triplets(&p, &chunk, rows_q, &rows, rows_t, &sampled, 4, mode).expect("mine").0;
        assert_eq!(pick(NegativeMining::SemiHard)[0].negatives, vec![5, 7, 6, 4]);
        assert_eq!(pick(NegativeMining::Hardest)[0].negatives, vec![4, 6, 5, 7]);
    }
}
