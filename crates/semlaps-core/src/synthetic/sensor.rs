//! Depth-sensor models applied to exact rendered depth.
//!
//! - `Exact`: the true depth, rounded to millimetres.
//! - `Kinect`: structured-light sensor like ScanNet's. Axial Gaussian noise
//!   sigma(z) = 1.2 mm + 1.9 mm/m^2 (z - 0.4 m)^2 (Nguyen et al. 2012), disparity
//!   quantised to 1/8 pixel (focal 580 px, baseline 7.5 cm), pixels dropped at
//!   grazing incidence (from 70 degrees, all gone at 85), range 0.4 to 6 m.
//! - `RealSenseD455`: active stereo. sigma(z) = 2.5 mm/m^2 z^2 (the D455 RMS error
//!   model z^2 * 0.08 px / (337 px * 95 mm)), flying pixels mixed from foreground and
//!   background at depth edges, random holes, grazing dropout from 75 degrees, range 0.4 to 8 m.
//!
//! Noise is a pure function of (seed, frame, pixel), so it is reproducible and
//! parallel over rows.

use rand::{RngExt, SeedableRng};
use rand_distr::{Distribution, StandardNormal};
use rand_pcg::Pcg64Mcg;
use rayon::prelude::*;

use crate::{Error, Result};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DepthSensor {
    Exact,
    Kinect,
    RealSenseD455,
}

/// Kinect disparity model: focal length (px) times baseline (m).
const KINECT_FOCAL_BASELINE: f64 = 580.0 * 0.075;
const KINECT_SUBPIXEL: f64 = 1.0 / 8.0;
/// Depth jump (m) between neighbours that counts as an edge for flying pixels.
const EDGE_JUMP: f32 = 0.08;

impl DepthSensor {
    pub fn parse(name: &str) -> Result<DepthSensor> {
        match name {
            "exact" => Ok(DepthSensor::Exact),
            "kinect" => Ok(DepthSensor::Kinect),
            "d455" | "realsense" => Ok(DepthSensor::RealSenseD455),
            _ => Err(Error::invalid(format!("unknown depth sensor '{name}', expected one of: exact, kinect, d455"))),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            DepthSensor::Exact => "exact",
            DepthSensor::Kinect => "kinect",
            DepthSensor::RealSenseD455 => "d455",
        }
    }

    /// Valid depth range in metres.
    pub fn range(self) -> (f32, f32) {
        match self {
            DepthSensor::Exact => (1e-3, 65.0),
            DepthSensor::Kinect => (0.4, 6.0),
            DepthSensor::RealSenseD455 => (0.4, 8.0),
        }
    }

    /// Standard deviation (m) of the axial Gaussian noise at depth `z`.
    pub fn sigma(self, z: f64) -> f64 {
        match self {
            DepthSensor::Exact => 0.0,
            DepthSensor::Kinect => 0.0012 + 0.0019 * (z - 0.4).powi(2),
            DepthSensor::RealSenseD455 => 0.0025 * z * z,
        }
    }

    /// Incidence angles (degrees) where grazing dropout starts and where it is total.
    fn grazing(self) -> Option<(f64, f64)> {
        match self {
            DepthSensor::Exact => None,
            DepthSensor::Kinect => Some((70.0, 85.0)),
            DepthSensor::RealSenseD455 => Some((75.0, 85.0)),
        }
    }
}

fn stream_seed(seed: u64, frame: u64, stream: u64) -> u64 {
    let mut h = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ frame.wrapping_mul(0xC2B2_AE3D_27D4_EB4F) ^ stream;
    h ^= h >> 31;
    h = h.wrapping_mul(0xBF58_476D_1CE4_E5B9);
    h ^ (h >> 29)
}

