//! The element graph QPOS and its baselines run on.

use rayon::prelude::*;
use rustc_hash::FxHashMap;

use crate::{Error, Result};

/// Elements (positions and unit normals) and weighted undirected edges between them.
#[derive(Clone, Debug, Default)]
pub struct Graph {
    pub positions: Vec<[f64; 3]>,
    /// Unit normals; all zero where none could be computed (such edges weigh 1).
    pub normals: Vec<[f64; 3]>,
    /// (i, j, weight) with i < j, each pair once.
    pub edges: Vec<(u32, u32, f64)>,
    /// RGB of each element in [0, 1], or empty: only QPOS's clean-up reads them.
    pub colors: Vec<[f64; 3]>,
}

/// Sorts `items` as `sort_unstable` does: first into buckets by the leading bits of the
/// first field's span (one counting pass, so a bucket's items all sort before the next
/// bucket's), then each bucket on its own. The weights of a surface spread over many
/// binary orders of magnitude, so the buckets stay small: two to three times faster than
/// one comparison sort of all edges.
fn sort_by_buckets(items: &mut Vec<(u64, u64)>) {
    const BITS: u32 = 12;
    let lo = items.iter().map(|e| e.0).min().unwrap_or(0);
    let hi = items.iter().map(|e| e.0).max().unwrap_or(0);
    if items.len() < 1 << BITS || lo == hi {
        items.sort_unstable();
        return;
    }
    let shift = (u64::BITS - (hi - lo).leading_zeros()).saturating_sub(BITS);
    let bucket = |key: u64| ((key - lo) >> shift) as usize;
    let mut start = vec![0u32; (1 << BITS) + 1];
    for e in items.iter() {
        start[bucket(e.0) + 1] += 1;
    }
    for b in 1..start.len() {
        start[b] += start[b - 1];
    }
    let mut next = start.clone();
    let mut out = vec![(0, 0); items.len()]; // every slot is written below
    for e in items.iter() {
        let b = bucket(e.0);
        out[next[b] as usize] = *e;
        next[b] += 1;
    }
    // The buckets, sorted on the pool's threads. Where some weight is zero, the span
    // covers every binary order of magnitude, and most edges fall into a few dozen
    // buckets: those are split between the threads too. (Keeping the tiny weights out
    // of the span made batch QPOS on a mesh with many zero weights slower.)
    let mut buckets: Vec<&mut [(u64, u64)]> = Vec::with_capacity(1 << BITS);
    let mut tail = out.as_mut_slice();
    for w in start.windows(2) {
        let (bucket, after) = std::mem::take(&mut tail).split_at_mut((w[1] - w[0]) as usize);
        if bucket.len() > 1 {
            buckets.push(bucket);
        }
        tail = after;
    }
    buckets.par_iter_mut().for_each(|b| b.sort_unstable());
    *items = out;
}

/// An f64 as a u64 that orders as `f64::total_cmp` does, and back.
fn total_order_key(w: f64) -> u64 {
    let b = w.to_bits();
    if b >> 63 == 1 {
        !b
    } else {
        b | 1 << 63
    }
}

fn from_total_order_key(k: u64) -> f64 {
    f64::from_bits(if k >> 63 == 1 { k & !(1 << 63) } else { !k })
}

