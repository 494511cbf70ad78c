//! Localising every query of a dataset split: how far the estimate and the top-1 tile
//! are from the true position (`magvlaq localize --dataset ... --root ...`).

use magvlaq_data::kitti360::FISHEYE_SUBDIR;
use magvlaq_data::SplitView;
use magvlaq_model::embed::{load_ground_raw, SensorDrop};
use serde::{Deserialize, Serialize};

use super::{CameraModel, Localization, Localizer, QueryInput};
use crate::error::{Error, Result};

/// The protocol's test radius: a hit within it is a correct place (metres).
pub const CORRECT_RADIUS_M: f64 = 25.0;

/// One query's outcome.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct QueryOutcome {
    pub id: String,
    pub east: f64,
    pub north: f64,
    /// Distance of the position estimate from the true position, metres.
    pub estimate_error_m: f64,
    /// Distance of the top-1 tile's centre from the true position, metres.
    pub top1_error_m: f64,
    pub answer: Localization,
}

/// Summary over a split.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SplitLocalization {
    pub queries: usize,
    pub k: usize,
    pub median_estimate_error_m: f64,
    pub median_top1_error_m: f64,
    /// Percent of queries whose estimate / top-1 lies within 25 m.
    pub estimate_within_25m: f64,
    pub top1_within_25m: f64,
    pub mean_embed_ms: f64,
    pub mean_search_ms: f64,
    pub outcomes: Vec<QueryOutcome>,
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Localises every query of `view` (without the `drop`ped sensor). The split's
/// calibration and camera colour the points unless the localiser has its own.
pub fn localize_split(
    loc: &mut Localizer,
    view: &SplitView,
    drop: Option<SensorDrop>,
    k: usize,
    progress: &dyn Fn(usize, usize),
) -> Result<SplitLocalization> {
    if view.queries.is_empty() {
        return Err(Error::Invalid("the split has no queries".into()));
    }
    if loc.opts.calib.is_none() {
        loc.opts.calib = view.calib.clone();
        let fisheye = view.queries[0].images.first().is_some_and(|p| p.to_string_lossy().contains(FISHEYE_SUBDIR));
        loc.opts.camera = if fisheye { CameraModel::FisheyePair } else { CameraModel::Perspective };
    }
    let mut outcomes = Vec::with_capacity(view.queries.len());
    for (i, q) in view.queries.iter().enumerate() {
        // Colours come from the localiser (as for a live query), not from the loader.
        let raw = load_ground_raw(view, i, drop, None)?;
        let input = QueryInput { images: raw.image.into_iter().collect(), points: raw.xyz, heading: raw.heading.ok() };
        let answer = loc.localize(&input, k).map_err(|e| Error::Invalid(format!("query {i}: {e}")))?;
        let err = |e: f64, n: f64| (e - q.utm[0]).hypot(n - q.utm[1]);
        outcomes.push(QueryOutcome {
            id: format!("{}/{}", q.sequence, q.frame),
            east: q.utm[0],
            north: q.utm[1],
            estimate_error_m: err(answer.estimate.east, answer.estimate.north),
            top1_error_m: err(answer.hits[0].east, answer.hits[0].north),
            answer,
        });
        progress(i + 1, view.queries.len());
    }
    let n = outcomes.len() as f64;
    let pct = |f: &dyn Fn(&QueryOutcome) -> bool| 100.0 * outcomes.iter().filter(|o| f(o)).count() as f64 / n;
    Ok(SplitLocalization {
        queries: outcomes.len(),
        k,
        median_estimate_error_m: median(outcomes.iter().map(|o| o.estimate_error_m).collect()),
        median_top1_error_m: median(outcomes.iter().map(|o| o.top1_error_m).collect()),
        estimate_within_25m: pct(&|o| o.estimate_error_m <= CORRECT_RADIUS_M),
        top1_within_25m: pct(&|o| o.top1_error_m <= CORRECT_RADIUS_M),
        mean_embed_ms: outcomes.iter().map(|o| o.answer.timing.embed_ms).sum::<f64>() / n,
        mean_search_ms: outcomes.iter().map(|o| o.answer.timing.search_ms).sum::<f64>() / n,
        outcomes,
    })
}

#[cfg(test)]
mod tests {
    #[test]
    fn median_of_odd_and_even() {
        assert_eq!(super::median(vec![3.0, 1.0, 2.0]), 2.0);
        assert_eq!(super::median(vec![4.0, 1.0, 2.0, 3.0]), 2.5);
        assert!(super::median(vec![]).is_nan());
    }
}