/// Applies `sensor` to exact depth (metres, 0 = no hit) with per-pixel incidence
/// cosines, returning depth in millimetres (0 = invalid), as a depth camera writes it.
pub fn apply(
    sensor: DepthSensor,
    depth: &[f32],
    incidence: &[f32],
    width: usize,
    seed: u64,
    frame: u64,
) -> Result<Vec<u16>> {
    if width == 0 || depth.len() % width != 0 || incidence.len() != depth.len() {
        return Err(Error::invalid(format!(
            "depth ({} values) and incidence ({} values) must be images of width {width}",
            depth.len(),
            incidence.len()
        )));
    }
    let height = depth.len() / width;
    let (zmin, zmax) = sensor.range();

    // Flying pixels first (they need the clean neighbourhood), then per-pixel noise.
    let mut z: Vec<f32> = depth.to_vec();
    if sensor == DepthSensor::RealSenseD455 {
        z.par_chunks_mut(width).enumerate().for_each(|(y, row)| {
            let mut rng = Pcg64Mcg::seed_from_u64(stream_seed(seed, frame, 1 << 40 | y as u64));
            for (x, out) in row.iter_mut().enumerate() {
                let (mut lo, mut hi) = (f32::MAX, 0.0f32);
                for yy in y.saturating_sub(1)..(y + 2).min(height) {
                    for xx in x.saturating_sub(1)..(x + 2).min(width) {
                        let d = depth[yy * width + xx];
                        if d > 0.0 {
                            lo = lo.min(d);
                            hi = hi.max(d);
                        }
                    }
                }
                let here = depth[y * width + x];
                if here > 0.0 && hi - lo > EDGE_JUMP && rng.random_bool(0.5) {
                    let t: f32 = rng.random_range(0.1..0.9);
                    *out = lo + t * (hi - lo);
                }
            }
        });
    }

    let mut mm = vec![0u16; depth.len()];
    mm.par_chunks_mut(width).enumerate().for_each(|(y, row)| {
        let mut rng = Pcg64Mcg::seed_from_u64(stream_seed(seed, frame, y as u64));
        for (x, out) in row.iter_mut().enumerate() {
            let i = y * width + x;
            let d = z[i] as f64;
            // Draw every random number for every pixel so streams do not shift with content.
            let g: f64 = StandardNormal.sample(&mut rng);
            let u: f64 = rng.random();
            if d <= 0.0 || !d.is_finite() {
                continue;
            }
            if let Some((start, end)) = sensor.grazing() {
                let angle = (incidence[i] as f64).clamp(0.0, 1.0).acos().to_degrees();
                if u < ((angle - start) / (end - start)).clamp(0.0, 1.0) {
                    continue;
                }
            }
            let mut noisy = d + sensor.sigma(d) * g;
            if sensor == DepthSensor::Kinect && noisy > 0.0 {
                let disparity = KINECT_FOCAL_BASELINE / noisy;
                noisy = KINECT_FOCAL_BASELINE / ((disparity / KINECT_SUBPIXEL).round().max(1.0) * KINECT_SUBPIXEL);
            }
            if noisy < zmin as f64 || noisy > zmax as f64 {
                continue;
            }
            *out = (noisy * 1000.0).round().min(65535.0) as u16;
        }
    });

    if sensor == DepthSensor::RealSenseD455 {
        punch_holes(&mut mm, width, height, seed, frame);
    }
    Ok(mm)
}

