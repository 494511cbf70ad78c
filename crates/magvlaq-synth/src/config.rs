//! The generator's configuration (serialisable; every field has a default via presets).

use serde::{Deserialize, Serialize};

use crate::error::SynthError;

/// Which on-disk layout to write.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Layout {
    /// The KITTI360-AG tree (`data_3d_voxel0.5`, `data_poses`, ...).
    Kitti360Ag,
    /// The nuScenes-AG tree (devkit tables, six cameras, LIDAR_TOP).
    NuscenesAg,
}

/// The road network and city blocks.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CityConfig {
    /// Mean distance between parallel streets (m).
    pub block_size_m: f32,
    /// Uniform jitter of intersections (m, each axis).
    pub node_jitter_m: f32,
    /// Carriageway width of ordinary streets (m): two lanes and two parking strips.
    pub road_width_m: f32,
    /// Carriageway width of diagonal avenues (m).
    pub avenue_width_m: f32,
    /// Sidewalk width on each side (m).
    pub sidewalk_m: f32,
    /// Number of diagonal avenues.
    pub diagonal_roads: usize,
    /// Probability that an inner street is missing (merged blocks, T junctions).
    pub missing_street_prob: f64,
    /// Fraction of blocks that are parks.
    pub park_fraction: f64,
    /// Building heights are clamped to this range (m).
    pub min_building_height_m: f32,
    pub max_building_height_m: f32,
    /// Probability of a street tree every few metres along a sidewalk.
    pub street_tree_prob: f64,
    /// Probability of a parked car in a parking slot.
    pub parked_car_prob: f64,
    /// Blocks farther than this from the route are left empty (speed).
    pub populate_radius_m: f32,
}

/// The vehicle path and frame sampling.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrajectoryConfig {
    /// Mean distance between frames (m).
    pub frame_spacing_m: f64,
    /// Uniform jitter of the frame spacing (m).
    pub frame_spacing_jitter_m: f64,
    /// Lateral offset of the driving lane's centre from the street axis (m, to the right).
    pub lane_offset_m: f32,
    /// Cut-back distance of the turn curves at intersections (m).
    pub turn_cut_m: f32,
    /// Frame rate used for the oxts velocities (Hz).
    pub frame_rate_hz: f64,
}

/// The forward perspective camera (image_00).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraConfig {
    pub width: u32,
    pub height: u32,
    /// Horizontal field of view (degrees).
    pub hfov_deg: f64,
    /// Height above ground (m).
    pub height_m: f64,
    /// Offset forward of the velodyne (m).
    pub forward_m: f64,
    /// Side of each square fisheye view (image_02 / image_03).
    pub fisheye_size: u32,
}

/// The spinning LiDAR.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LidarConfig {
    pub beams: u32,
    pub elevation_max_deg: f32,
    pub elevation_min_deg: f32,
    pub azimuth_steps: u32,
    pub max_range_m: f32,
    /// Standard deviation of the range noise (m).
    pub range_noise_m: f32,
    /// Height of the sensor above ground (m).
    pub height_m: f64,
    /// Voxel size of the written cloud (`data_3d_voxel0.5`); 0 keeps every return.
    pub voxel_m: f32,
}

/// The aerial tiles.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AerialConfig {
    /// Tile side in pixels.
    pub tile_px: u32,
    /// Web-map zoom level deciding the ground resolution at the origin's latitude.
    pub zoom: u32,
    /// Tile spacing along the trajectory, drawn uniformly in [min, max] (m).
    pub spacing_min_m: f64,
    pub spacing_max_m: f64,
    /// Standard deviation of the tile centre's offset from the path (m, each axis).
    pub jitter_m: f64,
    /// Standard deviation of the satellite image's misregistration (m, each axis).
    pub misregistration_m: f64,
    /// Standard deviation of the satellite pixel noise (in [0, 1] colour units).
    pub pixel_noise: f32,
}

/// GNSS noise of the oxts positions.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GnssConfig {
    /// Standard deviation of the white position noise (m, each axis).
    pub noise_m: f64,
    /// Standard deviation of the slowly drifting bias (m, each axis).
    pub bias_m: f64,
    /// Correlation length of the bias, in frames.
    pub bias_frames: f64,
    /// Standard deviation of the yaw noise (degrees).
    pub yaw_noise_deg: f64,
}

