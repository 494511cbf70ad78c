//! The position estimate from the ranked tiles.
//!
//! The top-1 tile decides the place; the other hits within `consensus_radius_m` of it
//! (tiles of the same neighbourhood the descriptor also liked) refine it by a weighted
//! mean, each weighted by `exp(-(d_i - d_1) / temperature)` on the descriptor distances.
//! Hits far from the top-1 are other candidate places and do not vote. This is our
//! choice: the paper evaluates retrieval only and gives no estimator.

use super::types::Hit;

/// Hits farther than this from the top-1 tile do not vote (metres).
pub const DEFAULT_CONSENSUS_RADIUS_M: f64 = 50.0;
/// Scale of the descriptor-distance weights (squared L2 on unit descriptors, in [0, 4]).
pub const DEFAULT_WEIGHT_TEMPERATURE: f64 = 0.05;

/// `(east, north, support, spread_m)` of the hits (best first, same zone as the first);
/// None without hits.
pub fn estimate_position(hits: &[Hit], consensus_radius_m: f64, temperature: f64) -> Option<(f64, f64, usize, f64)> {
    let first = hits.first()?;
    let d1 = f64::from(first.distance);
    let voters: Vec<(&Hit, f64)> = hits
        .iter()
        .filter(|h| h.zone == first.zone && (h.east - first.east).hypot(h.north - first.north) <= consensus_radius_m)
        .map(|h| (h, (-(f64::from(h.distance) - d1).max(0.0) / temperature.max(f64::MIN_POSITIVE)).exp()))
        .collect();
    let total: f64 = voters.iter().map(|(_, w)| w).sum();
    let east = voters.iter().map(|(h, w)| h.east * w).sum::<f64>() / total;
    let north = voters.iter().map(|(h, w)| h.north * w).sum::<f64>() / total;
    let var =
        voters.iter().map(|(h, w)| w * ((h.east - east).powi(2) + (h.north - north).powi(2))).sum::<f64>() / total;
    Some((east, north, voters.len(), var.sqrt()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hit(rank: usize, east: f64, north: f64, distance: f32) -> Hit {
        Hit { rank, row: rank, id: format!("t{rank}"), east, north, zone: "32N".into(), lat: 0.0, lon: 0.0, distance }
    }

    #[test]
    fn equal_distances_give_the_mean_of_the_neighbourhood() {
        // Two tiles 20 m apart at the same distance vote equally; the one 500 m away not.
        let hits = [hit(1, 100.0, 0.0, 0.2), hit(2, 120.0, 0.0, 0.2), hit(3, 600.0, 0.0, 0.2)];
        let (e, n, support, spread) = estimate_position(&hits, 50.0, 0.05).unwrap();
        assert!((e - 110.0).abs() < 1e-9 && n.abs() < 1e-9);
        assert_eq!(support, 2);
        assert!((spread - 10.0).abs() < 1e-9);
    }

    #[test]
    fn weights_follow_the_descriptor_distance() {
        // d2 - d1 = 0.05 = temperature: weight e^-1 against 1.
        let hits = [hit(1, 0.0, 0.0, 0.10), hit(2, 10.0, 0.0, 0.15)];
        let (e, _, _, _) = estimate_position(&hits, 50.0, 0.05).unwrap();
        let w = (-1.0f64).exp();
        assert!((e - 10.0 * w / (1.0 + w)).abs() < 1e-6, "{e}");
        assert!(estimate_position(&[], 50.0, 0.05).is_none());
        // A lone top-1 is the estimate.
        let (e, n, s, spread) = estimate_position(&hits[..1], 50.0, 0.05).unwrap();
        assert_eq!((e, n, s, spread), (0.0, 0.0, 1, 0.0));
    }
}
