//! Small formats read from bytes: tile names, oxts lines, point files.

use std::path::Path;

use magvlaq_data::lidar::grid::{grid_sample, GridSampleMode};
use magvlaq_data::oxts::parse_oxts;
use magvlaq_data::points::decode_points;
use magvlaq_data::tiles::{format_tile_name, parse_tile_name};
use magvlaq_data::PointCloud;
use magvlaq_data::PointFormat;
use magvlaq_geo::{latlon_to_utm, Hemisphere, UtmZone};

use super::{outcome, select, with_selector};
use crate::{Outcome, Target};

/// `parse_tile_name` on a file name, with or without a zone to check against.
pub struct TileName;

impl Target for TileName {
    fn name(&self) -> &'static str {
        "tile_name"
    }

    fn seeds(&self) -> Vec<Vec<u8>> {
        [(48.98, 8.39), (1.29, 103.78), (42.35, -71.05), (-33.9, 18.4)]
            .iter()
            .filter_map(|&(lat, lon)| latlon_to_utm(lat, lon).ok().map(|u| (u, lat, lon)))
            .map(|(u, lat, lon)| {
                let zone = usize::from(u.zone.number) * 2 + usize::from(u.zone.hemisphere == Hemisphere::South);
                with_selector(zone, format_tile_name("0000012", u.easting, u.northing, lat, lon).as_bytes())
            })
            .collect()
    }

    fn run(&mut self, input: &[u8]) -> Result<Outcome, String> {
        // Selector: 0-1 no zone, else zone number (1..=60) and hemisphere.
        let (sel, rest) = select(input, 122);
        let zone = (sel >= 2).then(|| UtmZone {
            number: ((sel / 2 - 1) % 60 + 1) as u8,
            hemisphere: if sel % 2 == 1 { Hemisphere::South } else { Hemisphere::North },
        });
        let name = String::from_utf8_lossy(rest);
        Ok(outcome(parse_tile_name(Path::new(name.as_ref()), zone)))
    }
}

/// `parse_oxts` on a pose file's text.
pub struct Oxts;

impl Target for Oxts {
    fn name(&self) -> &'static str {
        "oxts"
    }

    fn seeds(&self) -> Vec<Vec<u8>> {
        vec![
            b"48.985236962176 8.3933799002071 116.39 0.02 -0.01 1.25 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 4 10 5 5 5\n"
                .to_vec(),
            b"1.2931 103.7754\n".to_vec(),
        ]
    }

    fn run(&mut self, input: &[u8]) -> Result<Outcome, String> {
        let text = String::from_utf8_lossy(input);
        Ok(outcome(parse_oxts(Path::new("0000000000.txt"), &text)))
    }
}

/// `decode_points` and, on success, Utonia's grid sampling (the i32 wrap of issue 18) on
/// a point file of one of the formats.
pub struct Points {
    name: &'static str,
    formats: &'static [PointFormat],
}

impl Points {
    /// KITTI's `.bin` files (xyz and xyzi).
    pub fn kitti() -> Self {
        Self { name: "points", formats: &[PointFormat::Xyz, PointFormat::Xyzi] }
    }

    /// nuScenes' `.pcd.bin` (five floats per point).
    pub fn nuscenes() -> Self {
        Self { name: "pcd_bin", formats: &[PointFormat::NuScenes5] }
    }
}

/// A small scan in `format`.
fn scan(format: PointFormat, n: usize) -> Vec<u8> {
    let xyz = (0..n).map(|i| [i as f32 * 0.37 - 4.0, (i % 7) as f32 * 1.3, 0.1 * i as f32]).collect();
    let intensity = Some((0..n).map(|i| (i % 5) as f32 / 5.0).collect());
    magvlaq_data::points::encode_points(&PointCloud { xyz, intensity }, format)
}

impl Target for Points {
    fn name(&self) -> &'static str {
        self.name
    }

    fn seeds(&self) -> Vec<Vec<u8>> {
        (0..self.formats.len()).map(|i| with_selector(i, &scan(self.formats[i], 24))).collect()
    }

    fn run(&mut self, input: &[u8]) -> Result<Outcome, String> {
        let (sel, rest) = select(input, self.formats.len());
        let Ok(cloud) = decode_points(Path::new("scan.bin"), rest, self.formats[sel]) else {
            return Ok(Outcome::Refused);
        };
        for mode in [GridSampleMode::FirstInOrder, GridSampleMode::HashFirst] {
            let sampled = grid_sample(&cloud.xyz, mode);
            if sampled.grid.iter().flatten().any(|&g| g < 0) {
                return Err("grid_sample gave a negative grid coordinate".into());
            }
        }
        Ok(Outcome::Accepted)
    }
}