/// Where the worlds are put on the globe (UTM zone 32 North, near Karlsruhe).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OriginConfig {
    pub zone: u8,
    pub easting_m: f64,
    pub northing_m: f64,
    /// Offset between consecutive sequences' areas (m, eastwards).
    pub sequence_offset_m: f64,
}

/// The nuScenes-AG layout's own sensor geometry, scenes and tile density (used only with
/// [`Layout::NuscenesAg`]; the world, trajectory, LiDAR azimuth steps, range noise and
/// voxel size, tile size, zoom, jitter and GNSS-free poses come from the other sections).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct NuscenesConfig {
    /// Locations (nuScenes map names) the sequences are assigned to, in turn.
    pub locations: Vec<String>,
    /// Size of the six `_size256` camera images (px).
    pub camera_width: u32,
    pub camera_height: u32,
    /// Horizontal field of view of every camera (degrees).
    pub camera_hfov_deg: f64,
    /// Camera height above ground (m).
    pub camera_height_m: f64,
    /// LIDAR_TOP: beams, elevation range (degrees), range (m) and height (m).
    pub lidar_beams: u32,
    pub lidar_elevation_max_deg: f32,
    pub lidar_elevation_min_deg: f32,
    pub lidar_max_range_m: f32,
    pub lidar_height_m: f64,
    /// Nominal samples per scene (a drive is cut into scenes of about this length).
    pub samples_per_scene: usize,
    /// Samples of each sequence's test drive, as a fraction of `frames_per_sequence`.
    pub test_fraction: f64,
    /// Tile spacing along the path (m), denser than KITTI's: train keeps every 4th tile.
    pub tile_spacing_min_m: f64,
    pub tile_spacing_max_m: f64,
}

/// The four nuScenes locations, in the order sequences are assigned to them by default
/// (so two sequences already cover Singapore, UTM 48N, and Boston, UTM 19T).
pub const NUSCENES_LOCATIONS: [&str; 4] =
    ["singapore-onenorth", "boston-seaport", "singapore-queenstown", "singapore-hollandvillage"];

impl Default for NuscenesConfig {
    fn default() -> Self {
        Self {
            locations: NUSCENES_LOCATIONS.iter().map(|s| s.to_string()).collect(),
            camera_width: 256,
            camera_height: 144,
            camera_hfov_deg: 70.0,
            camera_height_m: 1.5,
            lidar_beams: 32,
            lidar_elevation_max_deg: 10.67,
            lidar_elevation_min_deg: -30.67,
            lidar_max_range_m: 70.0,
            lidar_height_m: 1.84,
            samples_per_scene: 40,
            test_fraction: 0.25,
            tile_spacing_min_m: 2.0,
            tile_spacing_max_m: 3.5,
        }
    }
}

/// The full configuration of a synthetic world.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SynthConfig {
    pub seed: u64,
    pub layout: Layout,
    pub sequences: usize,
    pub frames_per_sequence: usize,
    pub city: CityConfig,
    pub trajectory: TrajectoryConfig,
    pub camera: CameraConfig,
    pub lidar: LidarConfig,
    pub aerial: AerialConfig,
    pub gnss: GnssConfig,
    pub origin: OriginConfig,
    /// Only used by the nuScenes-AG layout.
    #[serde(default)]
    pub nuscenes: NuscenesConfig,
}

fn bad(field: &'static str, value: impl ToString, reason: &'static str) -> SynthError {
    SynthError::BadConfig { field, value: value.to_string(), reason }
}

fn positive(field: &'static str, v: f64) -> Result<(), SynthError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(bad(field, v, "must be finite and > 0"))
    }
}

fn non_negative(field: &'static str, v: f64) -> Result<(), SynthError> {
    if v.is_finite() && v >= 0.0 {
        Ok(())
    } else {
        Err(bad(field, v, "must be finite and >= 0"))
    }
}