/// Random round holes, about one per 20 000 pixels, 2 to 12 px in radius at 640 px width.
fn punch_holes(mm: &mut [u16], width: usize, height: usize, seed: u64, frame: u64) {
    let mut rng = Pcg64Mcg::seed_from_u64(stream_seed(seed, frame, u64::MAX));
    let scale = width as f64 / 640.0;
    let count = (width * height) / 20_000;
    for _ in 0..count {
        let cx = rng.random_range(0.0..width as f64);
        let cy = rng.random_range(0.0..height as f64);
        let r = rng.random_range(2.0..12.0) * scale;
        let (x0, x1) = ((cx - r).floor().max(0.0) as usize, ((cx + r).ceil() as usize).min(width - 1));
        let (y0, y1) = ((cy - r).floor().max(0.0) as usize, ((cy + r).ceil() as usize).min(height - 1));
        for y in y0..=y1 {
            for x in x0..=x1 {
                let (dx, dy) = (x as f64 - cx, y as f64 - cy);
                if dx * dx + dy * dy <= r * r {
                    mm[y * width + x] = 0;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stats(v: &[f64]) -> (f64, f64) {
        let n = v.len() as f64;
        let mean = v.iter().sum::<f64>() / n;
        (mean, (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt())
    }

    #[test]
    fn kinect_noise_matches_its_model() {
        let (w, h) = (400, 250);
        for z in [1.0f32, 2.5] {
            let depth = vec![z; w * h];
            let inc = vec![1.0f32; w * h];
            let mm = apply(DepthSensor::Kinect, &depth, &inc, w, 7, 0).unwrap();
            let v: Vec<f64> = mm.iter().map(|&m| m as f64 / 1000.0).collect();
            let (mean, std) = stats(&v);
            let zd = z as f64;
            let step = zd * zd / KINECT_FOCAL_BASELINE * KINECT_SUBPIXEL;
            let expected = (DepthSensor::Kinect.sigma(zd).powi(2) + step * step / 12.0 + 1e-6 / 12.0).sqrt();
            assert!((mean - zd).abs() < 1e-3, "bias at {z}: {mean}");
            assert!((std / expected - 1.0).abs() < 0.05, "std at {z}: {std} vs {expected}");
        }
    }

    #[test]
    fn exact_rounds_to_millimetres_and_is_seed_independent() {
        let depth = vec![1.23449f32, 0.0, 2.0];
        let inc = vec![0.01f32; 3];
        let a = apply(DepthSensor::Exact, &depth, &inc, 3, 1, 0).unwrap();
        assert_eq!(a, vec![1234, 0, 2000]);
        assert_eq!(a, apply(DepthSensor::Exact, &depth, &inc, 3, 2, 5).unwrap());
    }

    #[test]
    fn grazing_pixels_drop_out() {
        let (w, h) = (200, 200);
        let depth = vec![2.0f32; w * h];
        let cos80 = 80f32.to_radians().cos();
        let mm = apply(DepthSensor::Kinect, &depth, &vec![cos80; w * h], w, 1, 0).unwrap();
        let missing = mm.iter().filter(|&&m| m == 0).count() as f64 / (w * h) as f64;
        assert!((missing - 10.0 / 15.0).abs() < 0.02, "{missing}");
    }

    #[test]
    fn d455_makes_flying_pixels_only_at_edges() {
        let (w, h) = (100, 100);
        let depth: Vec<f32> = (0..w * h).map(|i| if i % w < 50 { 1.0 } else { 3.0 }).collect();
        let mm = apply(DepthSensor::RealSenseD455, &depth, &vec![1.0; w * h], w, 3, 0).unwrap();
        let mut flying_edge = 0;
        for y in 0..h {
            for x in 0..w {
                let d = mm[y * w + x] as f64 / 1000.0;
                let between = d > 1.3 && d < 2.5;
                if between {
                    assert!((48..=51).contains(&x), "flying pixel away from the edge at x={x}");
                    flying_edge += 1;
                }
            }
        }
        assert!(flying_edge > 40, "{flying_edge}");
    }

    #[test]
    fn bad_sizes_are_refused() {
        assert!(apply(DepthSensor::Kinect, &[1.0; 10], &[1.0; 9], 5, 0, 0).is_err());
        assert!(apply(DepthSensor::Kinect, &[1.0; 10], &[1.0; 10], 3, 0, 0).is_err());
        assert!(DepthSensor::parse("lidar").unwrap_err().to_string().contains("kinect"));
    }
}
