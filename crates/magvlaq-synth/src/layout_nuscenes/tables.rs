//! The devkit tables (`sample`, `sample_data`, `ego_pose`, `calibrated_sensor`, `sensor`,
//! `scene`, `log`) and their deterministic tokens.

use super::*;

/// Random stream of the tokens.
pub(super) const TOKEN_TAG: u64 = 0x70CE;
/// Table ids in token keys.
pub(super) const T_SAMPLE: u64 = 1;
pub(super) const T_SAMPLE_DATA: u64 = 2;
pub(super) const T_CALIBRATED: u64 = 3;
pub(super) const T_SENSOR: u64 = 4;
pub(super) const T_SCENE: u64 = 5;
pub(super) const T_LOG: u64 = 6;

/// A deterministic 32-hex-digit token.
pub fn token(seed: u64, keys: &[u64]) -> String {
    let mut all = vec![seed, TOKEN_TAG];
    all.extend_from_slice(keys);
    let h = hash_keys(&all);
    format!("{h:016x}{:016x}", mix64(h ^ 0x5DEE_CE66_D1CE_4E5B))
}

#[derive(Serialize)]
pub(super) struct SampleRow {
    pub(super) token: String,
    pub(super) timestamp: u64,
    pub(super) prev: String,
    pub(super) next: String,
    pub(super) scene_token: String,
}

#[derive(Serialize)]
pub(super) struct SampleDataRow {
    pub(super) token: String,
    pub(super) sample_token: String,
    pub(super) ego_pose_token: String,
    pub(super) calibrated_sensor_token: String,
    pub(super) timestamp: u64,
    pub(super) fileformat: &'static str,
    pub(super) is_key_frame: bool,
    pub(super) height: u32,
    pub(super) width: u32,
    pub(super) filename: String,
    pub(super) prev: String,
    pub(super) next: String,
}

#[derive(Serialize)]
pub(super) struct EgoPoseRow {
    pub(super) token: String,
    pub(super) timestamp: u64,
    pub(super) rotation: [f64; 4],
    pub(super) translation: [f64; 3],
}

#[derive(Serialize)]
pub(super) struct CalibratedSensorRow {
    pub(super) token: String,
    pub(super) sensor_token: String,
    pub(super) translation: [f64; 3],
    pub(super) rotation: [f64; 4],
    pub(super) camera_intrinsic: Vec<[f64; 3]>,
}

#[derive(Serialize)]
pub(super) struct SensorRow {
    pub(super) token: String,
    pub(super) channel: &'static str,
    pub(super) modality: &'static str,
}

#[derive(Serialize)]
pub(super) struct SceneRow {
    pub(super) token: String,
    pub(super) log_token: String,
    pub(super) nbr_samples: usize,
    pub(super) first_sample_token: String,
    pub(super) last_sample_token: String,
    pub(super) name: String,
    pub(super) description: String,
}

#[derive(Serialize)]
pub(super) struct LogRow {
    pub(super) token: String,
    pub(super) logfile: String,
    pub(super) vehicle: &'static str,
    pub(super) date_captured: String,
    pub(super) location: String,
}

/// The rows of one version's tables.
#[derive(Default)]
pub(super) struct Tables {
    pub(super) sample: Vec<SampleRow>,
    pub(super) sample_data: Vec<SampleDataRow>,
    pub(super) ego_pose: Vec<EgoPoseRow>,
    pub(super) calibrated_sensor: Vec<CalibratedSensorRow>,
    pub(super) sensor: Vec<SensorRow>,
    pub(super) scene: Vec<SceneRow>,
    pub(super) log: Vec<LogRow>,
}

impl Tables {
    pub(super) fn write(&self, dir: &Path) -> Result<(), SynthError> {
        mkdirs(dir)?;
        fn put<T: Serialize>(dir: &Path, name: &str, rows: &[T]) -> Result<(), SynthError> {
            let text = serde_json::to_vec_pretty(rows)?;
            write_atomic(&dir.join(format!("{name}.json")), &text)
        }
        put(dir, "sample", &self.sample)?;
        put(dir, "sample_data", &self.sample_data)?;
        put(dir, "ego_pose", &self.ego_pose)?;
        put(dir, "calibrated_sensor", &self.calibrated_sensor)?;
        put(dir, "sensor", &self.sensor)?;
        put(dir, "scene", &self.scene)?;
        put(dir, "log", &self.log)
    }
}

/// Channels in table order: LIDAR_TOP, then the cameras.
pub(super) fn channels() -> [&'static str; 7] {
    let mut c = [LIDAR_CHANNEL; 7];
    c[1..].copy_from_slice(&CAMERAS);
    c
}

pub(super) fn opt_token(t: Option<String>) -> String {
    t.unwrap_or_default()
}
