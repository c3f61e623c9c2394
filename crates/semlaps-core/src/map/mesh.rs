//! Triangle mesh of the TSDF zero level set by marching tetrahedra: every cube of eight
//! observed voxel centres is split into six tetrahedra around its main diagonal (the same
//! split in every cube, so neighbouring cubes share their face triangulations and the
//! mesh has no cracks), and each tetrahedron the surface crosses yields one or two
//! triangles. Unlike marching cubes this needs no case tables and has no ambiguous cases;
//! it makes about twice as many triangles. Vertices on shared edges are welded; each
//! takes the interpolated colour and the fused label of the nearer voxel.

use rayon::prelude::*;
use rustc_hash::FxHashMap;

use super::{BlockKey, VoxelMap, BLOCK_SIDE};
use crate::mesh::TriMesh;

/// Corner offsets of a cube, corner c = dx + 2 dy + 4 dz.
const CORNERS: [[i64; 3]; 8] = [[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [0, 0, 1], [1, 0, 1], [0, 1, 1], [1, 1, 1]];
/// Six tetrahedra around the diagonal 0-7; consecutive ring corners 1-3-2-6-4-5 share a cube edge.
const TETS: [[usize; 4]; 6] = [[0, 1, 3, 7], [0, 3, 2, 7], [0, 2, 6, 7], [0, 6, 4, 7], [0, 4, 5, 7], [0, 5, 1, 7]];
/// Cubes with a corner this close to the truncation limit are skipped: a sign change
/// there is not a surface but the edge of the observed band.
const MAX_CORNER_TSDF: f32 = 0.999;

type EdgeKey = ([i64; 3], [i64; 3]);

struct Corner {
    v: [i64; 3],
    t: f32,
    pos: [f32; 3],
    color: [f32; 3],
    label: u16,
}

#[derive(Default)]
struct Part {
    edges: Vec<EdgeKey>,
    vertices: Vec<[f32; 3]>,
    colors: Vec<[u8; 3]>,
    labels: Vec<u16>,
    /// Triangles as indices into this part's vertices.
    faces: Vec<[u32; 3]>,
}

impl Part {
    fn vertex(&mut self, local: &mut FxHashMap<EdgeKey, u32>, a: &Corner, b: &Corner) -> u32 {
        let key = if a.v < b.v { (a.v, b.v) } else { (b.v, a.v) };
        if let Some(&i) = local.get(&key) {
            return i;
        }
        let s = a.t / (a.t - b.t);
        let lerp = |x: f32, y: f32| x + s * (y - x);
        let i = self.vertices.len() as u32;
        self.vertices.push([lerp(a.pos[0], b.pos[0]), lerp(a.pos[1], b.pos[1]), lerp(a.pos[2], b.pos[2])]);
        self.colors.push([0, 1, 2].map(|c| lerp(a.color[c], b.color[c]).round().clamp(0.0, 255.0) as u8));
        self.labels.push(if a.t.abs() <= b.t.abs() { a.label } else { b.label });
        self.edges.push(key);
        local.insert(key, i);
        i
    }
}

impl VoxelMap {
    /// The labelled mesh of the surface, over voxels with at least `min_weight`.
    /// Labels are the most probable fused class (0 where nothing was fused).
    pub fn mesh(&self, min_weight: f32) -> TriMesh {
        let mut order: Vec<usize> = (0..self.blocks.len()).collect();
        order.sort_unstable_by_key(|&i| self.keys[i]);
        let parts: Vec<Part> = order.par_iter().map(|&bi| self.mesh_block(self.keys[bi], min_weight)).collect();
        // Weld vertices that neighbouring blocks both made on their shared edges.
        let mut mesh = TriMesh::default();
        let mut index: FxHashMap<EdgeKey, u32> = FxHashMap::default();
        for part in parts {
            let remap: Vec<u32> = (0..part.vertices.len())
                .map(|i| {
                    *index.entry(part.edges[i]).or_insert_with(|| {
                        mesh.vertices.push(part.vertices[i]);
                        mesh.colors.push(part.colors[i]);
                        mesh.labels.push(part.labels[i]);
                        (mesh.vertices.len() - 1) as u32
                    })
                })
                .collect();
            mesh.faces.extend(part.faces.iter().map(|f| f.map(|i| remap[i as usize])));
        }
        mesh
    }

    fn corner(&self, v: [i64; 3], min_weight: f32) -> Option<Corner> {
        let (key, i) = Self::locate(v);
        let b = self.block(&key)?;
        if b.weight[i] < min_weight {
            return None;
        }
        let label = b.labels.as_ref().and_then(|l| l.class_of(i)).map_or(0, u16::from);
        Some(Corner { v, t: b.tsdf[i], pos: self.voxel_center(v), color: b.color[i], label })
    }

    fn mesh_block(&self, key: BlockKey, min_weight: f32) -> Part {
        let mut part = Part::default();
        let mut local = FxHashMap::default();
        let s = BLOCK_SIDE as i64;
        let base = [key[0] as i64 * s, key[1] as i64 * s, key[2] as i64 * s];
        let block = self.block(&key).expect("key comes from the map");
        for z in 0..s {
            for y in 0..s {
                for x in 0..s {
                    // Cheap rejection on the cube's own corner before gathering all eight.
                    let i0 = super::voxel_index(x as usize, y as usize, z as usize);
                    if block.weight[i0] < min_weight || block.tsdf[i0].abs() >= MAX_CORNER_TSDF {
                        continue;
                    }
                    let v0 = [base[0] + x, base[1] + y, base[2] + z];
                    let corners: Option<Vec<Corner>> = CORNERS
                        .iter()
                        .map(|o| self.corner([v0[0] + o[0], v0[1] + o[1], v0[2] + o[2]], min_weight))
                        .collect();
                    let Some(c) = corners else { continue };
                    if c.iter().any(|c| c.t.abs() >= MAX_CORNER_TSDF) {
                        continue;
                    }
                    let negative = c.iter().filter(|c| c.t < 0.0).count();
                    if negative == 0 || negative == 8 {
                        continue;
                    }
                    for tet in TETS {
                        polygonise(&mut part, &mut local, [&c[tet[0]], &c[tet[1]], &c[tet[2]], &c[tet[3]]]);
                    }
                }
            }
        }
        part
    }
}

/// Emits the triangles of one tetrahedron, oriented with normals towards positive TSDF.
fn polygonise(part: &mut Part, local: &mut FxHashMap<EdgeKey, u32>, t: [&Corner; 4]) {
    let (neg, pos): (Vec<&Corner>, Vec<&Corner>) = t.iter().partition(|c| c.t < 0.0);
    let tris: Vec<[u32; 3]> = match (neg.len(), pos.len()) {
        (1, 3) => vec![[0, 1, 2].map(|j| part.vertex(local, neg[0], pos[j]))],
        (3, 1) => vec![[0, 1, 2].map(|j| part.vertex(local, neg[j], pos[0]))],
        (2, 2) => {
            let ac = part.vertex(local, neg[0], pos[0]);
            let ad = part.vertex(local, neg[0], pos[1]);
            let bd = part.vertex(local, neg[1], pos[1]);
            let bc = part.vertex(local, neg[1], pos[0]);
            vec![[ac, ad, bd], [ac, bd, bc]]
        }
        _ => return,
    };
    // Direction from the inside (negative) corners to the outside ones.
    let mean = |cs: &[&Corner], k: usize| cs.iter().map(|c| c.pos[k]).sum::<f32>() / cs.len() as f32;
    let out = [0, 1, 2].map(|k| mean(&pos, k) - mean(&neg, k));
    for mut f in tris {
        let [a, b, c] = f.map(|i| part.vertices[i as usize]);
        let (u, v) = ([b[0] - a[0], b[1] - a[1], b[2] - a[2]], [c[0] - a[0], c[1] - a[1], c[2] - a[2]]);
        let n = [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]];
        if n[0] * out[0] + n[1] * out[1] + n[2] * out[2] < 0.0 {
            f.swap(1, 2);
        }
        if f[0] != f[1] && f[1] != f[2] && f[0] != f[2] {
            part.faces.push(f);
        }
    }
}

