//! A z-buffer rasteriser for [`Scene`]s: exact depth (planar faces, perspective-correct
//! 1/z interpolation), procedural colour with diffuse shading, NYU40 labels and
//! instance ids per pixel. Pixel (u, v) samples the scene at its centre (u, v), as in
//! OpenCV's pinhole model. Rows are rendered in parallel strips.

use nalgebra::{Point3, Vector3};
use rayon::prelude::*;

use super::texture::to_rgb8;
use super::Scene;
use crate::camera::{Intrinsics, Pose};

/// Geometry closer than this to the camera plane is clipped.
pub const NEAR: f64 = 0.02;
const STRIP_ROWS: usize = 8;

/// One rendered view. Images are row-major, `height` rows of `width` pixels.
#[derive(Clone, Debug)]
pub struct RenderOutput {
    pub width: usize,
    pub height: usize,
    /// Depth along the optical axis in metres, 0 where nothing was hit.
    pub depth: Vec<f32>,
    /// RGB, 3 bytes per pixel.
    pub color: Vec<u8>,
    /// NYU40 id, 0 where nothing was hit.
    pub label: Vec<u16>,
    /// Instance id, 0 where nothing was hit.
    pub instance: Vec<u16>,
    /// |cos| of the angle between the viewing ray and the surface normal (sensor models use it).
    pub incidence: Vec<f32>,
}

/// A triangle in screen space: pixel coordinates and 1/z per vertex.
#[derive(Clone, Copy)]
struct ScreenTri {
    p: [[f64; 2]; 3],
    inv_z: [f64; 3],
    face: u32,
    ymin: f64,
    ymax: f64,
}

/// Clips a camera-space triangle against z >= NEAR; returns the clipped polygon.
fn clip_near(tri: [Vector3<f64>; 3], out: &mut Vec<Vector3<f64>>) {
    out.clear();
    for i in 0..3 {
        let (a, b) = (tri[i], tri[(i + 1) % 3]);
        let (ina, inb) = (a.z >= NEAR, b.z >= NEAR);
        if ina {
            out.push(a);
        }
        if ina != inb {
            let t = (NEAR - a.z) / (b.z - a.z);
            out.push(a + (b - a) * t);
        }
    }
}

fn project(scene: &Scene, k: &Intrinsics, pose: &Pose) -> Vec<ScreenTri> {
    let world_to_cam = pose.inverse();
    let (w, h) = (k.width as f64, k.height as f64);
    let mut tris = Vec::new();
    let mut poly = Vec::with_capacity(4);
    for (fi, face) in scene.faces.iter().enumerate() {
        for tri in face.triangles() {
            let cam = tri.map(|p| (world_to_cam * p).coords);
            if cam.iter().all(|p| p.z < NEAR) {
                continue;
            }
            clip_near(cam, &mut poly);
            let screen: Vec<([f64; 2], f64)> =
                poly.iter().map(|p| ([k.fx * p.x / p.z + k.cx, k.fy * p.y / p.z + k.cy], 1.0 / p.z)).collect();
            for j in 1..screen.len().saturating_sub(1) {
                let v = [screen[0], screen[j], screen[j + 1]];
                let (xmin, xmax) = (
                    v.iter().map(|s| s.0[0]).fold(f64::MAX, f64::min),
                    v.iter().map(|s| s.0[0]).fold(f64::MIN, f64::max),
                );
                let (ymin, ymax) = (
                    v.iter().map(|s| s.0[1]).fold(f64::MAX, f64::min),
                    v.iter().map(|s| s.0[1]).fold(f64::MIN, f64::max),
                );
                if xmax < -0.5 || ymax < -0.5 || xmin > w - 0.5 || ymin > h - 0.5 {
                    continue;
                }
                tris.push(ScreenTri {
                    p: [v[0].0, v[1].0, v[2].0],
                    inv_z: [v[0].1, v[1].1, v[2].1],
                    face: fi as u32,
                    ymin,
                    ymax,
                });
            }
        }
    }
    tris
}

