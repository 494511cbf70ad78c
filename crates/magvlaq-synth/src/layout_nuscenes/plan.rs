//! Planning the drives: each config sequence's trainval and test drive, placed side by
//! side in its location's UTM zone, cut into scenes, with dates and log names.

use super::*;

/// Drives start this far east and north of every map origin of their zone (m).
pub(super) const PLACEMENT_MARGIN_M: f64 = 300.0;
/// Gap between the areas of consecutive drives of a zone (m).
pub(super) const DRIVE_GAP_M: f64 = 500.0;
/// Margin around a world's intersections counted as its area (m).
pub(super) const WORLD_MARGIN_M: f64 = 100.0;
/// World ids of the test drives start here (trainval drive k uses world k).
pub(super) const TEST_WORLD_BASE: usize = 1 << 20;
/// Start of the first log (2018-07-23 00:00:00 UTC, seconds); one drive per day.
pub(super) const FIRST_DAY_UNIX_S: i64 = 1_532_304_000;
/// Local start hour of every log.
pub(super) const LOCAL_START_HOUR: i64 = 10;

/// One drive's share of a [`NuscenesSequence`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NuscenesDrive {
    pub version: String,
    pub logfile: String,
    pub samples: usize,
    pub scenes: usize,
    pub tiles: usize,
    /// UTM (east, north) of the drive's world origin: sample UTM = this + pose (x, y).
    pub utm_origin: [f64; 2],
    pub path_length_m: f64,
}

/// What the nuScenes-AG writer wrote for one config sequence.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NuscenesSequence {
    pub location: String,
    pub zone: u8,
    pub ground_resolution_m_per_px: f64,
    pub trainval: NuscenesDrive,
    pub test: NuscenesDrive,
}

/// One planned drive: its world, placement and names.
#[derive(Debug, Clone)]
pub struct Drive {
    /// Index into [`VERSIONS`].
    pub version: usize,
    pub sequence: usize,
    pub location: String,
    pub world: World,
    pub zone: UtmZone,
    pub utm_origin: [f64; 2],
    pub seed: u64,
    pub vehicle: &'static str,
    pub logfile: String,
    pub date: String,
    pub start_us: u64,
    pub tiles: Vec<TileSpec>,
}

impl Drive {
    /// UTM (east, north) of sample `f`.
    pub fn sample_utm(&self, f: usize) -> [f64; 2] {
        let p = &self.world.poses[f];
        [self.utm_origin[0] + p.x, self.utm_origin[1] + p.y]
    }
}

/// Samples of a sequence's test drive.
pub fn test_samples(cfg: &SynthConfig) -> usize {
    ((cfg.frames_per_sequence as f64 * cfg.nuscenes.test_fraction).ceil() as usize).max(2)
}

/// Scene lengths of a drive of `n` samples: `ceil(n / samples_per_scene)` near-equal parts.
pub fn scene_lengths(n: usize, per_scene: usize) -> Vec<usize> {
    let k = n.div_ceil(per_scene.max(1)).max(1);
    (0..k).map(|i| n / k + usize::from(i < n % k)).collect()
}

/// Howard Hinnant's civil-from-days: (year, month, day) of days since 1970-01-01.
pub(super) fn civil_from_days(z: i64) -> (i64, i64, i64) {
    let z = z + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    (yoe + era * 400 + i64::from(m <= 2), m, d)
}

/// Vehicle, UTC offset (hours) and its text for a location.
pub(super) fn vehicle_and_tz(location: &str) -> (&'static str, i64, &'static str) {
    if location == BOSTON {
        ("n008", -4, "-0400")
    } else {
        ("n015", 8, "+0800")
    }
}

/// Plans every drive: trainval and test drive of each sequence, in sequence order.
pub fn plan(cfg: &SynthConfig) -> Result<Vec<Drive>, SynthError> {
    let nus = &cfg.nuscenes;
    let mut test_cfg = cfg.clone();
    test_cfg.frames_per_sequence = test_samples(cfg);
    let aerial_cfg = tile_config(cfg);
    // Per zone: the anchor north-east of all its map origins and the running east cursor.
    let mut cursors: BTreeMap<u8, ([f64; 2], f64)> = BTreeMap::new();
    let mut drives = Vec::with_capacity(2 * cfg.sequences);
    for k in 0..cfg.sequences {
        let location = nus.locations[k % nus.locations.len()].clone();
        let origin = map_origin(&location)?;
        for version in 0..VERSIONS.len() {
            let (world_id, wcfg) = if version == 0 { (k, cfg) } else { (TEST_WORLD_BASE + k, &test_cfg) };
            let world = World::build(wcfg, world_id)?;
            let seed = hash_keys(&[cfg.seed, tag::SEQUENCE, world_id as u64]);
            let entry = match cursors.get(&origin.zone.number) {
                Some(e) => *e,
                None => {
                    let mut anchor = [f64::MIN, f64::MIN];
                    for (l, _, _) in LOCATION_ORIGINS {
                        let o = map_origin(l)?;
                        if o.zone == origin.zone {
                            anchor = [anchor[0].max(o.easting), anchor[1].max(o.northing)];
                        }
                    }
                    ([anchor[0] + PLACEMENT_MARGIN_M, anchor[1] + PLACEMENT_MARGIN_M], 0.0)
                }
            };
            let (anchor, cursor) = entry;
            let (mut lo, mut hi) = ([f64::MAX; 2], [f64::MIN; 2]);
            for n in &world.net.nodes {
                for a in 0..2 {
                    lo[a] = lo[a].min(f64::from(n[a]) - WORLD_MARGIN_M);
                    hi[a] = hi[a].max(f64::from(n[a]) + WORLD_MARGIN_M);
                }
            }
            let utm_origin = [anchor[0] + cursor - lo[0], anchor[1] - lo[1]];
            cursors.insert(origin.zone.number, (anchor, cursor + (hi[0] - lo[0]) + DRIVE_GAP_M));
            let s_first = world.poses.first().map_or(0.0, |p| p.s);
            let s_last = world.poses.last().map_or(0.0, |p| p.s);
            let tiles =
                aerial::place_tiles(&world, &aerial_cfg, s_first, s_last, &mut Rng::derive(&[seed, tag::TILES]));
            let (vehicle, tz, tz_text) = vehicle_and_tz(&location);
            let day = (2 * k + version) as i64;
            let start_s = FIRST_DAY_UNIX_S + day * 86_400 + (LOCAL_START_HOUR - tz) * 3600;
            let local = start_s + tz * 3600;
            let (y, m, d) = civil_from_days(local.div_euclid(86_400));
            let secs = local.rem_euclid(86_400);
            let logfile = format!(
                "{vehicle}-{y:04}-{m:02}-{d:02}-{:02}-{:02}-{:02}{tz_text}",
                secs / 3600,
                secs % 3600 / 60,
                secs % 60
            );
            drives.push(Drive {
                version,
                sequence: k,
                location: location.clone(),
                world,
                zone: origin.zone,
                utm_origin,
                seed,
                vehicle,
                logfile,
                date: format!("{y:04}-{m:02}-{d:02}"),
                start_us: (start_s as u64) * 1_000_000,
                tiles,
            });
        }
    }
    Ok(drives)
}

/// The aerial config with the nuScenes tile spacing.
pub(super) fn tile_config(cfg: &SynthConfig) -> AerialConfig {
    AerialConfig {
        spacing_min_m: cfg.nuscenes.tile_spacing_min_m,
        spacing_max_m: cfg.nuscenes.tile_spacing_max_m,
        ..cfg.aerial.clone()
    }
}
