//! WGS84 <-> UTM by the Krüger series to sixth order in the third flattening n
//! (Karney 2011, "Transverse Mercator with an accuracy of a few nanometers"). Inside a
//! zone (and well beyond it) the error is far below a millimetre.

use serde::{Deserialize, Serialize};

use crate::error::GeoError;

/// WGS84 semi-major axis in metres.
pub const WGS84_A: f64 = 6_378_137.0;
/// WGS84 flattening.
pub const WGS84_F: f64 = 1.0 / 298.257_223_563;
/// UTM central scale factor.
pub const UTM_K0: f64 = 0.9996;
/// UTM false easting in metres.
pub const FALSE_EASTING: f64 = 500_000.0;
/// UTM false northing of the southern hemisphere in metres.
pub const FALSE_NORTHING_SOUTH: f64 = 10_000_000.0;
/// Southern limit of UTM in degrees.
pub const UTM_MIN_LAT: f64 = -80.0;
/// Northern limit of UTM in degrees.
pub const UTM_MAX_LAT: f64 = 84.0;
/// Accepted easting band (the same as the Python `utm` package the reference code uses).
pub const MIN_EASTING: f64 = 100_000.0;
pub const MAX_EASTING: f64 = 1_000_000.0;
/// Accepted northing band.
pub const MAX_NORTHING: f64 = 10_000_000.0;
/// Latitude band letters from 80 S northwards, 8 degrees each (X spans 12).
const BAND_LETTERS: &[u8; 20] = b"CDEFGHJKLMNPQRSTUVWX";

/// Hemisphere of a UTM coordinate (decides the false northing).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Hemisphere {
    North,
    South,
}

/// A UTM zone: number 1..=60 and hemisphere.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct UtmZone {
    pub number: u8,
    pub hemisphere: Hemisphere,
}

impl UtmZone {
    /// A checked zone.
    pub fn new(number: u8, hemisphere: Hemisphere) -> Result<Self, GeoError> {
        if !(1..=60).contains(&number) {
            return Err(GeoError::BadZone { zone: number });
        }
        Ok(Self { number, hemisphere })
    }

    /// Longitude of the central meridian in degrees.
    pub fn central_meridian_deg(&self) -> f64 {
        f64::from(self.number) * 6.0 - 183.0
    }

    /// The standard zone of a position, with the Norway and Svalbard exceptions.
    pub fn for_latlon(lat: f64, lon: f64) -> Result<Self, GeoError> {
        check_latlon(lat, lon)?;
        let mut number = (((lon + 180.0) / 6.0).floor() as i32 + 1).clamp(1, 60) as u8;
        if (56.0..64.0).contains(&lat) && (3.0..12.0).contains(&lon) {
            number = 32;
        }
        if (72.0..=84.0).contains(&lat) && lon >= 0.0 {
            number = match lon {
                l if l < 9.0 => 31,
                l if l < 21.0 => 33,
                l if l < 33.0 => 35,
                l if l < 42.0 => 37,
                _ => number,
            };
        }
        let hemisphere = if lat >= 0.0 { Hemisphere::North } else { Hemisphere::South };
        Ok(Self { number, hemisphere })
    }
}

/// A geodetic position in degrees (WGS84).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LatLon {
    pub lat: f64,
    pub lon: f64,
}

/// A UTM position in metres within a zone.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Utm {
    pub easting: f64,
    pub northing: f64,
    pub zone: UtmZone,
}

impl Utm {
    /// `[easting, northing]`.
    pub fn en(&self) -> [f64; 2] {
        [self.easting, self.northing]
    }
}

/// The MGRS latitude band letter of a latitude ('C'..='X'), as printed after the zone
/// number ("32U" for Karlsruhe).
pub fn latitude_band(lat: f64) -> Result<char, GeoError> {
    if !lat.is_finite() {
        return Err(GeoError::NotFinite { a: lat, b: 0.0 });
    }
    if !(UTM_MIN_LAT..=UTM_MAX_LAT).contains(&lat) {
        return Err(GeoError::LatitudeOutOfRange { lat });
    }
    let idx = (((lat - UTM_MIN_LAT) / 8.0).floor() as usize).min(BAND_LETTERS.len() - 1);
    Ok(char::from(BAND_LETTERS[idx]))
}

