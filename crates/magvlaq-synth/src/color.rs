//! Linear RGB colours in [0, 1] and the palettes of the world.

/// An RGB colour, components in [0, 1].
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Rgb(pub [f32; 3]);

impl Rgb {
    pub const fn new(r: f32, g: f32, b: f32) -> Self {
        Self([r, g, b])
    }
    /// From 8-bit components.
    pub fn from_u8(r: u8, g: u8, b: u8) -> Self {
        Self([f32::from(r) / 255.0, f32::from(g) / 255.0, f32::from(b) / 255.0])
    }
    pub fn scale(self, s: f32) -> Self {
        Self([self.0[0] * s, self.0[1] * s, self.0[2] * s])
    }
    pub fn mix(self, o: Rgb, t: f32) -> Self {
        let a = self.0;
        let b = o.0;
        Self([a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t, a[2] + (b[2] - a[2]) * t])
    }
    /// Per-channel offsets.
    pub fn offset(self, d: [f32; 3]) -> Self {
        Self([self.0[0] + d[0], self.0[1] + d[1], self.0[2] + d[2]])
    }
    /// Clamped 8-bit output.
    pub fn to_u8(self) -> [u8; 3] {
        self.0.map(|c| (c.clamp(0.0, 1.0) * 255.0 + 0.5) as u8)
    }
}

/// Ground and road colours.
pub mod ground {
    use super::Rgb;
    pub const ASPHALT: Rgb = Rgb::new(0.30, 0.30, 0.32);
    pub const MARKING: Rgb = Rgb::new(0.92, 0.92, 0.88);
    pub const SIDEWALK: Rgb = Rgb::new(0.62, 0.60, 0.57);
    pub const CURB: Rgb = Rgb::new(0.75, 0.74, 0.72);
    pub const GRASS: Rgb = Rgb::new(0.30, 0.47, 0.20);
    pub const GRAVEL: Rgb = Rgb::new(0.55, 0.52, 0.46);
    pub const PAVING: Rgb = Rgb::new(0.50, 0.47, 0.44);
}

/// Building styles: facade and roof colours that go together.
pub struct Style {
    pub facades: &'static [[u8; 3]],
    pub roofs: &'static [[u8; 3]],
    /// Typical storey count range of the style.
    pub storeys: (u32, u32),
}

/// The styles a block draws from (index = style id).
pub const STYLES: &[Style] = &[
    // old town: cream / ochre plaster, terracotta roofs
    Style {
        facades: &[[226, 210, 170], [214, 190, 150], [235, 222, 196], [200, 170, 130]],
        roofs: &[[158, 72, 52], [172, 86, 60], [140, 64, 48]],
        storeys: (2, 5),
    },
    // brick: red brick, dark slate roofs
    Style {
        facades: &[[150, 70, 55], [170, 88, 66], [130, 62, 50]],
        roofs: &[[70, 70, 76], [84, 82, 88], [60, 60, 64]],
        storeys: (3, 6),
    },
    // modern: grey / white concrete, light gravel flat roofs
    Style {
        facades: &[[196, 198, 200], [170, 174, 180], [222, 222, 218], [140, 150, 160]],
        roofs: &[[176, 174, 168], [150, 150, 148], [196, 192, 184]],
        storeys: (4, 12),
    },
    // pastel residential: light blue / green / pink, brown roofs
    Style {
        facades: &[[180, 200, 210], [190, 210, 180], [220, 190, 190], [230, 230, 200]],
        roofs: &[[110, 80, 60], [124, 92, 70], [96, 72, 58]],
        storeys: (2, 4),
    },
];

/// Car paints.
pub const CAR_PAINTS: &[[u8; 3]] =
    &[[235, 235, 235], [30, 30, 32], [160, 162, 166], [150, 30, 30], [40, 60, 130], [90, 92, 96], [200, 190, 170]];

/// Road-map palette (flat, Google-like).
pub mod roadmap {
    pub const BACKGROUND: [u8; 3] = [232, 229, 222];
    pub const ROAD: [u8; 3] = [255, 255, 255];
    pub const MAJOR_ROAD: [u8; 3] = [253, 226, 147];
    pub const ROAD_CASING: [u8; 3] = [190, 190, 196];
    pub const BUILDING: [u8; 3] = [212, 205, 194];
    pub const BUILDING_OUTLINE: [u8; 3] = [160, 150, 138];
    pub const PARK: [u8; 3] = [190, 226, 176];
    pub const SIDEWALK: [u8; 3] = [242, 240, 236];
}
