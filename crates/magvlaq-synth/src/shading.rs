//! Shading for the ground cameras: sky gradient, sun and sky light, cast shadows, haze.

use crate::color::Rgb;
use crate::math::V3;
use crate::world::{Surface, World};

/// Sky colour at the zenith and at the horizon.
const SKY_ZENITH: Rgb = Rgb::new(0.36, 0.55, 0.86);
const SKY_HORIZON: Rgb = Rgb::new(0.80, 0.85, 0.92);
/// Sun and ambient (sky) light strengths.
pub const SUN: f32 = 0.62;
pub const AMBIENT: f32 = 0.42;
/// Haze distance (m): contrast falls to 1/e at this range.
const HAZE_M: f32 = 450.0;
/// Offset of shadow-ray origins along the normal (m).
const SHADOW_BIAS_M: f32 = 0.02;

/// The sky seen along a direction.
pub fn sky(d: V3) -> Rgb {
    let t = d.z.clamp(0.0, 1.0).sqrt();
    SKY_HORIZON.mix(SKY_ZENITH, t)
}

/// Lit colour of a surface seen along `d`.
pub fn lit(world: &World, s: &Surface, d: V3) -> Rgb {
    let n = if s.n.dot(d) > 0.0 { -s.n } else { s.n };
    let lambert = n.dot(world.sun).max(0.0);
    let visible = if lambert > 0.0 {
        if world.occluded(s.p + n * SHADOW_BIAS_M, world.sun, world.shadow_ray_m) {
            0.0
        } else {
            1.0
        }
    } else {
        0.0
    };
    let sky_light = AMBIENT * (0.7 + 0.3 * n.z.max(0.0));
    s.albedo.scale(sky_light + SUN * lambert * visible)
}

/// Colour of a camera ray (sky when it hits nothing within `tmax`).
pub fn camera_ray(world: &World, o: V3, d: V3, tmax: f32) -> Rgb {
    match world.trace(o, d, tmax) {
        Some(s) => {
            let c = lit(world, &s, d);
            let haze = 1.0 - (-s.t / HAZE_M).exp();
            c.mix(SKY_HORIZON, haze)
        }
        None => sky(d),
    }
}
