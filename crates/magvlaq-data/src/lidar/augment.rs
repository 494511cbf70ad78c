//! The reference's training augmentation of raw LiDAR scans (velodyne frame, metres,
//! before [`utonia_input`](super::utonia_input)): a full yaw rotation, roll and pitch
//! within +-pi/16, a scale jitter of +-10%, and dropping the RGB and the normal channels
//! with probability 0.3 each (independently). The scale follows [`ScaleLaw`]: one uniform
//! factor (ours, the default), or the official code's log-uniform isotropic factor times a
//! log-uniform factor per axis (`datasets_ws_kitti360.py` `_rand_scale_jitter`,
//! `_rand_anisotropic_jitter`).
//!
//! A draw is a pure function of a u64 seed (SplitMix64), so a training run can replay
//! the augmentation of any sample.

use crate::rng::SplitMix64;
use std::f64::consts::{PI, TAU};

use serde::{Deserialize, Serialize};

use crate::error::{DataError, Result};
use crate::lidar::features::UtoniaInputConfig;

/// Largest roll / pitch of the reference, radians.
pub const DEFAULT_MAX_TILT: f32 = std::f32::consts::PI / 16.0;
/// Half-width of the reference's uniform scale jitter.
pub const DEFAULT_SCALE_JITTER: f32 = 0.1;
/// Probability of dropping the RGB channels.
pub const DEFAULT_DROP_RGB: f32 = 0.3;
/// Probability of dropping the normal channels.
pub const DEFAULT_DROP_NORMALS: f32 = 0.3;

/// The draws' generator, with the signed uniform they use.
trait Signed {
    /// Uniform in [-1, 1).
    fn signed(&mut self) -> f64;
}

impl Signed for SplitMix64 {
    fn signed(&mut self) -> f64 {
        2.0 * self.unit() - 1.0
    }
}

/// How the scale jitter j is drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ScaleLaw {
    /// One factor uniform in [1 - j, 1 + j] for all axes (ours).
    #[default]
    Uniform,
    /// The official code's: with eta = 1 + j, an isotropic factor s = exp(U(-ln eta,
    /// ln eta)) times one such factor per axis, so axis k is scaled by s a_k.
    LogUniformAnisotropic,
}

/// Augmentation settings; `Default` is the reference's, [`LidarAugment::none`] the
/// identity.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LidarAugment {
    /// Rotate about z by a uniform angle in [0, 2 pi).
    pub yaw: bool,
    /// Roll and pitch are each uniform in [-max_tilt, max_tilt], radians.
    pub max_tilt: f32,
    /// Half-width j of the scale jitter (see `scale_law`).
    pub scale_jitter: f32,
    /// How the scale is drawn from `scale_jitter`.
    pub scale_law: ScaleLaw,
    /// Probability of dropping the RGB channels.
    pub drop_rgb: f32,
    /// Probability of dropping the normal channels.
    pub drop_normals: f32,
}

impl Default for LidarAugment {
    fn default() -> Self {
        Self {
            yaw: true,
            max_tilt: DEFAULT_MAX_TILT,
            scale_jitter: DEFAULT_SCALE_JITTER,
            scale_law: ScaleLaw::Uniform,
            drop_rgb: DEFAULT_DROP_RGB,
            drop_normals: DEFAULT_DROP_NORMALS,
        }
    }
}

/// One augmentation, drawn by [`LidarAugment::draw`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AugmentDraw {
    /// `R = Rz(yaw) * Ry(pitch) * Rx(roll)`, row-major, applied as `R * p`.
    pub rotation: [[f32; 3]; 3],
    /// The isotropic scale factor.
    pub scale: f32,
    /// The factor of each axis after the rotation: `scale` on every axis for
    /// [`ScaleLaw::Uniform`], `scale * a_k` for [`ScaleLaw::LogUniformAnisotropic`].
    pub axis_scale: [f32; 3],
    pub keep_rgb: bool,
    pub keep_normals: bool,
    /// The angles behind `rotation`, radians (for logs).
    pub roll: f32,
    pub pitch: f32,
    pub yaw: f32,
}

impl AugmentDraw {
    /// No change.
    pub fn identity() -> Self {
        Self {
            rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            scale: 1.0,
            axis_scale: [1.0; 3],
            keep_rgb: true,
            keep_normals: true,
            roll: 0.0,
            pitch: 0.0,
            yaw: 0.0,
        }
    }
}

/// `Rz(yaw) * Ry(pitch) * Rx(roll)` in f64.
fn rotation_zyx(roll: f64, pitch: f64, yaw: f64) -> [[f64; 3]; 3] {
    let (sx, cx) = roll.sin_cos();
    let (sy, cy) = pitch.sin_cos();
    let (sz, cz) = yaw.sin_cos();
    [
        [cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx],
        [sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx],
        [-sy, cy * sx, cy * cx],
    ]
}