/// Image sides above this are refused (memory and time guard).
const MAX_IMAGE_SIDE: u32 = 4096;
/// Frames per sequence above this are refused.
const MAX_FRAMES: usize = 1_000_000;

impl SynthConfig {
    /// Checks every value; called by [`crate::generate`].
    pub fn validate(&self) -> Result<(), SynthError> {
        if self.sequences == 0 || self.sequences > crate::layout_kitti::MAX_SEQUENCES {
            return Err(bad("sequences", self.sequences, "must be in 1..=64"));
        }
        if self.frames_per_sequence < 2 || self.frames_per_sequence > MAX_FRAMES {
            return Err(bad("frames_per_sequence", self.frames_per_sequence, "must be in 2..=1000000"));
        }
        let c = &self.city;
        positive("city.block_size_m", f64::from(c.block_size_m))?;
        positive("city.road_width_m", f64::from(c.road_width_m))?;
        positive("city.avenue_width_m", f64::from(c.avenue_width_m))?;
        non_negative("city.sidewalk_m", f64::from(c.sidewalk_m))?;
        non_negative("city.node_jitter_m", f64::from(c.node_jitter_m))?;
        positive("city.populate_radius_m", f64::from(c.populate_radius_m))?;
        let min_block = 2.0 * (c.avenue_width_m.max(c.road_width_m) + 2.0 * c.sidewalk_m + 2.0 * c.node_jitter_m);
        if c.block_size_m < min_block {
            return Err(bad("city.block_size_m", c.block_size_m, "too small for the street widths and jitter"));
        }
        for (name, p) in [
            ("city.missing_street_prob", c.missing_street_prob),
            ("city.park_fraction", c.park_fraction),
            ("city.street_tree_prob", c.street_tree_prob),
            ("city.parked_car_prob", c.parked_car_prob),
        ] {
            if !(0.0..=1.0).contains(&p) {
                return Err(bad(name, p, "must be a probability"));
            }
        }
        positive("city.min_building_height_m", f64::from(c.min_building_height_m))?;
        if c.max_building_height_m < c.min_building_height_m {
            return Err(bad("city.max_building_height_m", c.max_building_height_m, "must be >= min"));
        }
        let t = &self.trajectory;
        positive("trajectory.frame_spacing_m", t.frame_spacing_m)?;
        non_negative("trajectory.frame_spacing_jitter_m", t.frame_spacing_jitter_m)?;
        if t.frame_spacing_jitter_m >= t.frame_spacing_m {
            return Err(bad("trajectory.frame_spacing_jitter_m", t.frame_spacing_jitter_m, "must be < spacing"));
        }
        if t.lane_offset_m.abs() * 2.0 > c.road_width_m {
            return Err(bad("trajectory.lane_offset_m", t.lane_offset_m, "must stay on the carriageway"));
        }
        non_negative("trajectory.turn_cut_m", f64::from(t.turn_cut_m))?;
        positive("trajectory.frame_rate_hz", t.frame_rate_hz)?;
        let cam = &self.camera;
        for (name, side) in
            [("camera.width", cam.width), ("camera.height", cam.height), ("camera.fisheye_size", cam.fisheye_size)]
        {
            if side == 0 || side > MAX_IMAGE_SIDE {
                return Err(bad(name, side, "must be in 1..=4096"));
            }
        }
        if !(10.0..=170.0).contains(&cam.hfov_deg) {
            return Err(bad("camera.hfov_deg", cam.hfov_deg, "must be in 10..=170"));
        }
        positive("camera.height_m", cam.height_m)?;
        let l = &self.lidar;
        if l.beams == 0 || l.beams > 1024 {
            return Err(bad("lidar.beams", l.beams, "must be in 1..=1024"));
        }
        if l.azimuth_steps == 0 || l.azimuth_steps > 16384 {
            return Err(bad("lidar.azimuth_steps", l.azimuth_steps, "must be in 1..=16384"));
        }
        if !(l.elevation_max_deg > l.elevation_min_deg && l.elevation_max_deg < 90.0 && l.elevation_min_deg > -90.0) {
            return Err(bad("lidar.elevation_max_deg", l.elevation_max_deg, "needs -90 < min < max < 90"));
        }
        positive("lidar.max_range_m", f64::from(l.max_range_m))?;
        non_negative("lidar.range_noise_m", f64::from(l.range_noise_m))?;
        positive("lidar.height_m", l.height_m)?;
        non_negative("lidar.voxel_m", f64::from(l.voxel_m))?;
        let a = &self.aerial;
        if a.tile_px == 0 || a.tile_px > MAX_IMAGE_SIDE {
            return Err(bad("aerial.tile_px", a.tile_px, "must be in 1..=4096"));
        }
        if !(15..=23).contains(&a.zoom) {
            return Err(bad("aerial.zoom", a.zoom, "must be in 15..=23"));
        }
        positive("aerial.spacing_min_m", a.spacing_min_m)?;
        if a.spacing_max_m < a.spacing_min_m {
            return Err(bad("aerial.spacing_max_m", a.spacing_max_m, "must be >= min"));
        }
        non_negative("aerial.jitter_m", a.jitter_m)?;
        non_negative("aerial.misregistration_m", a.misregistration_m)?;
        non_negative("aerial.pixel_noise", f64::from(a.pixel_noise))?;
        let g = &self.gnss;
        non_negative("gnss.noise_m", g.noise_m)?;
        non_negative("gnss.bias_m", g.bias_m)?;
        positive("gnss.bias_frames", g.bias_frames)?;
        non_negative("gnss.yaw_noise_deg", g.yaw_noise_deg)?;
        if !(1..=60).contains(&self.origin.zone) {
            return Err(bad("origin.zone", self.origin.zone, "must be in 1..=60"));
        }
        self.nuscenes.validate()
    }
}

