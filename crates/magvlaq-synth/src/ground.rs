//! The ground plane's materials: carriageway, lane markings, zebra crossings, curbs,
//! sidewalks, parks and block interiors, with procedural texture.

use crate::city::Block;
use crate::color::{ground, Rgb};
use crate::noise;
use crate::roads::{RoadNet, RoadQuery};

/// Dash period and dash length of the centre line (m).
const DASH_PERIOD_M: f32 = 6.0;
const DASH_LEN_M: f32 = 3.0;
/// Half width of painted lines (m).
const LINE_HALF_M: f32 = 0.07;
/// Distance of the parking-strip line from the carriageway edge (m).
const PARKING_LINE_M: f32 = 2.2;
/// Zebra stripe period (m) and depth of the crossing (m).
const ZEBRA_PERIOD_M: f32 = 1.0;
const ZEBRA_DEPTH_M: f32 = 3.0;
/// Curb width (m).
const CURB_M: f32 = 0.25;
/// Sidewalk tile size (m).
const TILE_M: f32 = 0.6;

/// What lies on the ground at a point.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GroundClass {
    Road {
        major: bool,
    },
    Marking {
        major: bool,
    },
    Curb,
    Sidewalk,
    Park,
    /// Block interior: 0 grass, 1 paving, 2 gravel.
    Lot(u8),
    /// Outside the city grid.
    Meadow,
}

impl GroundClass {
    /// Carriageway (with its markings).
    pub fn is_road(self) -> bool {
        matches!(self, GroundClass::Road { .. } | GroundClass::Marking { .. })
    }
}

/// Ground class and the nearest street query at a point.
pub fn classify(net: &RoadNet, blocks: &[Block], p: [f32; 2]) -> (GroundClass, Option<RoadQuery>) {
    let q = net.nearest(p);
    if let Some(q) = q {
        let hw = q.half_width;
        let major = net.roads[q.edge].major;
        if q.dist <= hw {
            let end_dist = q.along.min(q.len - q.along);
            let inner = net.reach + 0.5;
            let marking = if end_dist < inner {
                false
            } else if end_dist < inner + ZEBRA_DEPTH_M {
                q.signed.abs() < hw - 0.4 && (q.signed + 100.0).rem_euclid(ZEBRA_PERIOD_M) < ZEBRA_PERIOD_M * 0.5
            } else if end_dist < inner + ZEBRA_DEPTH_M + 1.0 {
                false
            } else {
                let centre = if major {
                    (q.signed.abs() - 0.18).abs() < LINE_HALF_M
                } else {
                    q.signed.abs() < LINE_HALF_M && q.along.rem_euclid(DASH_PERIOD_M) < DASH_LEN_M
                };
                centre || (q.dist - (hw - PARKING_LINE_M)).abs() < LINE_HALF_M
            };
            let class = if marking { GroundClass::Marking { major } } else { GroundClass::Road { major } };
            return (class, Some(q));
        }
        if q.dist <= hw + net.sidewalk {
            let class = if q.dist - hw < CURB_M { GroundClass::Curb } else { GroundClass::Sidewalk };
            return (class, Some(q));
        }
    }
    let class = match net.block_of(p) {
        Some((i, j)) => {
            let cells = net.n - 1;
            match blocks.get(j * cells + i) {
                Some(b) if b.park => GroundClass::Park,
                Some(b) => GroundClass::Lot(b.lot),
                None => GroundClass::Meadow,
            }
        }
        None => GroundClass::Meadow,
    };
    (class, q)
}

/// The textured albedo of the ground at a point.
pub fn albedo(seed: u64, class: GroundClass, q: Option<RoadQuery>, p: [f32; 2]) -> Rgb {
    let [x, y] = p;
    let fine = noise::cell(seed ^ 0x51, (x * 8.0).floor() as i64, (y * 8.0).floor() as i64) - 0.5;
    match class {
        GroundClass::Road { .. } => {
            let patch = noise::fbm(seed ^ 0x11, x * 0.15, y * 0.15, 3);
            ground::ASPHALT.scale(0.82 + 0.36 * patch + 0.08 * fine)
        }
        GroundClass::Marking { .. } => ground::MARKING.scale(0.92 + 0.08 * fine),
        GroundClass::Curb => ground::CURB.scale(0.95 + 0.05 * fine),
        GroundClass::Sidewalk => {
            let (a, s) = q.map_or((x, y), |q| (q.along, q.signed));
            let seam = a.rem_euclid(TILE_M) < 0.05 || s.rem_euclid(TILE_M) < 0.05;
            let tile = noise::cell(seed ^ 0x23, (a / TILE_M).floor() as i64, (s / TILE_M).floor() as i64);
            ground::SIDEWALK.scale(if seam { 0.82 } else { 0.94 + 0.1 * tile })
        }
        GroundClass::Park | GroundClass::Meadow | GroundClass::Lot(0) => {
            let n = noise::fbm(seed ^ 0x37, x * 0.12, y * 0.12, 4);
            ground::GRASS.scale(0.72 + 0.55 * n + 0.1 * fine).offset([0.04 * (n - 0.5), 0.0, 0.0])
        }
        GroundClass::Lot(1) => {
            let seam = x.rem_euclid(1.2) < 0.06 || y.rem_euclid(1.2) < 0.06;
            ground::PAVING.scale(if seam { 0.85 } else { 0.96 + 0.08 * fine })
        }
        GroundClass::Lot(_) => {
            let n = noise::fbm(seed ^ 0x41, x * 0.3, y * 0.3, 3);
            ground::GRAVEL.scale(0.85 + 0.3 * n + 0.15 * fine)
        }
    }
}
