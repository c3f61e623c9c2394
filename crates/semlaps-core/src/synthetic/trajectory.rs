//! A hand-held walk around the room: the camera circles on an ellipse that keeps
//! 0.9 m from the walls, at 1.2 to 1.6 m height, at about 0.45 m/s, looking across the
//! room towards the furniture with a slow pan and tilt. At 30 Hz that is about
//! 1.5 cm and one to two degrees per frame.

use std::f64::consts::TAU;

use nalgebra::{Point3, Vector3};
use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64Mcg;

use super::layout::TALL_ZONE;
use super::Scene;
use crate::camera::{look_along, Pose};

/// Distance the path keeps from the walls.
pub const WALL_MARGIN: f64 = TALL_ZONE + 0.15;

#[derive(Clone, Debug)]
pub struct WalkConfig {
    pub fps: f64,
    /// Walking speed in m/s.
    pub speed: f64,
}

impl Default for WalkConfig {
    fn default() -> Self {
        WalkConfig { fps: 30.0, speed: 0.45 }
    }
}

/// `frames` camera-to-world poses along the walk, deterministic for the scene's seed.
pub fn walk(scene: &Scene, frames: usize, config: &WalkConfig) -> Vec<Pose> {
    let mut rng = Pcg64Mcg::seed_from_u64(scene.seed ^ 0x7a1c_0000_0000_0002);
    let centre = Vector3::new(scene.size.x / 2.0, scene.size.y / 2.0, 0.0);
    let (ax, ay) = ((scene.size.x / 2.0 - WALL_MARGIN).max(0.15), (scene.size.y / 2.0 - WALL_MARGIN).max(0.15));
    let mean_radius = (ax + ay) / 2.0;
    let direction = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
    let mut theta = rng.random_range(0.0..TAU);
    let phase_h = rng.random_range(0.0..TAU);
    let phase_pan = rng.random_range(0.0..TAU);
    let phase_tilt = rng.random_range(0.0..TAU);
    let dt = 1.0 / config.fps;
    (0..frames)
        .map(|i| {
            let t = i as f64 * dt;
            let pos =
                centre + Vector3::new(ax * theta.cos(), ay * theta.sin(), 1.4 + 0.2 * (TAU * t / 7.0 + phase_h).sin());
            // Look across the room: towards the centre, panned and tilted slowly.
            let to_centre = (centre - pos).xy();
            let yaw = to_centre.y.atan2(to_centre.x) + 0.6 * (TAU * t / 11.0 + phase_pan).sin();
            let pitch = (-22.0 + 8.0 * (TAU * t / 6.0 + phase_tilt).sin()).to_radians();
            let forward = Vector3::new(pitch.cos() * yaw.cos(), pitch.cos() * yaw.sin(), pitch.sin());
            // Advance along the ellipse by arc length speed * dt.
            let tangent = Vector3::new(-ax * theta.sin(), ay * theta.cos(), 0.0).norm().max(0.05 * mean_radius);
            theta += direction * config.speed * dt / tangent;
            look_along(Point3::from(pos), forward)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synthetic::SceneConfig;

    #[test]
    fn steps_are_small_and_height_is_human() {
        let scene = Scene::generate(4, &SceneConfig::default());
        let poses = walk(&scene, 300, &WalkConfig::default());
        for pair in poses.windows(2) {
            let step = (pair[1].translation.vector - pair[0].translation.vector).norm();
            let turn = (pair[0].rotation.inverse() * pair[1].rotation).angle().to_degrees();
            assert!(step < 0.03, "step {step}");
            assert!(turn < 4.0, "turn {turn}");
        }
        for p in &poses {
            let t = p.translation.vector;
            assert!((1.2..=1.6).contains(&t.z));
            assert!(t.x > WALL_MARGIN - 0.01 && t.x < scene.size.x - WALL_MARGIN + 0.01);
        }
    }
}