fn dot(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn sub(a: &[f64; 3], b: &[f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

/// Karpathy et al. 2013: d = 1 - n_i.n_j; convex edges ((x_j - x_i).n_j > 0) weigh d^2,
/// concave ones d. Flat areas weigh 0, convex folds little, and concave creases (where
/// objects usually meet) the most, so merging in weight order crosses them last.
pub fn edge_weight(pi: &[f64; 3], ni: &[f64; 3], pj: &[f64; 3], nj: &[f64; 3]) -> f64 {
    if dot(ni, ni) < 0.5 || dot(nj, nj) < 0.5 {
        return 1.0;
    }
    let d = (1.0 - dot(ni, nj)).max(0.0);
    if dot(&sub(pj, pi), nj) > 0.0 {
        d * d
    } else {
        d
    }
}

/// A normal as the graph takes it: unit length, or all zero (an unknown normal, whose
/// edges weigh 1) where it is not finite or too short to tell a direction.
pub(crate) fn unit_normal(n: &[f64; 3]) -> [f64; 3] {
    if n.iter().any(|v| !v.is_finite()) {
        return [0.0; 3];
    }
    let len = dot(n, n).sqrt();
    if len > 1e-9 {
        [n[0] / len, n[1] / len, n[2] / len]
    } else {
        [0.0; 3]
    }
}

fn unit_normals(normals: &[[f64; 3]]) -> Vec<[f64; 3]> {
    normals.iter().map(unit_normal).collect()
}

/// Weighted edges (i, j, w), each pair once, by ascending weight (ties by endpoints:
/// deterministic).
pub(crate) fn sort_edges(edges: impl Iterator<Item = (u32, u32, f64)>) -> Vec<(u32, u32, f64)> {
    sorted_by_key(edges.map(|(i, j, w)| edge_key(i, j, w)).collect())
}

/// `sort_edges` of `pairs` weighed by `weight`, on the pool's threads.
pub(crate) fn sort_pairs_by_weight(
    pairs: &[(u32, u32)],
    weight: impl Fn(u32, u32) -> f64 + Sync,
) -> Vec<(u32, u32, f64)> {
    sorted_by_key(pairs.par_iter().with_min_len(1024).map(|&(i, j)| edge_key(i, j, weight(i, j))).collect())
}

/// Each pair is listed once, so (weight, endpoints) orders them all, and the weight
/// comes back from its key bit for bit.
fn edge_key(i: u32, j: u32, w: f64) -> (u64, u64) {
    (total_order_key(w), ((i as u64) << 32) | j as u64)
}

fn sorted_by_key(mut keyed: Vec<(u64, u64)>) -> Vec<(u32, u32, f64)> {
    sort_by_buckets(&mut keyed);
    keyed
        .into_par_iter()
        .with_min_len(4096)
        .map(|(k, ij)| ((ij >> 32) as u32, ij as u32, from_total_order_key(k)))
        .collect()
}

impl Graph {
    fn with_edges(positions: Vec<[f64; 3]>, normals: Vec<[f64; 3]>, pairs: Vec<(u32, u32)>) -> Graph {
        let edges = pairs
            .into_iter()
            .map(|(i, j)| {
                let (a, b) = (i as usize, j as usize);
                (i, j, edge_weight(&positions[a], &normals[a], &positions[b], &normals[b]))
            })
            .collect();
        Graph { positions, normals, edges, colors: Vec::new() }
    }

    /// The same graph with a colour (RGB, 0-255) for every element.
    pub fn with_colors(mut self, colors: &[[u8; 3]]) -> Result<Graph> {
        if colors.len() != self.len() {
            return Err(Error::invalid(format!(
                "colors must have one row per element: {} for {}",
                colors.len(),
                self.len()
            )));
        }
        self.colors = colors.iter().map(|c| c.map(|v| v as f64 / 255.0)).collect();
        Ok(self)
    }

    /// Surface voxels (integer coordinates, centres, normals): edges between voxels sharing
    /// a face (`connectivity` 6) or also an edge or a corner (26). A one-voxel-thick surface
    /// on a slanted plane is only 26-connected, so 6 leaves it in crumbs.
    pub fn from_voxels(
        voxels: &[[i64; 3]],
        centers: &[[f64; 3]],
        normals: &[[f64; 3]],
        connectivity: u8,
    ) -> Result<Graph> {
        let offsets: Vec<[i64; 3]> = match connectivity {
            6 => vec![[1, 0, 0], [0, 1, 0], [0, 0, 1]],
            // The 13 neighbours that come after a voxel in lexicographic order: each pair once.
            26 => (-1..=1i64)
                .flat_map(|x| (-1..=1i64).flat_map(move |y| (-1..=1i64).map(move |z| [x, y, z])))
                .filter(|o| *o > [0, 0, 0])
                .collect(),
            _ => return Err(Error::invalid(format!("connectivity must be 6 or 26, got {connectivity}"))),
        };
        if centers.len() != voxels.len() || normals.len() != voxels.len() {
            return Err(Error::invalid("voxels, centers and normals must have one row per voxel"));
        }
        if centers.iter().flatten().any(|v| !v.is_finite()) {
            return Err(Error::invalid("voxel centres must be finite"));
        }
        let mut index: FxHashMap<[i64; 3], u32> = FxHashMap::default();
        for (i, v) in voxels.iter().enumerate() {
            if index.insert(*v, i as u32).is_some() {
                return Err(Error::invalid(format!("voxel {v:?} is listed twice")));
            }
        }
        let mut pairs = Vec::with_capacity(voxels.len() * offsets.len());
        for (i, v) in voxels.iter().enumerate() {
            for o in &offsets {
                if let Some(&j) = index.get(&[v[0] + o[0], v[1] + o[1], v[2] + o[2]]) {
                    pairs.push(((i as u32).min(j), (i as u32).max(j)));
                }
            }
        }
        Ok(Graph::with_edges(centers.to_vec(), unit_normals(normals), pairs))
    }

    /// A triangle mesh: vertices joined by face edges; vertex normals are the area-weighted
    /// mean of the face normals. Degenerate faces add edges but no normal; faces naming a
    /// missing vertex are an error; non-manifold meshes are fine (edges are just pairs).
    pub fn from_mesh(vertices: &[[f64; 3]], faces: &[[u32; 3]]) -> Result<Graph> {
        let n = vertices.len();
        if vertices.iter().flatten().any(|v| !v.is_finite()) {
            return Err(Error::invalid("mesh vertices must be finite"));
        }
        if let Some(f) = faces.iter().find(|f| f.iter().any(|&i| i as usize >= n)) {
            return Err(Error::invalid(format!("face {f:?} refers to a vertex beyond the {n} the mesh has")));
        }
        let mut normals = vec![[0.0f64; 3]; n];
        let mut pairs = Vec::with_capacity(faces.len() * 3);
        for f in faces {
            let [a, b, c] = f.map(|i| vertices[i as usize]);
            let (u, v) = (sub(&b, &a), sub(&c, &a));
            // |u x v| = twice the area: summing raw cross products weights by area.
            let cross = [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]];
            for &i in f {
                for k in 0..3 {
                    normals[i as usize][k] += cross[k];
                }
            }
            for (p, q) in [(f[0], f[1]), (f[1], f[2]), (f[2], f[0])] {
                if p != q {
                    pairs.push((p.min(q), p.max(q)));
                }
            }
        }
        pairs.sort_unstable();
        pairs.dedup();
        Ok(Graph::with_edges(vertices.to_vec(), unit_normals(&normals), pairs))
    }

    pub fn len(&self) -> usize {
        self.positions.len()
    }

    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }

    /// The edges by ascending weight (ties by endpoints: deterministic): the edges
    /// themselves, not indices into them, so that the merges stream through them.
    pub fn sorted_edges(&self) -> Vec<(u32, u32, f64)> {
        sort_edges(self.edges.iter().copied())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};

    #[test]
    fn weights_follow_karpathy() {
        let up = [0.0, 0.0, 1.0];
        let tilted = [0.0, (0.5f64).sqrt(), (0.5f64).sqrt()];
        let d = 1.0 - (0.5f64).sqrt();
        // j lies "above" i along n_j: convex -> d^2; below: concave -> d.
        assert!((edge_weight(&[0.0; 3], &up, &[0.0, 1.0, 0.0], &tilted) - d * d).abs() < 1e-12);
        assert!((edge_weight(&[0.0; 3], &up, &[0.0, -1.0, 0.0], &tilted) - d).abs() < 1e-12);
        assert_eq!(edge_weight(&[0.0; 3], &up, &[1.0, 0.0, 0.0], &up), 0.0);
        assert_eq!(edge_weight(&[0.0; 3], &[0.0; 3], &[1.0, 0.0, 0.0], &up), 1.0);
    }

    #[test]
    fn sorted_edges_order_by_weight_then_endpoints() {
        // Many ties (zero, one, repeated values) and edges listed in no particular order.
        let weights = [0.0, 1.0, 0.25, 0.0, 1e-9, 0.25, 2.0, 1.0, 0.0];
        let mut g = Graph { positions: vec![[0.0; 3]; 40], normals: vec![[0.0; 3]; 40], ..Default::default() };
        let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
        for _ in 0..300 {
            let (i, j) = (rng.random_range(0..39u32), rng.random_range(0..40u32));
            let (i, j) = (i.min(j), i.max(j) + u32::from(i == j));
            if !g.edges.iter().any(|e| (e.0, e.1) == (i, j)) {
                g.edges.push((i, j, weights[rng.random_range(0..weights.len())]));
            }
        }
        let mut want = g.edges.clone();
        want.sort_by(|a, b| a.2.total_cmp(&b.2).then((a.0, a.1).cmp(&(b.0, b.1))));
        assert!(g.edges.len() > 100);
        assert_eq!(g.sorted_edges(), want);
    }

    #[test]
    fn bucket_sort_equals_a_comparison_sort() {
        // Enough items for the buckets: weights over many magnitudes, negative ones, many
        // exact ties (one big bucket), and a single-valued case.
        let mut rng = rand_pcg::Pcg64::seed_from_u64(4);
        for case in 0..3 {
            let mut items: Vec<(u64, u64)> = (0..30_000u64)
                .map(|k| {
                    let w: f64 = match (case, rng.random_range(0..4)) {
                        (2, _) => 0.5,
                        (_, 0) => 0.0,
                        (_, 1) => -rng.random_range(0.0..1e-9),
                        _ => 10f64.powf(rng.random_range(-12.0..0.6)),
                    };
                    (total_order_key(w), rng.random_range(0..1000u64) << 32 | k)
                })
                .collect();
            let mut want = items.clone();
            want.sort_unstable();
            sort_by_buckets(&mut items);
            assert_eq!(items, want, "case {case}");
        }
    }

    #[test]
    fn weights_come_back_from_their_sort_keys_bit_for_bit() {
        let weights = [0.0, -0.0, 1e-300, 0.25, 1.0, 2.0, -1e-9, -3.0, f64::INFINITY, f64::MIN_POSITIVE];
        for w in weights {
            assert_eq!(from_total_order_key(total_order_key(w)).to_bits(), w.to_bits());
        }
        let mut keys: Vec<u64> = weights.iter().map(|&w| total_order_key(w)).collect();
        keys.sort_unstable();
        let mut want = weights.to_vec();
        want.sort_by(f64::total_cmp);
        assert_eq!(keys.into_iter().map(from_total_order_key).collect::<Vec<_>>(), want);
    }

    #[test]
    fn mesh_graph_has_unique_edges_and_area_weighted_normals() {
        let v = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0]];
        let g = Graph::from_mesh(&v, &[[0, 1, 2], [0, 2, 3], [0, 0, 1]]).unwrap();
        assert_eq!(g.edges.len(), 5);
        for n in &g.normals {
            assert!((n[2] - 1.0).abs() < 1e-12);
        }
        assert!(Graph::from_mesh(&v, &[[0, 1, 9]]).is_err());
    }
}
