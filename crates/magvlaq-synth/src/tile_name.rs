//! Aerial tile file names: `<index>@<east>@<north>@<lat>@<lon>.png`.

/// Digits of the running index.
pub const INDEX_DIGITS: usize = 7;

/// A parsed tile name.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TileName {
    pub index: usize,
    pub east: f64,
    pub north: f64,
    pub lat: f64,
    pub lon: f64,
}

impl TileName {
    /// The file name (with `.png`).
    pub fn file_name(&self) -> String {
        format!(
            "{:0width$}@{:.3}@{:.3}@{:.10}@{:.10}.png",
            self.index,
            self.east,
            self.north,
            self.lat,
            self.lon,
            width = INDEX_DIGITS
        )
    }

    /// Parses a file name the way the loaders do (split on '@').
    pub fn parse(name: &str) -> Option<Self> {
        let stem = name.strip_suffix(".png").unwrap_or(name);
        let parts: Vec<&str> = stem.split('@').collect();
        if parts.len() < 5 {
            return None;
        }
        Some(Self {
            index: parts[0].parse().ok()?,
            east: parts[1].parse().ok()?,
            north: parts[2].parse().ok()?,
            lat: parts[3].parse().ok()?,
            lon: parts[4].parse().ok()?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip() {
        let t = TileName { index: 12, east: 455_001.234, north: 5_425_000.5, lat: 48.9876543211, lon: 8.3876543219 };
        let name = t.file_name();
        assert!(name.starts_with("0000012@455001.234@5425000.500@48.98765432"));
        let p = TileName::parse(&name).expect("parses");
        assert_eq!(p.index, 12);
        assert!((p.east - t.east).abs() < 1e-6 && (p.lat - t.lat).abs() < 1e-9);
    }
}
