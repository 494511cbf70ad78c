//! Property tests: random positions over the whole UTM range (both hemispheres, the
//! Norway and Svalbard zone exceptions, a dataset forced into a neighbouring zone) round
//! trip lat/lon -> UTM -> lat/lon to well under a millimetre.

use magvlaq_geo::{latlon_to_utm, latlon_to_utm_in_zone, utm_to_latlon, Hemisphere, Utm, UtmZone};

/// Random cases per property.
const CASES: usize = 20_000;
/// Largest accepted round-trip error, metres.
const MAX_ERROR_M: f64 = 1e-4;
/// Metres per degree of latitude, for errors in degrees.
const METRES_PER_DEGREE: f64 = 111_320.0;

/// xorshift64*: seeded, so a failing case can be replayed.
struct Rng(u64);

impl Rng {
    /// Uniform in `[lo, hi)`.
    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        let u = (self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64;
        lo + u * (hi - lo)
    }
}

/// Round-trip error of one position in `zone`, metres (lat/lon difference on the ground).
fn round_trip_error(lat: f64, lon: f64, u: &Utm) -> f64 {
    let ll = utm_to_latlon(u).unwrap_or_else(|e| panic!("({lat}, {lon}) in zone {:?}: {e}", u.zone));
    let dn = (ll.lat - lat) * METRES_PER_DEGREE;
    let mut dlon = (ll.lon - lon).abs();
    if dlon > 180.0 {
        dlon = 360.0 - dlon;
    }
    dn.hypot(dlon * METRES_PER_DEGREE * lat.to_radians().cos())
}

#[test]
fn random_positions_round_trip_in_their_own_zone() {
    let mut rng = Rng(0x5eed_0001);
    let mut worst: f64 = 0.0;
    for _ in 0..CASES {
        let (lat, lon) = (rng.uniform(-80.0, 84.0), rng.uniform(-180.0, 180.0));
        let u = latlon_to_utm(lat, lon).unwrap();
        assert_eq!(u.zone.hemisphere == Hemisphere::North, lat >= 0.0, "({lat}, {lon})");
        worst = worst.max(round_trip_error(lat, lon, &u));
    }
    assert!(worst < MAX_ERROR_M, "worst round trip {worst} m");
}

#[test]
fn the_zone_exceptions_and_forced_neighbours_round_trip() {
    let mut rng = Rng(0x5eed_0002);
    let mut worst: f64 = 0.0;
    for i in 0..CASES {
        // Half the cases in the Norway / Svalbard exceptions, half anywhere.
        let (lat, lon) = if i % 2 == 0 {
            if i % 4 == 0 {
                (rng.uniform(56.0, 64.0), rng.uniform(3.0, 12.0))
            } else {
                (rng.uniform(72.0, 84.0), rng.uniform(0.0, 42.0))
            }
        } else {
            (rng.uniform(-80.0, 84.0), rng.uniform(-180.0, 180.0))
        };
        let own = latlon_to_utm(lat, lon).unwrap().zone;
        // A dataset that straddles a boundary stays in one zone: the neighbours must work.
        for dz in [-1i32, 1] {
            let number = ((i32::from(own.number) - 1 + dz).rem_euclid(60) + 1) as u8;
            let zone = UtmZone::new(number, own.hemisphere).unwrap();
            let Ok(u) = latlon_to_utm_in_zone(lat, lon, zone) else { continue };
            // Far outside a zone the projection leaves the easting range utm_to_latlon
            // accepts; within it the round trip must hold.
            if utm_to_latlon(&u).is_ok() {
                worst = worst.max(round_trip_error(lat, lon, &u));
            }
        }
        worst = worst.max(round_trip_error(lat, lon, &latlon_to_utm(lat, lon).unwrap()));
    }
    assert!(worst < MAX_ERROR_M, "worst round trip {worst} m");
}
