//! Named presets: `tiny` (tests, seconds), `small` (demo, minutes), `medium`.

use serde::{Deserialize, Serialize};

use crate::config::{
    AerialConfig, CameraConfig, CityConfig, GnssConfig, Layout, LidarConfig, NuscenesConfig, OriginConfig, SynthConfig,
    TrajectoryConfig,
};

/// A named preset.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// 2 sequences x 40 frames, 360 LiDAR azimuth steps: seconds; used by other crates' tests.
    Tiny,
    /// 2 sequences x 400 frames: a few minutes on 2 cores.
    Small,
    /// The demo's world: 4 sequences x 700 frames 4.5 m apart (12.6 km of road), so that
    /// the test split (the last 15% of each drive) holds about 400 tiles (chance R@1
    /// under 3%) and training with every frame kept (`train_downsample = 1`, the
    /// equivalent of the reference's every-4th frame of a 1.1 m drive) about 2000 queries.
    Demo,
    /// 4 sequences x 1200 frames.
    Medium,
}

impl std::str::FromStr for Preset {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.to_ascii_lowercase().as_str() {
            "tiny" => Ok(Self::Tiny),
            "small" => Ok(Self::Small),
            "medium" => Ok(Self::Medium),
            "demo" => Ok(Self::Demo),
            other => Err(format!("unknown preset {other:?} (tiny, small, demo, medium)")),
        }
    }
}

/// KITTI-360's perspective image size, used for the aspect ratio of image_00.
pub const KITTI360_RECT_SIZE: (u32, u32) = (1408, 376);
/// The width of `data_2d_raw_resize320`.
pub const RESIZED_WIDTH: u32 = 320;
/// The `demo` preset: sequences, frames each, frame spacing and its jitter (m), and the
/// fisheye image side (px).
pub const DEMO_SEQUENCES: usize = 4;
pub const DEMO_FRAMES: usize = 700;
pub const DEMO_FRAME_SPACING_M: f64 = 4.5;
pub const DEMO_FRAME_SPACING_JITTER_M: f64 = 0.5;
pub const DEMO_FISHEYE_SIZE: u32 = 64;
/// Samples per trainval drive of the nuScenes-AG `tiny` preset.
pub const NUSCENES_TINY_FRAMES: usize = 24;
/// Easting/northing of the default origin (UTM 32U, Karlsruhe).
pub const KARLSRUHE_EASTING: f64 = 455_000.0;
pub const KARLSRUHE_NORTHING: f64 = 5_425_000.0;

/// image_00 height at the resized width with KITTI-360's aspect ratio (85 px).
pub fn resized_height() -> u32 {
    let (w, h) = KITTI360_RECT_SIZE;
    ((f64::from(RESIZED_WIDTH) * f64::from(h) / f64::from(w)).round()) as u32
}

impl SynthConfig {
    /// The configuration of a preset with a seed.
    pub fn preset(preset: Preset, seed: u64) -> Self {
        let base = Self::base(seed);
        match preset {
            Preset::Tiny => Self {
                frames_per_sequence: 40,
                lidar: LidarConfig { azimuth_steps: 360, ..base.lidar.clone() },
                camera: CameraConfig { fisheye_size: 128, ..base.camera.clone() },
                nuscenes: NuscenesConfig { samples_per_scene: 20, ..base.nuscenes.clone() },
                ..base
            },
            Preset::Small => Self { frames_per_sequence: 400, ..base },
            Preset::Medium => Self { sequences: 4, frames_per_sequence: 1200, ..base },
            Preset::Demo => Self {
                sequences: DEMO_SEQUENCES,
                frames_per_sequence: DEMO_FRAMES,
                trajectory: TrajectoryConfig {
                    frame_spacing_m: DEMO_FRAME_SPACING_M,
                    frame_spacing_jitter_m: DEMO_FRAME_SPACING_JITTER_M,
                    ..base.trajectory.clone()
                },
                // The demo reads camera 00; the fisheye pair is written small.
                camera: CameraConfig { fisheye_size: DEMO_FISHEYE_SIZE, ..base.camera.clone() },
                ..base
            },
        }
    }

    /// The configuration of a preset for a layout. KITTI360-AG is [`Self::preset`]; for
    /// nuScenes-AG (six cameras per sample, denser tiles) `tiny` drives 24 samples per
    /// sequence instead of 40 so that it still generates in seconds.
    pub fn preset_for(preset: Preset, layout: Layout, seed: u64) -> Self {
        let mut cfg = Self::preset(preset, seed);
        cfg.layout = layout;
        if layout == Layout::NuscenesAg && preset == Preset::Tiny {
            cfg.frames_per_sequence = NUSCENES_TINY_FRAMES;
        }
        cfg
    }

    fn base(seed: u64) -> Self {
        Self {
            seed,
            layout: Layout::Kitti360Ag,
            sequences: 2,
            frames_per_sequence: 400,
            city: CityConfig {
                block_size_m: 80.0,
                node_jitter_m: 6.0,
                road_width_m: 10.0,
                avenue_width_m: 13.0,
                sidewalk_m: 3.0,
                diagonal_roads: 1,
                missing_street_prob: 0.1,
                park_fraction: 0.12,
                min_building_height_m: 4.0,
                max_building_height_m: 40.0,
                street_tree_prob: 0.45,
                parked_car_prob: 0.45,
                populate_radius_m: 120.0,
            },
            trajectory: TrajectoryConfig {
                frame_spacing_m: 1.5,
                frame_spacing_jitter_m: 0.4,
                lane_offset_m: 1.75,
                turn_cut_m: 9.0,
                frame_rate_hz: 10.0,
            },
            camera: CameraConfig {
                width: RESIZED_WIDTH,
                height: resized_height(),
                hfov_deg: 90.0,
                height_m: 1.55,
                forward_m: 0.27,
                fisheye_size: 160,
            },
            lidar: LidarConfig {
                beams: 64,
                elevation_max_deg: 2.0,
                elevation_min_deg: -24.9,
                azimuth_steps: 1024,
                max_range_m: 80.0,
                range_noise_m: 0.02,
                height_m: 1.73,
                voxel_m: 0.5,
            },
            aerial: AerialConfig {
                tile_px: 320,
                zoom: 20,
                spacing_min_m: 3.0,
                spacing_max_m: 6.0,
                jitter_m: 1.0,
                misregistration_m: 0.6,
                pixel_noise: 0.03,
            },
            gnss: GnssConfig { noise_m: 0.1, bias_m: 0.5, bias_frames: 50.0, yaw_noise_deg: 0.2 },
            origin: OriginConfig {
                zone: 32,
                easting_m: KARLSRUHE_EASTING,
                northing_m: KARLSRUHE_NORTHING,
                sequence_offset_m: 3000.0,
            },
            nuscenes: NuscenesConfig::default(),
        }
    }
}