impl LidarAugment {
    /// The identity: no rotation, no scaling, nothing dropped.
    pub fn none() -> Self {
        Self {
            yaw: false,
            max_tilt: 0.0,
            scale_jitter: 0.0,
            scale_law: ScaleLaw::Uniform,
            drop_rgb: 0.0,
            drop_normals: 0.0,
        }
    }

    /// max_tilt in [0, pi/2], scale_jitter in [0, 1), drop probabilities in [0, 1].
    pub fn validate(&self) -> Result<()> {
        let tilt = f64::from(self.max_tilt);
        if !(tilt.is_finite() && (0.0..=PI / 2.0).contains(&tilt)) {
            return Err(DataError::BadConfig(format!("LiDAR max_tilt must lie in [0, pi/2], got {}", self.max_tilt)));
        }
        if !(self.scale_jitter.is_finite() && (0.0..1.0).contains(&self.scale_jitter)) {
            return Err(DataError::BadConfig(format!(
                "LiDAR scale_jitter must lie in [0, 1), got {}",
                self.scale_jitter
            )));
        }
        for (name, p) in [("drop_rgb", self.drop_rgb), ("drop_normals", self.drop_normals)] {
            if !(0.0..=1.0).contains(&p) {
                return Err(DataError::BadConfig(format!("LiDAR {name} must lie in [0, 1], got {p}")));
            }
        }
        Ok(())
    }

    /// The augmentation for `seed`: the same seed gives the same draw. Nine uniforms are
    /// always drawn, in the order yaw, roll, pitch, scale, RGB, normals, then the three
    /// axes' scales, so switching one part off (or changing the scale law) leaves the
    /// others as they were.
    pub fn draw(&self, seed: u64) -> AugmentDraw {
        let mut rng = SplitMix64::from_state(seed);
        let (u_yaw, u_roll, u_pitch, u_scale) = (rng.unit(), rng.signed(), rng.signed(), rng.signed());
        let (u_rgb, u_normals) = (rng.unit(), rng.unit());
        let u_axes = [rng.signed(), rng.signed(), rng.signed()];
        let j = f64::from(self.scale_jitter);
        let (scale, axis_scale) = match self.scale_law {
            ScaleLaw::Uniform => {
                let s = 1.0 + j * u_scale;
                (s, [s; 3])
            }
            ScaleLaw::LogUniformAnisotropic => {
                let log_eta = j.ln_1p();
                let s = (log_eta * u_scale).exp();
                (s, u_axes.map(|u| s * (log_eta * u).exp()))
            }
        };
        let tilt = f64::from(self.max_tilt);
        let yaw = if self.yaw { TAU * u_yaw } else { 0.0 };
        let (roll, pitch) = (tilt * u_roll, tilt * u_pitch);
        let r = rotation_zyx(roll, pitch, yaw);
        AugmentDraw {
            rotation: r.map(|row| row.map(|x| x as f32)),
            scale: scale as f32,
            axis_scale: axis_scale.map(|x| x as f32),
            keep_rgb: u_rgb >= f64::from(self.drop_rgb),
            keep_normals: u_normals >= f64::from(self.drop_normals),
            roll: roll as f32,
            pitch: pitch as f32,
            yaw: yaw as f32,
        }
    }

    /// Rotates the points about the sensor origin, then scales each axis:
    /// `p'_k = axis_scale_k (R p)_k` (computed in f64). xyz: [N][3] -> [N][3]
    pub fn apply(draw: &AugmentDraw, xyz: &[[f32; 3]]) -> Vec<[f32; 3]> {
        let r = draw.rotation.map(|row| row.map(f64::from));
        let s = draw.axis_scale.map(f64::from);
        xyz.iter()
            .map(|p| {
                let p = p.map(f64::from);
                [0, 1, 2].map(|k| ((r[k][0] * p[0] + r[k][1] * p[1] + r[k][2] * p[2]) * s[k]) as f32)
            })
            .collect()
    }

