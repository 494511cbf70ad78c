//! GNSS/INS records in KITTI's oxts format (30 values per line), with position noise.

use magvlaq_geo::{utm_to_latlon, Hemisphere, Utm, UtmZone};

use crate::config::GnssConfig;
use crate::error::SynthError;
use crate::rng::Rng;
use crate::trajectory::Pose;

/// Altitude of the synthetic ground above the ellipsoid (m), roughly Karlsruhe.
pub const GROUND_ALTITUDE_M: f64 = 115.0;
/// Gravity (m/s^2) for the up acceleration.
const GRAVITY: f64 = 9.81;
/// navstat, numsats, posmode, velmode, orimode of an RTK fix.
const STATUS: [u32; 5] = [4, 10, 5, 5, 6];
/// Velocity accuracy (m/s).
const VEL_ACCURACY: f64 = 0.02;

/// A noisy GNSS record of one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Oxts {
    pub lat: f64,
    pub lon: f64,
    pub alt: f64,
    pub yaw: f64,
    /// Noisy UTM position written (easting, northing).
    pub utm: [f64; 2],
    pub forward_speed: f64,
    pub yaw_rate: f64,
    pub forward_accel: f64,
    pub pos_accuracy: f64,
}

/// Records for a sequence of poses (local frame + UTM origin).
pub fn records(
    poses: &[Pose],
    origin: [f64; 2],
    zone: u8,
    cfg: &GnssConfig,
    frame_rate_hz: f64,
    rng: &mut Rng,
) -> Result<Vec<Oxts>, SynthError> {
    let zone = UtmZone::new(zone, Hemisphere::North)?;
    let a = (-1.0 / cfg.bias_frames).exp();
    let b = (1.0 - a * a).sqrt();
    let mut bias = [rng.normal() * cfg.bias_m, rng.normal() * cfg.bias_m];
    let dt = 1.0 / frame_rate_hz;
    let mut out = Vec::with_capacity(poses.len());
    let n = poses.len();
    for (k, p) in poses.iter().enumerate() {
        bias = [a * bias[0] + b * cfg.bias_m * rng.normal(), a * bias[1] + b * cfg.bias_m * rng.normal()];
        let e = origin[0] + p.x + bias[0] + cfg.noise_m * rng.normal();
        let nn = origin[1] + p.y + bias[1] + cfg.noise_m * rng.normal();
        let ll = utm_to_latlon(&Utm { easting: e, northing: nn, zone })?;
        let prev = poses[k.saturating_sub(1)];
        let next = poses[(k + 1).min(n - 1)];
        let steps = ((k + 1).min(n - 1) - k.saturating_sub(1)).max(1) as f64;
        let speed = (next.s - prev.s) / (steps * dt);
        let dyaw = wrap(next.yaw - prev.yaw);
        // One-sided speeds; at the ends both sides use the same segment (no acceleration).
        let speed_in = if k > 0 { (p.s - prev.s) / dt } else { (next.s - p.s) / dt };
        let speed_out = if k + 1 < n { (next.s - p.s) / dt } else { speed_in };
        let accel = if n > 1 { (speed_out - speed_in) / dt } else { 0.0 };
        out.push(Oxts {
            lat: ll.lat,
            lon: ll.lon,
            alt: GROUND_ALTITUDE_M + 0.05 * rng.normal(),
            yaw: wrap(p.yaw + cfg.yaw_noise_deg.to_radians() * rng.normal()),
            utm: [e, nn],
            forward_speed: speed,
            yaw_rate: dyaw / (steps * dt),
            forward_accel: accel,
            pos_accuracy: (cfg.noise_m * cfg.noise_m + cfg.bias_m * cfg.bias_m).sqrt().max(0.01),
        });
    }
    Ok(out)
}

/// An angle wrapped to (-pi, pi].
pub fn wrap(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    let mut r = a.rem_euclid(t);
    if r > std::f64::consts::PI {
        r -= t;
    }
    r
}

impl Oxts {
    /// The 30-value oxts line: lat lon alt roll pitch yaw vn ve vf vl vu ax ay az af al au
    /// wx wy wz wf wl wu pos_accuracy vel_accuracy navstat numsats posmode velmode orimode.
    pub fn line(&self) -> String {
        let (s, c) = self.yaw.sin_cos();
        let ve = self.forward_speed * c;
        let vn = self.forward_speed * s;
        let centripetal = self.forward_speed * self.yaw_rate;
        let floats = [
            self.alt,
            0.0,
            0.0,
            self.yaw,
            vn,
            ve,
            self.forward_speed,
            0.0,
            0.0,
            self.forward_accel,
            centripetal,
            GRAVITY,
            self.forward_accel,
            centripetal,
            GRAVITY,
            0.0,
            0.0,
            self.yaw_rate,
            0.0,
            0.0,
            self.yaw_rate,
            self.pos_accuracy,
            VEL_ACCURACY,
        ];
        let mut line = format!("{:.14} {:.14}", self.lat, self.lon);
        for v in floats {
            line.push_str(&format!(" {v:.9}"));
        }
        for v in STATUS {
            line.push_str(&format!(" {v}"));
        }
        line.push('\n');
        line
    }
}
