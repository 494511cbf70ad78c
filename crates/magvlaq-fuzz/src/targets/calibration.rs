//! KITTI-360 calibration files: one of the four files replaced by the input, then the
//! reader and the projections that colour LiDAR points.

use std::path::PathBuf;

use magvlaq_data::calib::{
    write_calibration, Kitti360Calib, MeiCamera, CAM_TO_POSE_FILE, CAM_TO_VELO_FILE, FISHEYE_FILES, PERSPECTIVE_FILE,
};
use magvlaq_data::fixtures::fixture_calibration;

use super::{select, setup, with_selector};
use crate::{FuzzError, Outcome, Target};

/// Points in front of and around the car, for the projections.
const PROBE_POINTS: [[f32; 3]; 4] = [[10.0, 0.0, 0.0], [5.0, 2.0, -1.0], [-3.0, 1.0, 0.5], [0.0, 0.0, 0.0]];
/// Image size the projections are asked for.
const PROBE_IMAGE: [u32; 2] = [1408, 376];

pub struct Calibration {
    dir: tempfile::TempDir,
    /// `(file, its valid bytes)`.
    files: Vec<(PathBuf, Vec<u8>)>,
}

impl Calibration {
    pub fn new() -> Result<Self, FuzzError> {
        let err = setup("calibration");
        let dir = super::scratch_dir().map_err(|e| err(e.to_string()))?;
        // The test fixture plus both fisheye cameras, so the MEI parser is fuzzed too.
        let mut calib = fixture_calibration();
        let mei = MeiCamera {
            xi: 2.2,
            k1: 0.016,
            k2: 1.6,
            p1: 0.0004,
            p2: 0.0004,
            gamma1: 1336.0,
            gamma2: 1336.0,
            u0: 716.9,
            v0: 705.7,
            width: 1400,
            height: 1400,
        };
        for (cam, _) in FISHEYE_FILES {
            calib.fisheye.insert(cam.to_string(), mei);
            calib.cam_to_pose.insert(cam.to_string(), calib.cam0_to_velo);
        }
        write_calibration(dir.path(), &calib).map_err(|e| err(e.to_string()))?;
        let mut names = vec![CAM_TO_VELO_FILE, CAM_TO_POSE_FILE, PERSPECTIVE_FILE];
        names.extend(FISHEYE_FILES.iter().map(|(_, f)| *f));
        // The files the fixture writes (the optional ones only where it has them).
        let files = names
            .into_iter()
            .map(|n| dir.path().join(n))
            .filter(|p| p.is_file())
            .map(|p| std::fs::read(&p).map(|b| (p.clone(), b)).map_err(|e| err(format!("{}: {e}", p.display()))))
            .collect::<Result<Vec<_>, _>>()?;
        if files.is_empty() {
            return Err(err("the fixture calibration wrote no files".into()));
        }
        Ok(Self { dir, files })
    }
}

impl Target for Calibration {
    fn name(&self) -> &'static str {
        "calibration"
    }

    fn seeds(&self) -> Vec<Vec<u8>> {
        self.files.iter().enumerate().map(|(i, (_, b))| with_selector(i, b)).collect()
    }

    fn run(&mut self, input: &[u8]) -> Result<Outcome, String> {
        let (sel, rest) = select(input, self.files.len());
        let (path, original) = &self.files[sel];
        std::fs::write(path, rest).map_err(|e| format!("writing {}: {e}", path.display()))?;
        let read = Kitti360Calib::read(self.dir.path());
        std::fs::write(path, original).map_err(|e| format!("restoring {}: {e}", path.display()))?;
        let Ok(calib) = read else { return Ok(Outcome::Refused) };
        let _ = calib.project_to_image00(&PROBE_POINTS, PROBE_IMAGE);
        for (cam, _) in FISHEYE_FILES {
            let _ = calib.project_to_fisheye(cam, &PROBE_POINTS, PROBE_IMAGE);
        }
        Ok(Outcome::Accepted)
    }
}