/// Running maxima in `argmax`: one is a chain of dependent compares, which doubled the
/// time of fusion (which keeps every fused voxel's class).
const MAX_LANES: usize = 8;

/// The first class of highest probability: the maximum, in lanes, then where it first is.
#[inline]
pub(crate) fn argmax(p: &[f32]) -> u16 {
    let mut lanes = [f32::NEG_INFINITY; MAX_LANES];
    let mut runs = p.chunks_exact(MAX_LANES);
    for run in &mut runs {
        for (m, &v) in lanes.iter_mut().zip(run) {
            *m = if v > *m { v } else { *m };
        }
    }
    for &v in runs.remainder() {
        lanes[0] = if v > lanes[0] { v } else { lanes[0] };
    }
    let max = lanes.iter().fold(f32::NEG_INFINITY, |m, &v| if v > m { v } else { m });
    p.iter().position(|&v| v == max).unwrap_or(0) as u16
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::Intrinsics;
    use crate::map::MapConfig;
    use nalgebra::Isometry3;

    #[test]
    fn wall_mesh_is_flat_at_the_measured_depth_and_faces_the_camera() {
        let k = Intrinsics::scannet_like(80, 60);
        let mut map = VoxelMap::new(MapConfig::default()).unwrap();
        map.integrate(&vec![1.0; 80 * 60], None, &k, &Isometry3::identity()).unwrap();
        let mesh = map.mesh(1.0);
        assert!(mesh.faces.len() > 100);
        for v in &mesh.vertices {
            assert!((v[2] - 1.0).abs() < 1e-4, "{v:?}");
        }
        for f in &mesh.faces {
            let [a, b, c] = f.map(|i| mesh.vertices[i as usize]);
            let nz = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]);
            assert!(nz < 0.0, "normals point back to the camera (-z)");
        }
        // Welded: far fewer vertices than 3 per triangle.
        assert!(mesh.vertices.len() * 2 < mesh.faces.len() * 3);
    }
}
