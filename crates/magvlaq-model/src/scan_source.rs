//! Ground samples whose LiDAR tokens a frozen Utonia's cache already holds, read without
//! their scan: a sample's *source* names every file and setting its Utonia input is
//! prepared from, so the cache can say, before anything is read, that it holds the tokens
//! ([`LidarCache::lookup_source`]). Reading a scan, colouring its points and estimating
//! its normals cost more than the rest of a cached training step (measured: normals alone
//! were 19% of a training run's CPU time on the demo preset), and each training query
//! is read once per epoch and each validation query once per evaluation.

use std::path::Path;

use magvlaq_data::imageio::RgbImage;
use magvlaq_data::lidar::colour::PointColours;
use magvlaq_data::lidar::UtoniaInputConfig;
use magvlaq_data::{DatasetKind, Modalities, SplitView};
use rayon::prelude::*;

use crate::embed::{cloud_of, ground_image, heading_of, load_ground_raw, SensorDrop};
use crate::encoders::utonia::UtoniaEncoder;
use crate::error::{ModelError, Result};
use crate::lidar_cache::{LidarCache, Scan};

/// `path` as `path|size|modified (ns since the epoch)`, or None when it cannot be read
/// (the load then reports it).
pub(crate) fn file_identity(path: &Path) -> Option<String> {
    let meta = std::fs::metadata(path).ok()?;
    let modified = meta.modified().ok()?.duration_since(std::time::UNIX_EPOCH).ok()?.as_nanos();
    Some(format!("{}|{}|{modified}", path.display(), meta.len()))
}

/// The source of query `i`'s Utonia input under `cfg`, as [`load_ground_raw`] +
/// [`cloud_of`] prepare it: the scan file, its point format and the dataset kind; the
/// camera files and the calibration when the points are coloured; the heading when the
/// scan is turned north-up; the settings. A file changed on disk (size or modification
/// time) gives another source. None when the query has no scan to read (the LiDAR is
/// dropped) or a file or the heading cannot be read (the load then says why).
pub fn scan_source(
    view: &SplitView,
    i: usize,
    drop: Option<SensorDrop>,
    colour: Option<PointColours>,
    cfg: &UtoniaInputConfig,
) -> Option<String> {
    if drop == Some(SensorDrop::Lidar) {
        return None;
    }
    let q = view.queries.get(i)?;
    let mut s = format!("{:?}|{:?}|{cfg:?}|scan:{}", view.kind, q.point_format, file_identity(&q.lidar)?);
    // The colouring rule of `load_ground_raw`, conservatively: every camera file the
    // query names, whichever one colours it, and the calibration it is projected through
    // (KITTI: the root's; nuScenes: each camera's view).
    let coloured =
        colour.filter(|c| *c != PointColours::Uncoloured && drop != Some(SensorDrop::Camera) && !q.images.is_empty());
    let calibration = match view.kind {
        DatasetKind::Kitti360Ag => view.calib.as_ref().map(|c| format!("{c:?}")),
        DatasetKind::NuscenesAg => Some(format!("{:?}", q.camera_views)),
    };
    if let (Some(source), Some(calib)) = (coloured, calibration) {
        s.push_str(&format!("|colours:{source:?}|{calib}"));
        for p in q.images.iter().chain(&q.fisheye_pair) {
            s.push_str(&format!("|{}", file_identity(p)?));
        }
    }
    if cfg.north_up {
        s.push_str(&format!("|heading:{:016x}", heading_of(view, i).ok()?.to_bits()));
    }
    Some(s)
}

/// As `embed::load_ground_batch`, each scan first looked up by its source in `cache`
/// (for `encoder`, bound with [`LidarCache::prepare`]): a found scan is not read, only
/// its camera image; a read one carries its source, so the cache remembers it. Without a
/// cache that applies every scan is read, with no source.
/// rows: B query rows -> (B images unless the camera is dropped, B scans unless the
/// LiDAR is)
pub fn load_ground_scans(
    view: &SplitView,
    rows: &[usize],
    drop: Option<SensorDrop>,
    colour: Option<PointColours>,
    lidar: &UtoniaInputConfig,
    cache: Option<(&LidarCache, &UtoniaEncoder)>,
) -> Result<(Vec<RgbImage>, Vec<Scan>)> {
    let samples = rows
        .par_iter()
        .map(|&i| {
            let source = cache.and_then(|_| scan_source(view, i, drop, colour, lidar));
            let found = cache.zip(source.as_deref()).and_then(|((c, enc), s)| c.lookup_source(s, enc));
            if let Some(found) = found {
                let modalities = Modalities { camera: drop != Some(SensorDrop::Camera), lidar: false };
                let obs = view.load_query(i, modalities).map_err(ModelError::Data)?;
                return Ok((Some(Scan::Cached(found)), ground_image(&obs.images)));
            }
            let raw = load_ground_raw(view, i, drop, colour)?;
            let cloud = cloud_of(&raw, lidar)?;
            Ok((cloud.map(|cloud| Scan::Loaded { cloud, source }), raw.image))
        })
        .collect::<Result<Vec<_>>>()?;
    let mut images = Vec::with_capacity(rows.len());
    let mut scans = Vec::with_capacity(rows.len());
    for (scan, image) in samples {
        scans.extend(scan);
        images.extend(image);
    }
    Ok((images, scans))
}