fn check_latlon(lat: f64, lon: f64) -> Result<(), GeoError> {
    if !lat.is_finite() || !lon.is_finite() {
        return Err(GeoError::NotFinite { a: lat, b: lon });
    }
    if !(UTM_MIN_LAT..=UTM_MAX_LAT).contains(&lat) {
        return Err(GeoError::LatitudeOutOfRange { lat });
    }
    if !(-180.0..=180.0).contains(&lon) {
        return Err(GeoError::LongitudeOutOfRange { lon });
    }
    Ok(())
}

/// Series coefficients of one ellipsoid.
struct Series {
    /// Rectifying radius A times k0.
    k0a: f64,
    alpha: [f64; 6],
    beta: [f64; 6],
    e: f64,
}

fn series() -> Series {
    let f = WGS84_F;
    let n = f / (2.0 - f);
    let n2 = n * n;
    let n3 = n2 * n;
    let n4 = n3 * n;
    let n5 = n4 * n;
    let n6 = n5 * n;
    let a_rect = WGS84_A / (1.0 + n) * (1.0 + n2 / 4.0 + n4 / 64.0 + n6 / 256.0);
    let alpha = [
        n / 2.0 - 2.0 * n2 / 3.0 + 5.0 * n3 / 16.0 + 41.0 * n4 / 180.0 - 127.0 * n5 / 288.0 + 7891.0 * n6 / 37800.0,
        13.0 * n2 / 48.0 - 3.0 * n3 / 5.0 + 557.0 * n4 / 1440.0 + 281.0 * n5 / 630.0 - 1_983_433.0 * n6 / 1_935_360.0,
        61.0 * n3 / 240.0 - 103.0 * n4 / 140.0 + 15061.0 * n5 / 26880.0 + 167_603.0 * n6 / 181_440.0,
        49561.0 * n4 / 161_280.0 - 179.0 * n5 / 168.0 + 6_601_661.0 * n6 / 7_257_600.0,
        34729.0 * n5 / 80640.0 - 3_418_889.0 * n6 / 1_995_840.0,
        212_378_941.0 * n6 / 319_334_400.0,
    ];
    let beta = [
        n / 2.0 - 2.0 * n2 / 3.0 + 37.0 * n3 / 96.0 - n4 / 360.0 - 81.0 * n5 / 512.0 + 96199.0 * n6 / 604_800.0,
        n2 / 48.0 + n3 / 15.0 - 437.0 * n4 / 1440.0 + 46.0 * n5 / 105.0 - 1_118_711.0 * n6 / 3_870_720.0,
        17.0 * n3 / 480.0 - 37.0 * n4 / 840.0 - 209.0 * n5 / 4480.0 + 5569.0 * n6 / 90720.0,
        4397.0 * n4 / 161_280.0 - 11.0 * n5 / 504.0 - 830_251.0 * n6 / 7_257_600.0,
        4583.0 * n5 / 161_280.0 - 108_847.0 * n6 / 3_991_680.0,
        20_648_693.0 * n6 / 638_668_800.0,
    ];
    Series { k0a: UTM_K0 * a_rect, alpha, beta, e: (f * (2.0 - f)).sqrt() }
}

/// WGS84 (degrees) -> UTM in the position's standard zone.
pub fn latlon_to_utm(lat: f64, lon: f64) -> Result<Utm, GeoError> {
    let zone = UtmZone::for_latlon(lat, lon)?;
    latlon_to_utm_in_zone(lat, lon, zone)
}

