//! Procedural solid textures: colour is a function of the 3D surface point, so the
//! rendered frames and the ground-truth mesh colours agree without any UV mapping.

use nalgebra::{Point3, Vector3};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Pattern {
    /// Painted surface: base colour with faint low-frequency noise.
    Plain,
    /// Wood grain: bands along one horizontal axis, distorted by noise.
    Wood,
    /// Fabric: fine weave plus mottling.
    Fabric,
    /// Tiles: a square grid of `scale` metres with grout lines.
    Tile,
    /// Glazed ceramic / enamel: bright, nearly uniform, sparse specks.
    Ceramic,
    /// A painting: smooth blobs mixing the base and alt colours and a third hue.
    Art,
    /// Brushed metal: fine streaks.
    Metal,
}

#[derive(Clone, Copy, Debug)]
pub struct Material {
    pub pattern: Pattern,
    pub base: [f32; 3],
    pub alt: [f32; 3],
    /// Characteristic size of the pattern in metres.
    pub scale: f32,
    pub seed: u32,
}

#[inline]
fn hash3(x: i64, y: i64, z: i64, seed: u32) -> f32 {
    let mut h = (x as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
        ^ (z as u64).wrapping_mul(0x1656_67B1_9E37_79F9)
        ^ (seed as u64).wrapping_mul(0xD6E8_FEB8_6659_FD93);
    h ^= h >> 32;
    h = h.wrapping_mul(0xD6E8_FEB8_6659_FD93);
    h ^= h >> 29;
    (h >> 40) as f32 / (1u64 << 24) as f32
}

/// Smooth value noise in [0, 1] with unit lattice spacing.
pub fn value_noise(p: Vector3<f64>, seed: u32) -> f32 {
    let (fx, fy, fz) = (p.x.floor(), p.y.floor(), p.z.floor());
    let (ix, iy, iz) = (fx as i64, fy as i64, fz as i64);
    let s = |t: f64| (t * t * (3.0 - 2.0 * t)) as f32;
    let (tx, ty, tz) = (s(p.x - fx), s(p.y - fy), s(p.z - fz));
    let lerp = |a: f32, b: f32, t: f32| a + (b - a) * t;
    let mut c = [0f32; 8];
    for (k, v) in c.iter_mut().enumerate() {
        *v = hash3(ix + (k & 1) as i64, iy + ((k >> 1) & 1) as i64, iz + ((k >> 2) & 1) as i64, seed);
    }
    let x00 = lerp(c[0], c[1], tx);
    let x10 = lerp(c[2], c[3], tx);
    let x01 = lerp(c[4], c[5], tx);
    let x11 = lerp(c[6], c[7], tx);
    lerp(lerp(x00, x10, ty), lerp(x01, x11, ty), tz)
}

/// Two octaves of value noise, in [0, 1].
fn fbm(p: Vector3<f64>, seed: u32) -> f32 {
    (value_noise(p, seed) * 2.0 + value_noise(p * 2.03, seed ^ 0x5bd1_e995)) / 3.0
}

fn mix(a: [f32; 3], b: [f32; 3], t: f32) -> [f32; 3] {
    [a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t, a[2] + (b[2] - a[2]) * t]
}

fn scale(a: [f32; 3], k: f32) -> [f32; 3] {
    [a[0] * k, a[1] * k, a[2] * k]
}

impl Material {
    /// Reflectance (linear, 0..1 per channel) at surface point `p` with normal `n`.
    pub fn albedo(&self, p: &Point3<f64>, n: &Vector3<f64>) -> [f32; 3] {
        let q = p.coords / self.scale.max(1e-3) as f64;
        let seed = self.seed;
        let c = match self.pattern {
            Pattern::Plain => scale(self.base, 0.94 + 0.12 * fbm(q, seed)),
            Pattern::Wood => {
                // Grain runs along x or y depending on the seed; noise bends the bands.
                let along = if seed & 1 == 0 { q.y } else { q.x };
                let warp = 3.0 * fbm(q * 0.5, seed) as f64;
                let band = ((along * 2.0 + warp) * std::f64::consts::PI).sin() * 0.5 + 0.5;
                let grain = 0.9 + 0.2 * value_noise(q * 8.0, seed ^ 7);
                let b = band as f32;
                scale(mix(self.base, self.alt, b * b * b), grain)
            }
            Pattern::Fabric => {
                let weave = ((q.x * 40.0).sin() * (q.y * 40.0).sin() * (q.z * 40.0).cos()) as f32;
                let mottle = fbm(q * 0.7, seed);
                scale(mix(self.base, self.alt, 0.35 * mottle), 0.9 + 0.06 * weave + 0.08 * mottle)
            }
            Pattern::Tile => {
                // The two coordinates across the face, whatever its orientation.
                let (a, b) = if n.z.abs() > 0.7 {
                    (q.x, q.y)
                } else if n.x.abs() > 0.7 {
                    (q.y, q.z)
                } else {
                    (q.x, q.z)
                };
                let grout = |t: f64| (t - t.round()).abs() < 0.04;
                if grout(a) || grout(b) {
                    self.alt
                } else {
                    let cell = hash3(a.floor() as i64, b.floor() as i64, 0, seed);
                    scale(self.base, 0.92 + 0.1 * cell)
                }
            }
            Pattern::Ceramic => {
                let speck = value_noise(q * 30.0, seed);
                scale(self.base, if speck > 0.92 { 0.85 } else { 0.97 + 0.03 * speck })
            }
            Pattern::Art => {
                let t1 = fbm(q * 1.5, seed);
                let t2 = fbm(q * 1.5, seed ^ 0x2545_f491);
                let third = [self.alt[1], self.base[2], self.alt[0]];
                mix(mix(self.base, self.alt, t1), third, (t2 - 0.3).clamp(0.0, 1.0))
            }
            Pattern::Metal => {
                let streak = value_noise(Vector3::new(q.x * 60.0, q.y * 2.0, q.z * 60.0), seed);
                scale(self.base, 0.88 + 0.16 * streak)
            }
        };
        [c[0].clamp(0.0, 1.0), c[1].clamp(0.0, 1.0), c[2].clamp(0.0, 1.0)]
    }
}

/// Simple diffuse lighting from a point light with an ambient term.
#[derive(Clone, Copy, Debug)]
pub struct Light {
    pub position: Point3<f64>,
    pub ambient: f32,
    pub intensity: f32,
}

impl Light {
    /// Brightness factor at `p` with normal `n` (already facing the viewer or outward).
    pub fn shade(&self, p: &Point3<f64>, n: &Vector3<f64>) -> f32 {
        let to_light = self.position - p;
        let dist = to_light.norm().max(1e-6);
        let lambert = (n.dot(&to_light) / dist).max(0.0) as f32;
        let falloff = 1.0 / (1.0 + 0.08 * (dist * dist) as f32);
        self.ambient + self.intensity * lambert * falloff
    }
}

/// sRGB-ish 8-bit colour of a shaded albedo.
pub fn to_rgb8(albedo: [f32; 3], brightness: f32) -> [u8; 3] {
    // Gamma through a table: powf per channel and pixel dominated rendering time.
    const STEPS: usize = 4096;
    static GAMMA: std::sync::OnceLock<Vec<u8>> = std::sync::OnceLock::new();
    let table = GAMMA
        .get_or_init(|| (0..=STEPS).map(|i| ((i as f32 / STEPS as f32).powf(1.0 / 2.2) * 255.0 + 0.5) as u8).collect());
    let f = |c: f32| table[((c * brightness).clamp(0.0, 1.0) * STEPS as f32 + 0.5) as usize];
    [f(albedo[0]), f(albedo[1]), f(albedo[2])]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_is_deterministic_and_bounded() {
        for i in 0..200 {
            let p = Vector3::new(i as f64 * 0.37, -(i as f64) * 0.11, 1.7);
            let a = value_noise(p, 3);
            assert_eq!(a, value_noise(p, 3));
            assert!((0.0..=1.0).contains(&a));
        }
        assert_ne!(value_noise(Vector3::new(0.5, 0.5, 0.5), 1), value_noise(Vector3::new(0.5, 0.5, 0.5), 2));
    }

    #[test]
    fn tile_grout_uses_alt_colour() {
        let m = Material { pattern: Pattern::Tile, base: [0.8, 0.8, 0.8], alt: [0.1, 0.1, 0.1], scale: 0.3, seed: 1 };
        let up = Vector3::z();
        assert_eq!(m.albedo(&Point3::new(0.3, 0.15, 0.0), &up), [0.1, 0.1, 0.1]);
        assert!(m.albedo(&Point3::new(0.45, 0.45, 0.0), &up)[0] > 0.7);
    }
}