    /// The Utonia input settings of an augmented scan: `base` with RGB and normals
    /// switched off where the draw drops them.
    pub fn input_config(draw: &AugmentDraw, base: &UtoniaInputConfig) -> UtoniaInputConfig {
        UtoniaInputConfig {
            use_rgb: base.use_rgb && draw.keep_rgb,
            use_normals: base.use_normals && draw.keep_normals,
            ..*base
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const DRAWS: u64 = 10_000;
    const FREQ_TOL: f64 = 0.02;

    fn det(r: &[[f32; 3]; 3]) -> f64 {
        let r = r.map(|row| row.map(f64::from));
        r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1]) - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
            + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0])
    }

    #[test]
    fn rotation_is_orthonormal_with_det_one() {
        let aug = LidarAugment::default();
        for seed in 0..200 {
            let r = aug.draw(seed).rotation;
            for i in 0..3 {
                for j in 0..3 {
                    let dot: f64 = (0..3).map(|k| f64::from(r[i][k]) * f64::from(r[j][k])).sum();
                    let want = if i == j { 1.0 } else { 0.0 };
                    assert!((dot - want).abs() < 1e-6, "seed {seed}: R R^T[{i}][{j}] = {dot}");
                }
            }
            assert!((det(&r) - 1.0).abs() < 1e-6, "seed {seed}: det {}", det(&r));
        }
    }

    #[test]
    fn rotation_matches_the_angles() {
        let d = LidarAugment::default().draw(7);
        let r = d.rotation;
        // For Rz * Ry * Rx: r20 = -sin(pitch), r21 / r22 = tan(roll), r10 / r00 = tan(yaw).
        assert!((f64::from(r[2][0]) + f64::from(d.pitch).sin()).abs() < 1e-6);
        assert!((f64::from(r[2][1]).atan2(f64::from(r[2][2])) - f64::from(d.roll)).abs() < 1e-5);
        let yaw = f64::from(r[1][0]).atan2(f64::from(r[0][0])).rem_euclid(TAU);
        assert!((yaw - f64::from(d.yaw)).abs() < 1e-5, "{yaw} vs {}", d.yaw);
    }

    #[test]
    fn distances_scale_by_the_drawn_scale() {
        let pts = [[1.0f32, 2.0, 3.0], [-4.0, 0.5, 2.0], [10.0, -7.0, 0.25], [0.0, 0.0, 0.0]];
        let dist = |a: [f32; 3], b: [f32; 3]| -> f64 {
            (0..3).map(|k| (f64::from(a[k]) - f64::from(b[k])).powi(2)).sum::<f64>().sqrt()
        };
        for seed in 0..50 {
            let d = LidarAugment::default().draw(seed);
            assert!((d.scale - 1.0).abs() <= DEFAULT_SCALE_JITTER + 1e-6);
            let out = LidarAugment::apply(&d, &pts);
            for i in 0..pts.len() {
                for j in 0..pts.len() {
                    let want = dist(pts[i], pts[j]) * f64::from(d.scale);
                    let got = dist(out[i], out[j]);
                    assert!((got - want).abs() <= 1e-5 * want.max(1.0), "seed {seed} ({i}, {j}): {got} vs {want}");
                }
            }
            // The sensor origin stays put.
            assert_eq!(out[3], [0.0, 0.0, 0.0]);
        }
    }

    #[test]
    fn draws_are_deterministic_per_seed() {
        let aug = LidarAugment::default();
        assert_eq!(aug.draw(42), aug.draw(42));
        assert_ne!(aug.draw(42), aug.draw(43));
        assert_ne!(aug.draw(0), aug.draw(1));
    }

    #[test]
    fn drop_frequencies_and_tilt_bound_over_many_draws() {
        let aug = LidarAugment::default();
        let (mut rgb, mut normals, mut both) = (0u64, 0u64, 0u64);
        let bound = f64::from(DEFAULT_MAX_TILT) + 1e-6;
        for seed in 0..DRAWS {
            let d = aug.draw(seed);
            rgb += u64::from(!d.keep_rgb);
            normals += u64::from(!d.keep_normals);
            both += u64::from(!d.keep_rgb && !d.keep_normals);
            assert!(f64::from(d.roll).abs() <= bound && f64::from(d.pitch).abs() <= bound, "seed {seed}: {d:?}");
            // The tilt of the rotated z axis never exceeds what roll and pitch allow.
            let r22 = f64::from(d.rotation[2][2]);
            assert!(r22 >= (bound.cos() * bound.cos()) - 1e-6, "seed {seed}: r22 {r22}");
            assert!((0.0..TAU as f32 + 1e-6).contains(&d.yaw));
        }
        let n = DRAWS as f64;
        for (what, count, want) in [("rgb", rgb, 0.3), ("normals", normals, 0.3), ("both", both, 0.09)] {
            let f = count as f64 / n;
            assert!((f - want).abs() < FREQ_TOL, "{what} dropped in {f} of draws, expected {want}");
        }
    }

    #[test]
    fn none_is_the_identity() {
        let aug = LidarAugment::none();
        let pts = [[1.5f32, -2.25, 3.0], [100.0, 0.001, -7.5]];
        let base = UtoniaInputConfig::default();
        for seed in 0..100 {
            let d = aug.draw(seed);
            assert_eq!(LidarAugment::apply(&d, &pts), pts.to_vec());
            assert_eq!(d.scale, 1.0);
            assert!(d.keep_rgb && d.keep_normals);
            assert_eq!(LidarAugment::input_config(&d, &base), base);
        }
        assert_eq!(LidarAugment::apply(&AugmentDraw::identity(), &pts), pts.to_vec());
    }

    #[test]
    fn input_config_drops_the_channels() {
        let base = UtoniaInputConfig::default();
        let mut d = AugmentDraw::identity();
        d.keep_rgb = false;
        let c = LidarAugment::input_config(&d, &base);
        assert!(!c.use_rgb && c.use_normals && c.sampling == base.sampling && c.normal_k == base.normal_k);
        d.keep_normals = false;
        let c = LidarAugment::input_config(&d, &base);
        assert!(!c.use_rgb && !c.use_normals);
        // A channel the base already leaves out stays out.
        let off = UtoniaInputConfig { use_rgb: false, ..base };
        assert!(!LidarAugment::input_config(&AugmentDraw::identity(), &off).use_rgb);
    }

    #[test]
    fn log_uniform_anisotropic_law_matches_the_official_code() {
        let aug = LidarAugment { scale_law: ScaleLaw::LogUniformAnisotropic, ..LidarAugment::default() };
        let eta = 1.0 + f64::from(DEFAULT_SCALE_JITTER);
        let uniform = LidarAugment::default();
        let mut below = [0u64; 3];
        let mut mean_log = 0.0;
        for seed in 0..DRAWS {
            let d = aug.draw(seed);
            // The rest of the draw is the uniform law's, part for part.
            let u = uniform.draw(seed);
            assert_eq!((d.rotation, d.keep_rgb, d.keep_normals), (u.rotation, u.keep_rgb, u.keep_normals));
            let s = f64::from(d.scale);
            assert!((1.0 / eta - 1e-6..=eta + 1e-6).contains(&s), "seed {seed}: s {s}");
            for k in 0..3 {
                let a = f64::from(d.axis_scale[k]) / s;
                assert!((1.0 / eta - 1e-5..=eta + 1e-5).contains(&a), "seed {seed}: a_{k} {a}");
                below[k] += u64::from(a < 1.0);
            }
            mean_log += s.ln() / DRAWS as f64;
            // Axis k of the rotated point is scaled by axis_scale[k].
            let p = [[3.0f32, -1.0, 2.0]];
            let rotated = LidarAugment::apply(&AugmentDraw { axis_scale: [1.0; 3], ..d }, &p)[0];
            let out = LidarAugment::apply(&d, &p)[0];
            for k in 0..3 {
                let want = f64::from(rotated[k]) * f64::from(d.axis_scale[k]);
                assert!((f64::from(out[k]) - want).abs() < 1e-5, "seed {seed} axis {k}");
            }
        }
        // log s and log a_k are uniform on [-ln eta, ln eta]: symmetric about 0.
        assert!(mean_log.abs() < 0.1 * eta.ln(), "mean log scale {mean_log}");
        for (k, b) in below.iter().enumerate() {
            let f = *b as f64 / DRAWS as f64;
            assert!((f - 0.5).abs() < FREQ_TOL, "axis {k}: a < 1 in {f} of draws");
        }
        // The axes differ from each other (anisotropic), the uniform law's never do.
        let d = aug.draw(3);
        assert!(d.axis_scale[0] != d.axis_scale[1] && d.axis_scale[1] != d.axis_scale[2]);
        let u = uniform.draw(3);
        assert_eq!(u.axis_scale, [u.scale; 3]);
        let parsed: LidarAugment = serde_json::from_str(r#"{"scale_law": "log_uniform_anisotropic"}"#).unwrap();
        assert_eq!(parsed.scale_law, ScaleLaw::LogUniformAnisotropic);
    }

    #[test]
    fn defaults_serde_and_validation() {
        let aug = LidarAugment::default();
        aug.validate().unwrap();
        LidarAugment::none().validate().unwrap();
        let json = serde_json::to_string(&aug).unwrap();
        let back: LidarAugment = serde_json::from_str(&json).unwrap();
        assert_eq!(back, aug);
        let partial: LidarAugment = serde_json::from_str(r#"{"yaw": false}"#).unwrap();
        assert_eq!(partial, LidarAugment { yaw: false, ..LidarAugment::default() });
        assert!(serde_json::from_str::<LidarAugment>(r#"{"yaww": false}"#).is_err());
        assert!(LidarAugment { drop_rgb: 1.5, ..aug }.validate().is_err());
        assert!(LidarAugment { scale_jitter: 1.0, ..aug }.validate().is_err());
        assert!(LidarAugment { max_tilt: f32::NAN, ..aug }.validate().is_err());
    }
}
