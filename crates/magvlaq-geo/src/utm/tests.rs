use super::*;

/// (name, lat, lon, zone, band, easting, northing): reference values computed with
/// PROJ 9 (pyproj 3.7.2, `+proj=utm +ellps=WGS84`), the field's reference implementation.
/// The Python `utm` package the AGPlace/MAG-VLAQ loaders use agrees with these to ~1 mm.
const REFERENCE: &[(&str, f64, f64, u8, char, f64, f64)] = &[
    ("karlsruhe_kit", 49.0094, 8.4124, 32, 'U', 457029.645160, 5428667.056412),
    ("kitti360_0000", 48.98523696217, 8.3933799002, 32, 'U', 455617.276342, 5425991.929938),
    ("singapore_onenorth", 1.2882100868743724, 103.78475189208984, 48, 'N', 364797.065074, 142418.399752),
    ("singapore_queenstown", 1.2782562240223188, 103.76741409301758, 48, 'N', 362867.313544, 141318.863828),
    ("boston_seaport", 42.336849169438615, -71.05785369873047, 19, 'T', 330471.780296, 4689228.145595),
    ("sydney", -33.8688, 151.2093, 56, 'H', 334368.633648, 6250948.345385),
    ("bergen_32V", 60.39, 5.32, 32, 'V', 297230.220210, 6700510.175254),
    ("svalbard_33X", 78.22, 15.65, 33, 'X', 514813.527264, 8683004.153277),
    ("quito_south", -0.1807, -78.4678, 17, 'M', 781861.457456, 9980007.566888),
    ("zone_edge", 48.5, 11.999, 32, 'U', 721529.437742, 5376219.664553),
];

/// The bound is 1 cm; the series is far better, so we hold it to 1 mm.
const TOL_M: f64 = 1e-3;

#[test]
fn forward_matches_proj_below_a_millimetre() {
    for &(name, lat, lon, zone, band, e, n) in REFERENCE {
        let u = latlon_to_utm(lat, lon).unwrap();
        assert_eq!(u.zone.number, zone, "{name}: zone");
        assert_eq!(latitude_band(lat).unwrap(), band, "{name}: band");
        let hemi = if lat >= 0.0 { Hemisphere::North } else { Hemisphere::South };
        assert_eq!(u.zone.hemisphere, hemi, "{name}: hemisphere");
        assert!((u.easting - e).abs() < TOL_M, "{name}: easting {} vs {e}", u.easting);
        assert!((u.northing - n).abs() < TOL_M, "{name}: northing {} vs {n}", u.northing);
    }
}

#[test]
fn inverse_matches_proj() {
    // 1e-8 degrees is about 1.1 mm on the ground.
    for &(name, lat, lon, zone, _, e, n) in REFERENCE {
        let hemisphere = if lat >= 0.0 { Hemisphere::North } else { Hemisphere::South };
        let zone = UtmZone::new(zone, hemisphere).unwrap();
        let ll = utm_to_latlon(&Utm { easting: e, northing: n, zone }).unwrap();
        assert!((ll.lat - lat).abs() < 1e-8, "{name}: lat {} vs {lat}", ll.lat);
        assert!((ll.lon - lon).abs() < 1e-8, "{name}: lon {} vs {lon}", ll.lon);
    }
}

#[test]
fn round_trip_on_a_grid_is_sub_millimetre() {
    let mut worst: f64 = 0.0;
    let mut lat = -79.5;
    while lat < 84.0 {
        let mut lon = -179.7;
        while lon < 180.0 {
            let u = latlon_to_utm(lat, lon).unwrap();
            let ll = utm_to_latlon(&u).unwrap();
            let back = latlon_to_utm_in_zone(ll.lat, ll.lon, u.zone).unwrap();
            worst = worst.max((back.easting - u.easting).hypot(back.northing - u.northing));
            lon += 7.3;
        }
        lat += 3.7;
    }
    assert!(worst < 1e-6, "worst round-trip error {worst} m");
}

#[test]
fn forced_zone_keeps_a_dataset_in_one_zone() {
    // 12.5 E belongs to zone 33, but forced into 32 it must still round-trip.
    let z32 = UtmZone::new(32, Hemisphere::North).unwrap();
    let u = latlon_to_utm_in_zone(48.5, 12.5, z32).unwrap();
    assert!(u.easting > 750_000.0);
    let ll = utm_to_latlon(&u).unwrap();
    assert!((ll.lat - 48.5).abs() < 1e-9 && (ll.lon - 12.5).abs() < 1e-9);
    assert_eq!(latlon_to_utm(48.5, 12.5).unwrap().zone.number, 33);
}

#[test]
fn central_meridian_maps_to_false_easting() {
    let u = latlon_to_utm(0.0, 9.0).unwrap();
    assert!((u.easting - FALSE_EASTING).abs() < 1e-9);
    assert!(u.northing.abs() < 1e-9);
}

#[test]
fn invalid_inputs_are_errors() {
    assert!(matches!(latlon_to_utm(85.0, 0.0), Err(GeoError::LatitudeOutOfRange { .. })));
    assert!(matches!(latlon_to_utm(-81.0, 0.0), Err(GeoError::LatitudeOutOfRange { .. })));
    assert!(matches!(latlon_to_utm(10.0, 181.0), Err(GeoError::LongitudeOutOfRange { .. })));
    assert!(matches!(latlon_to_utm(f64::NAN, 0.0), Err(GeoError::NotFinite { .. })));
    assert!(matches!(UtmZone::new(0, Hemisphere::North), Err(GeoError::BadZone { zone: 0 })));
    assert!(matches!(UtmZone::new(61, Hemisphere::North), Err(GeoError::BadZone { zone: 61 })));
    let z = UtmZone::new(32, Hemisphere::North).unwrap();
    let bad_e = Utm { easting: 50_000.0, northing: 1.0, zone: z };
    assert!(matches!(utm_to_latlon(&bad_e), Err(GeoError::EastingOutOfRange { .. })));
    let bad_n = Utm { easting: 500_000.0, northing: -5.0, zone: z };
    assert!(matches!(utm_to_latlon(&bad_n), Err(GeoError::NorthingOutOfRange { .. })));
}

#[test]
fn zone_exceptions() {
    assert_eq!(UtmZone::for_latlon(60.0, 4.0).unwrap().number, 32); // Norway
    assert_eq!(UtmZone::for_latlon(60.0, 2.0).unwrap().number, 31);
    assert_eq!(UtmZone::for_latlon(75.0, 8.0).unwrap().number, 31); // Svalbard
    assert_eq!(UtmZone::for_latlon(75.0, 10.0).unwrap().number, 33);
    assert_eq!(UtmZone::for_latlon(75.0, 40.0).unwrap().number, 37);
    assert_eq!(UtmZone::for_latlon(0.0, 180.0).unwrap().number, 60);
    assert_eq!(UtmZone::for_latlon(0.0, -180.0).unwrap().number, 1);
}