impl NuscenesConfig {
    /// Checks every value (also called for the KITTI layout: the defaults are valid).
    pub fn validate(&self) -> Result<(), SynthError> {
        if self.locations.is_empty() {
            return Err(bad("nuscenes.locations", "[]", "needs at least one location"));
        }
        if let Some(l) = self.locations.iter().find(|l| !NUSCENES_LOCATIONS.contains(&l.as_str())) {
            return Err(bad("nuscenes.locations", l, "must be one of the four nuScenes locations"));
        }
        for (name, side) in
            [("nuscenes.camera_width", self.camera_width), ("nuscenes.camera_height", self.camera_height)]
        {
            if side == 0 || side > MAX_IMAGE_SIDE {
                return Err(bad(name, side, "must be in 1..=4096"));
            }
        }
        if !(10.0..=170.0).contains(&self.camera_hfov_deg) {
            return Err(bad("nuscenes.camera_hfov_deg", self.camera_hfov_deg, "must be in 10..=170"));
        }
        positive("nuscenes.camera_height_m", self.camera_height_m)?;
        if self.lidar_beams == 0 || self.lidar_beams > 1024 {
            return Err(bad("nuscenes.lidar_beams", self.lidar_beams, "must be in 1..=1024"));
        }
        let (hi, lo) = (self.lidar_elevation_max_deg, self.lidar_elevation_min_deg);
        if !(hi > lo && hi < 90.0 && lo > -90.0) {
            return Err(bad("nuscenes.lidar_elevation_max_deg", hi, "needs -90 < min < max < 90"));
        }
        positive("nuscenes.lidar_max_range_m", f64::from(self.lidar_max_range_m))?;
        positive("nuscenes.lidar_height_m", self.lidar_height_m)?;
        if self.samples_per_scene == 0 {
            return Err(bad("nuscenes.samples_per_scene", 0, "must be >= 1"));
        }
        if !(self.test_fraction > 0.0 && self.test_fraction <= 1.0) {
            return Err(bad("nuscenes.test_fraction", self.test_fraction, "must be in (0, 1]"));
        }
        positive("nuscenes.tile_spacing_min_m", self.tile_spacing_min_m)?;
        if !(self.tile_spacing_max_m >= self.tile_spacing_min_m && self.tile_spacing_max_m.is_finite()) {
            return Err(bad("nuscenes.tile_spacing_max_m", self.tile_spacing_max_m, "must be >= min"));
        }
        Ok(())
    }
}