/// Rasterises `tris` into the rows `row0..row0 + depth.len() / width` (z-buffer on 1/z).
fn raster_strip(tris: &[ScreenTri], width: usize, row0: usize, inv_z: &mut [f64], face: &mut [u32]) {
    let rows = inv_z.len() / width;
    let (y0, y1) = (row0 as f64, (row0 + rows - 1) as f64);
    for t in tris {
        if t.ymax < y0 || t.ymin > y1 {
            continue;
        }
        let [a, b, c] = t.p;
        let area = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]);
        if area.abs() < 1e-12 {
            continue;
        }
        let xmin = a[0].min(b[0]).min(c[0]).ceil().max(0.0) as usize;
        let xmax = a[0].max(b[0]).max(c[0]).floor().min((width - 1) as f64);
        if xmax < 0.0 {
            continue;
        }
        let xmax = xmax as usize;
        let ys = t.ymin.ceil().max(y0) as usize;
        let ye = t.ymax.floor().min(y1);
        if ye < ys as f64 {
            continue;
        }
        let inv_area = 1.0 / area;
        for y in ys..=(ye as usize) {
            let py = y as f64;
            // The row crosses the triangle in [xl, xr]: visit only those pixels.
            let (mut xl, mut xr) = (f64::MAX, f64::MIN);
            for (p, q) in [(a, b), (b, c), (c, a)] {
                if (p[1] - py) * (q[1] - py) <= 0.0 {
                    if (q[1] - p[1]).abs() < 1e-12 {
                        xl = xl.min(p[0].min(q[0]));
                        xr = xr.max(p[0].max(q[0]));
                    } else {
                        let x = p[0] + (py - p[1]) / (q[1] - p[1]) * (q[0] - p[0]);
                        xl = xl.min(x);
                        xr = xr.max(x);
                    }
                }
            }
            if xr < xl {
                continue;
            }
            let x0 = ((xl - 1e-7).ceil().max(0.0) as usize).max(xmin);
            let x1 = ((xr + 1e-7).floor().min(xmax as f64)).max(-1.0);
            if x1 < x0 as f64 {
                continue;
            }
            let row = (y - row0) * width;
            for x in x0..=(x1 as usize) {
                let px = x as f64;
                // Barycentric weights; both windings accepted (no back-face culling).
                let w0 = ((b[0] - px) * (c[1] - py) - (b[1] - py) * (c[0] - px)) * inv_area;
                let w1 = ((c[0] - px) * (a[1] - py) - (c[1] - py) * (a[0] - px)) * inv_area;
                let w2 = 1.0 - w0 - w1;
                if w0 < -1e-9 || w1 < -1e-9 || w2 < -1e-9 {
                    continue;
                }
                let iz = w0 * t.inv_z[0] + w1 * t.inv_z[1] + w2 * t.inv_z[2];
                let i = row + x;
                if iz > inv_z[i] {
                    inv_z[i] = iz;
                    face[i] = t.face;
                }
            }
        }
    }
}

/// Renders `scene` seen from `pose` (camera-to-world) with intrinsics `k`.
pub fn render(scene: &Scene, k: &Intrinsics, pose: &Pose) -> RenderOutput {
    let (w, h) = (k.width, k.height);
    let tris = project(scene, k, pose);
    let mut inv_z = vec![0.0f64; w * h];
    let mut face = vec![u32::MAX; w * h];
    inv_z
        .par_chunks_mut(w * STRIP_ROWS)
        .zip(face.par_chunks_mut(w * STRIP_ROWS))
        .enumerate()
        .for_each(|(s, (iz, f))| raster_strip(&tris, w, s * STRIP_ROWS, iz, f));

    let mut out = RenderOutput {
        width: w,
        height: h,
        depth: vec![0.0; w * h],
        color: vec![0; 3 * w * h],
        label: vec![0; w * h],
        instance: vec![0; w * h],
        incidence: vec![0.0; w * h],
    };
    let eye = Point3::from(pose.translation.vector);
    out.depth
        .par_chunks_mut(w)
        .zip(out.color.par_chunks_mut(3 * w))
        .zip(out.label.par_chunks_mut(w))
        .zip(out.instance.par_chunks_mut(w))
        .zip(out.incidence.par_chunks_mut(w))
        .enumerate()
        .for_each(|(y, ((((depth, color), label), instance), incidence))| {
            for x in 0..w {
                let i = y * w + x;
                if face[i] == u32::MAX {
                    continue;
                }
                let z = 1.0 / inv_z[i];
                let f = &scene.faces[face[i] as usize];
                let obj = &scene.objects[f.object as usize];
                let ray_cam = k.ray(x as f64, y as f64);
                let p = pose * Point3::from(ray_cam * z);
                let mut n = f.normal();
                let view = (p - eye).normalize();
                if n.dot(&view) > 0.0 {
                    n = -n; // light the side that faces the camera
                }
                let albedo = scene.materials[f.material as usize].albedo(&p, &n);
                let rgb = to_rgb8(albedo, scene.light.shade(&p, &n));
                depth[x] = z as f32;
                color[3 * x..3 * x + 3].copy_from_slice(&rgb);
                label[x] = obj.nyu40;
                instance[x] = obj.instance;
                incidence[x] = n.dot(&view).abs() as f32;
            }
        });
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::look_along;
    use crate::synthetic::{classes, SceneConfig};

    #[test]
    fn looking_straight_down_sees_the_floor_at_camera_height() {
        let scene =
            Scene::generate(0, &SceneConfig { kind: Some(crate::synthetic::RoomKind::Bathroom), ceiling: true });
        let k = Intrinsics::scannet_like(64, 48);
        // Slightly tilted so the look-at basis is defined; centre ray hits the floor.
        let eye = Point3::new(scene.size.x / 2.0, scene.size.y / 2.0, 1.5);
        let pose = look_along(eye, Vector3::new(1e-3, 0.0, -1.0));
        let out = render(&scene, &k, &pose);
        let c = 24 * 64 + 32;
        // Whatever is below (floor or a low object), depth is the vertical distance.
        assert!(out.depth[c] > 0.0 && out.depth[c] <= 1.5 + 1e-4);
        if out.label[c] == classes::FLOOR {
            assert!((out.depth[c] - 1.5).abs() < 1e-3);
        }
        assert!(out.label.iter().all(|&l| l != 0), "a closed room leaves no pixel empty");
    }
}