/// WGS84 (degrees) -> UTM in a forced zone (a dataset that straddles a zone boundary
/// stays in one zone, as the reference's `utm.from_latlon(..., force_zone_number)`).
pub fn latlon_to_utm_in_zone(lat: f64, lon: f64, zone: UtmZone) -> Result<Utm, GeoError> {
    check_latlon(lat, lon)?;
    let zone = UtmZone::new(zone.number, zone.hemisphere)?;
    let s = series();
    let phi = lat.to_radians();
    let mut dlam = (lon - zone.central_meridian_deg()).to_radians();
    // Wrap the longitude difference into [-pi, pi].
    if dlam > std::f64::consts::PI {
        dlam -= 2.0 * std::f64::consts::PI;
    } else if dlam < -std::f64::consts::PI {
        dlam += 2.0 * std::f64::consts::PI;
    }
    let sin_phi = phi.sin();
    let t = (sin_phi.atanh() - s.e * (s.e * sin_phi).atanh()).sinh();
    let xi_p = t.atan2(dlam.cos());
    let eta_p = (dlam.sin() / (1.0 + t * t).sqrt()).atanh();
    let mut xi = xi_p;
    let mut eta = eta_p;
    for (j, a) in s.alpha.iter().enumerate() {
        let k = 2.0 * (j as f64 + 1.0);
        xi += a * (k * xi_p).sin() * (k * eta_p).cosh();
        eta += a * (k * xi_p).cos() * (k * eta_p).sinh();
    }
    let false_northing = match zone.hemisphere {
        Hemisphere::North => 0.0,
        Hemisphere::South => FALSE_NORTHING_SOUTH,
    };
    Ok(Utm { easting: FALSE_EASTING + s.k0a * eta, northing: false_northing + s.k0a * xi, zone })
}

/// UTM -> WGS84 (degrees).
pub fn utm_to_latlon(utm: &Utm) -> Result<LatLon, GeoError> {
    if !utm.easting.is_finite() || !utm.northing.is_finite() {
        return Err(GeoError::NotFinite { a: utm.easting, b: utm.northing });
    }
    if !(MIN_EASTING..MAX_EASTING).contains(&utm.easting) {
        return Err(GeoError::EastingOutOfRange { easting: utm.easting });
    }
    if !(0.0..=MAX_NORTHING).contains(&utm.northing) {
        return Err(GeoError::NorthingOutOfRange { northing: utm.northing });
    }
    let zone = UtmZone::new(utm.zone.number, utm.zone.hemisphere)?;
    let s = series();
    let false_northing = match zone.hemisphere {
        Hemisphere::North => 0.0,
        Hemisphere::South => FALSE_NORTHING_SOUTH,
    };
    let xi = (utm.northing - false_northing) / s.k0a;
    let eta = (utm.easting - FALSE_EASTING) / s.k0a;
    let mut xi_p = xi;
    let mut eta_p = eta;
    for (j, b) in s.beta.iter().enumerate() {
        let k = 2.0 * (j as f64 + 1.0);
        xi_p -= b * (k * xi).sin() * (k * eta).cosh();
        eta_p -= b * (k * xi).cos() * (k * eta).sinh();
    }
    let sinh_eta = eta_p.sinh();
    let tau_p = xi_p.sin() / (sinh_eta * sinh_eta + xi_p.cos() * xi_p.cos()).sqrt();
    let dlam = sinh_eta.atan2(xi_p.cos());
    let tau = tau_from_conformal(tau_p, s.e);
    Ok(LatLon { lat: tau.atan().to_degrees(), lon: zone.central_meridian_deg() + dlam.to_degrees() })
}

/// Newton's method for tau = tan(phi) from tau' = tan(conformal latitude) (Karney eq. 19-21).
fn tau_from_conformal(tau_p: f64, e: f64) -> f64 {
    const MAX_ITER: usize = 10;
    const TOL: f64 = 1e-14;
    let e2 = e * e;
    let mut tau = tau_p;
    for _ in 0..MAX_ITER {
        let sq = (1.0 + tau * tau).sqrt();
        let sigma = (e * (e * tau / sq).atanh()).sinh();
        let tau_i = tau * (1.0 + sigma * sigma).sqrt() - sigma * sq;
        let dtau = (tau_p - tau_i) / (1.0 + tau_i * tau_i).sqrt() * (1.0 + (1.0 - e2) * tau * tau) / ((1.0 - e2) * sq);
        tau += dtau;
        if dtau.abs() < TOL * tau.abs().max(1.0) {
            break;
        }
    }
    tau
}

#[cfg(test)]
mod tests;
