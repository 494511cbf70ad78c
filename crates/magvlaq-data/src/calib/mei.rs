//! The MEI (unified omnidirectional) camera model of KITTI-360's fisheyes with
//! radial-tangential distortion: projection, unprojection, and the image_02 model scaled
//! to another image size (the synthetic world renders through it, once per pixel: the
//! methods are `#[inline]` so that the renderer in magvlaq-synth inlines them as before).

use super::MeiCamera;

/// KITTI-360 fisheye image side the MEI parameters below belong to (px).
const KITTI360_FISHEYE_SIDE: f64 = 1400.0;
/// KITTI-360 image_02 MEI parameters (xi, k1, k2, p1, p2, gamma1, gamma2, u0, v0).
const KITTI360_MEI: [f64; 9] = [
    2.213_404_750_785_489,
    1.679_823_566_011_368e-2,
    1.654_877_324_337_352_2,
    4.222_394_339_477_204_6e-4,
    4.246_213_426_099_758_4e-4,
    1.336_322_082_584_997_1e3,
    1.335_788_335_001_295_8e3,
    7.169_432_351_012_632e2,
    7.057_649_830_822_158e2,
];
/// Fixed-point iterations of the undistortion.
const UNDISTORT_ITERS: usize = 25;
/// Round-trip tolerance accepting an unprojected fisheye pixel (px).
const ROUND_TRIP_PX: f64 = 0.05;

impl MeiCamera {
    /// KITTI-360's image_02 model scaled to a square image of `side` pixels.
    pub fn kitti360_scaled(side: u32) -> Self {
        let s = f64::from(side) / KITTI360_FISHEYE_SIDE;
        let [xi, k1, k2, p1, p2, g1, g2, u0, v0] = KITTI360_MEI;
        Self { width: side, height: side, xi, k1, k2, p1, p2, gamma1: g1 * s, gamma2: g2 * s, u0: u0 * s, v0: v0 * s }
    }

    #[inline]
    fn distort(&self, m: [f64; 2]) -> [f64; 2] {
        let (x, y) = (m[0], m[1]);
        let r2 = x * x + y * y;
        let radial = 1.0 + self.k1 * r2 + self.k2 * r2 * r2;
        [
            x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x),
            y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y,
        ]
    }

    /// Pixel of a camera-frame point (None where the model is not defined).
    #[inline]
    pub fn project(&self, p: [f64; 3]) -> Option<[f64; 2]> {
        let n = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
        if n <= 0.0 {
            return None;
        }
        let den = p[2] / n + self.xi;
        if den <= 1e-9 {
            return None;
        }
        let m = [p[0] / n / den, p[1] / n / den];
        if (m[0] * m[0] + m[1] * m[1]) * (self.xi * self.xi - 1.0) > 1.0 {
            return None;
        }
        let d = self.distort(m);
        Some([self.gamma1 * d[0] + self.u0, self.gamma2 * d[1] + self.v0])
    }

    /// Unit ray (camera frame) through a pixel, if the pixel sees the world.
    #[inline]
    pub fn unproject(&self, u: f64, v: f64) -> Option<[f64; 3]> {
        let md = [(u - self.u0) / self.gamma1, (v - self.v0) / self.gamma2];
        let mut m = md;
        for _ in 0..UNDISTORT_ITERS {
            let (x, y) = (m[0], m[1]);
            let r2 = x * x + y * y;
            let radial = 1.0 + self.k1 * r2 + self.k2 * r2 * r2;
            let tx = 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x);
            let ty = self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y;
            m = [(md[0] - tx) / radial, (md[1] - ty) / radial];
        }
        let check = self.distort(m);
        if ((check[0] - md[0]) * self.gamma1).abs() > ROUND_TRIP_PX
            || ((check[1] - md[1]) * self.gamma2).abs() > ROUND_TRIP_PX
        {
            return None;
        }
        let r2 = m[0] * m[0] + m[1] * m[1];
        let disc = 1.0 + (1.0 - self.xi * self.xi) * r2;
        if disc < 0.0 {
            return None;
        }
        let f = (self.xi + disc.sqrt()) / (r2 + 1.0);
        let p = [f * m[0], f * m[1], f - self.xi];
        // Points with z < -1/xi lie on the far branch of the model.
        if p[2] * self.xi < -1.0 {
            return None;
        }
        Some(p)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mei_round_trip() {
        let m = MeiCamera::kitti360_scaled(160);
        let mut valid = 0;
        for v in (0..160).step_by(7) {
            for u in (0..160).step_by(7) {
                if let Some(r) = m.unproject(f64::from(u), f64::from(v)) {
                    valid += 1;
                    let p = m.project(r).expect("projects back");
                    assert!((p[0] - f64::from(u)).abs() < 0.1 && (p[1] - f64::from(v)).abs() < 0.1, "{u} {v} {p:?}");
                }
            }
        }
        assert!(valid > 300, "{valid}");
        // The optical axis lands on the principal point.
        let c = m.project([0.0, 0.0, 1.0]).expect("centre");
        assert!((c[0] - m.u0).abs() < 1e-9);
    }
}
