//! The ground-truth mesh of a scene, in the form of ScanNet's `*_vh_clean_2.labels.ply`:
//! faces subdivided to edges of about 2 cm, coincident vertices welded, per-vertex
//! colour (albedo under the scene light), NYU40 label and instance id.

use std::collections::HashMap;

use nalgebra::{Point3, Vector3};

use super::geometry::Shape;
use super::texture::to_rgb8;
use super::Scene;

pub use crate::mesh::TriMesh;

struct Welder<'a> {
    scene: &'a Scene,
    mesh: TriMesh,
    index: HashMap<[i64; 3], u32>,
}

impl Welder<'_> {
    /// Index of the vertex at `p`, created with the attributes of face `face` if new.
    fn vertex(&mut self, p: Point3<f64>, face: usize) -> u32 {
        // Weld on a 0.1 mm grid: subdivisions of a shared edge land on the same points.
        let key = [(p.x * 1e4).round() as i64, (p.y * 1e4).round() as i64, (p.z * 1e4).round() as i64];
        if let Some(&i) = self.index.get(&key) {
            return i;
        }
        let f = &self.scene.faces[face];
        let obj = &self.scene.objects[f.object as usize];
        let n = f.normal();
        let albedo = self.scene.materials[f.material as usize].albedo(&p, &n);
        let i = self.mesh.vertices.len() as u32;
        self.mesh.vertices.push([p.x as f32, p.y as f32, p.z as f32]);
        self.mesh.colors.push(to_rgb8(albedo, self.scene.light.shade(&p, &n)));
        self.mesh.labels.push(obj.nyu40);
        self.mesh.instances.push(obj.instance);
        self.index.insert(key, i);
        i
    }
}

fn divisions(len: f64, max_edge: f64) -> usize {
    ((len / max_edge).ceil() as usize).max(1)
}

/// Subdivides every face of `scene` so that no edge is much longer than `max_edge` metres.
pub fn build(scene: &Scene, max_edge: f64) -> TriMesh {
    let mut w = Welder { scene, mesh: TriMesh::default(), index: HashMap::new() };
    for (fi, face) in scene.faces.iter().enumerate() {
        match face.shape {
            Shape::Rect { origin, u, v } => {
                let (nu, nv) = (divisions(u.norm(), max_edge), divisions(v.norm(), max_edge));
                let mut grid = Vec::with_capacity((nu + 1) * (nv + 1));
                for j in 0..=nv {
                    for i in 0..=nu {
                        grid.push(w.vertex(origin + u * (i as f64 / nu as f64) + v * (j as f64 / nv as f64), fi));
                    }
                }
                let at = |i: usize, j: usize| grid[j * (nu + 1) + i];
                for j in 0..nv {
                    for i in 0..nu {
                        w.mesh.faces.push([at(i, j), at(i + 1, j), at(i + 1, j + 1)]);
                        w.mesh.faces.push([at(i, j), at(i + 1, j + 1), at(i, j + 1)]);
                    }
                }
            }
            Shape::Tri { a, b, c } => {
                let longest = (b - a).norm().max((c - b).norm()).max((a - c).norm());
                let n = divisions(longest, max_edge);
                let (eb, ec): (Vector3<f64>, Vector3<f64>) = ((b - a) / n as f64, (c - a) / n as f64);
                // Row r holds n - r + 1 points a + i*eb + r*ec.
                let mut rows: Vec<Vec<u32>> = Vec::with_capacity(n + 1);
                for r in 0..=n {
                    rows.push((0..=n - r).map(|i| w.vertex(a + eb * i as f64 + ec * r as f64, fi)).collect());
                }
                for r in 0..n {
                    for i in 0..n - r {
                        w.mesh.faces.push([rows[r][i], rows[r][i + 1], rows[r + 1][i]]);
                        if i + 1 < n - r {
                            w.mesh.faces.push([rows[r][i + 1], rows[r + 1][i + 1], rows[r + 1][i]]);
                        }
                    }
                }
            }
        }
    }
    w.mesh
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synthetic::{RoomKind, SceneConfig};

    #[test]
    fn edges_are_short_and_area_is_kept() {
        let scene = Scene::generate(2, &SceneConfig { kind: Some(RoomKind::Bathroom), ceiling: false });
        let mesh = build(&scene, 0.02);
        let v = |i: u32| Vector3::from(mesh.vertices[i as usize]).cast::<f64>();
        let mut area = 0.0;
        for f in &mesh.faces {
            let (a, b, c) = (v(f[0]), v(f[1]), v(f[2]));
            for (p, q) in [(a, b), (b, c), (c, a)] {
                assert!((p - q).norm() < 0.02 * 1.5 + 1e-6);
            }
            area += (b - a).cross(&(c - a)).norm() / 2.0;
        }
        let coarse: f64 =
            scene.faces.iter().flat_map(|f| f.triangles()).map(|[a, b, c]| (b - a).cross(&(c - a)).norm() / 2.0).sum();
        assert!((area / coarse - 1.0).abs() < 1e-4, "{area} vs {coarse}");
        // The floor and the walls share their boundary vertices after welding.
        assert!(mesh.vertices.len() < mesh.faces.len());
    }
}
