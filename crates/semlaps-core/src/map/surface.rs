//! Surface voxels: at every sign change of the TSDF between face neighbours, the voxel
//! of the pair closer to zero (both on a tie). Testing the crossing rather than
//! |sdf| < half a voxel keeps the surface closed where the projective distance
//! overestimates the true one (surfaces seen at a slant). Normals come from the TSDF
//! gradient (central differences, reaching into neighbouring blocks).

use rayon::prelude::*;

use super::mesh::argmax;
use super::{prefetch, prefetch_lines, Block, VoxelMap, VoxelMask, ALL_VOXELS, BLOCK_SIDE};

/// Surface voxels as flat arrays, one entry per voxel.
#[derive(Clone, Debug, Default)]
pub struct Surface {
    /// Global integer voxel coordinates.
    pub voxels: Vec<[i64; 3]>,
    /// Voxel centres (metres).
    pub centers: Vec<[f32; 3]>,
    /// Unit normals pointing out of the surface (towards free space).
    pub normals: Vec<[f32; 3]>,
    /// Signed distance (metres) of the centre to the surface.
    pub sdf: Vec<f32>,
    pub colors: Vec<[u8; 3]>,
    pub weights: Vec<f32>,
    /// Most probable fused class (0 where nothing was fused).
    pub labels: Vec<u16>,
    /// `num_classes` fused probabilities per voxel (the uniform prior where nothing was fused).
    pub probs: Vec<f32>,
    /// How many frames were fused into each voxel.
    pub observations: Vec<u32>,
}

/// A surface voxel of one block: its index in the block, centre and normal.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SurfacePoint {
    pub index: u16,
    pub center: [f32; 3],
    pub normal: [f32; 3],
}

/// The surface voxels of one block, in voxel index order.
pub type BlockSurface = (super::BlockKey, Vec<SurfacePoint>);

/// The surface voxels of a list of blocks in one list, block after block (a list per
/// block cost an allocation per block on every key-frame): block k is `keys[k]`, and its
/// voxels, in voxel index order, are `points(k)`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct BlockSurfaces {
    keys: Vec<super::BlockKey>,
    /// Where each block's voxels end in `points`.
    ends: Vec<usize>,
    points: Vec<SurfacePoint>,
}

impl BlockSurfaces {
    pub fn len(&self) -> usize {
        self.keys.len()
    }

    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }

    pub fn key(&self, k: usize) -> super::BlockKey {
        self.keys[k]
    }

    pub fn points(&self, k: usize) -> &[SurfacePoint] {
        let start = if k == 0 { 0 } else { self.ends[k - 1] };
        &self.points[start..self.ends[k]]
    }

    pub fn iter(&self) -> impl Iterator<Item = (super::BlockKey, &[SurfacePoint])> + '_ {
        (0..self.len()).map(|k| (self.keys[k], self.points(k)))
    }

    /// Blocks `keys`, block k's voxels ending at `ends[k]` in `points`.
    pub(crate) fn from_parts(keys: Vec<super::BlockKey>, ends: Vec<usize>, points: Vec<SurfacePoint>) -> Self {
        debug_assert!(keys.len() == ends.len() && ends.windows(2).all(|w| w[0] <= w[1]));
        debug_assert_eq!(ends.last().copied().unwrap_or(0), points.len());
        BlockSurfaces { keys, ends, points }
    }

    /// Ends block `key`, whose voxels are those pushed onto `points` since the last block.
    fn end_block(&mut self, key: super::BlockKey) {
        self.keys.push(key);
        self.ends.push(self.points.len());
    }

    fn append(&mut self, other: BlockSurfaces) {
        let offset = self.points.len();
        self.keys.extend(other.keys);
        self.ends.extend(other.ends.into_iter().map(|e| e + offset));
        self.points.extend(other.points);
    }
}

impl VoxelMap {
    /// Surface voxels with at least `min_weight`, in blocks changed after revision `since`
    /// (0 = all). Ordered by block key, then voxel index: deterministic.
    pub fn surface(&self, min_weight: f32, since: u64) -> Surface {
        let mut order: Vec<usize> = (0..self.blocks.len()).filter(|&i| self.revisions[i] > since).collect();
        order.sort_unstable_by_key(|&i| self.keys[i]);
        self.surface_of(min_weight, &order)
    }

    /// Surface voxels in the given blocks (unallocated keys are skipped).
    pub fn surface_in(&self, min_weight: f32, blocks: &[super::BlockKey]) -> Surface {
        self.surface_of(min_weight, &self.allocated_in_key_order(blocks))
    }

    /// Slots of the allocated blocks among `blocks`, by key, each once.
    fn allocated_in_key_order(&self, blocks: &[super::BlockKey]) -> Vec<usize> {
        let mut order: Vec<usize> = blocks.iter().filter_map(|k| self.index.get(k).map(|&i| i as usize)).collect();
        order.sort_unstable_by_key(|&i| self.keys[i]);
        order.dedup();
        order
    }

    /// The geometry of `surface_in`, block by block: every allocated block among `blocks`,
    /// in key order, with its surface voxels (none, for a block without any). What
    /// incremental over-segmentation reads: its elements live per block too, so nothing is
    /// flattened and sorted back into blocks.
    pub fn block_surfaces_in(&self, min_weight: f32, blocks: &[super::BlockKey]) -> Vec<BlockSurface> {
        let order = self.allocated_in_key_order(blocks);
        let blocks: Vec<_> = order.iter().map(|&bi| (bi, &ALL_VOXELS)).collect();
        self.block_surfaces_of(min_weight, &blocks).iter().map(|(k, p)| (k, p.to_vec())).collect()
    }

    /// `block_surfaces_in` over a region, e.g. `changed_region`: the surface voxels among
    /// the voxels each block's mask selects (blocks in key order, each once; keys the map
    /// does not hold are skipped).
    pub fn block_surfaces_in_region(&self, min_weight: f32, region: &[(super::BlockKey, VoxelMask)]) -> BlockSurfaces {
        let blocks: Vec<_> = region.iter().filter_map(|(k, m)| self.index.get(k).map(|&i| (i as usize, m))).collect();
        self.block_surfaces_of(min_weight, &blocks)
    }

    /// `block_surfaces_in_region` over a region by block slot (`changed_region_slots`).
    pub(crate) fn block_surfaces_in_slots(&self, min_weight: f32, region: &[(u32, VoxelMask)]) -> BlockSurfaces {
        let blocks: Vec<_> = region.iter().map(|(i, m)| (*i as usize, m)).collect();
        self.block_surfaces_of(min_weight, &blocks)
    }

    fn block_surfaces_of(&self, min_weight: f32, blocks: &[(usize, &VoxelMask)]) -> BlockSurfaces {
        let positions: Vec<usize> = (0..blocks.len()).collect();
        let scan = |&k: &usize, out: &mut BlockSurfaces| {
            // The blocks are out of the caches after integration: while one is scanned,
            // the candidates' distances and weights of the next are requested, and the
            // candidate mask of the one after.
            if let Some(&(after, _)) = blocks.get(k + 2) {
                prefetch(&self.blocks[after].near_surface);
            }
            if let Some(&(next, mask)) = blocks.get(k + 1) {
                self.prefetch_candidates(next, mask);
            }
            let (bi, mask) = blocks[k];
            self.scan_block(bi, min_weight, mask, |i, v, n| {
                out.points.push(SurfacePoint { index: i as u16, center: self.voxel_center(v), normal: n })
            });
            out.end_block(self.keys[bi]);
        };
        gather(&positions, scan, BlockSurfaces::append)
    }

    /// Requests the distances and weights of the z-planes of block `bi` that hold a
    /// candidate `mask` selects (a plane is one mask word, 64 voxels).
    fn prefetch_candidates(&self, bi: usize, mask: &VoxelMask) {
        let block = &self.blocks[bi];
        const PLANE: usize = BLOCK_SIDE * BLOCK_SIDE;
        for (plane, (&word, &selected)) in block.near_surface.iter().zip(mask).enumerate() {
            if word & selected != 0 {
                prefetch_lines(&block.tsdf[plane * PLANE..(plane + 1) * PLANE]);
                prefetch_lines(&block.weight[plane * PLANE..(plane + 1) * PLANE]);
            }
        }
    }

    /// Calls `f(voxel index, voxel, normal)` for each surface voxel of block `bi` among
    /// those `mask` selects, in voxel index order.
    fn scan_block(&self, bi: usize, min_weight: f32, mask: &VoxelMask, mut f: impl FnMut(usize, [i64; 3], [f32; 3])) {
        let min_weight = observed(min_weight);
        let (key, block) = (self.keys[bi], &self.blocks[bi]);
        let faces = self.face_blocks(bi);
        let s = BLOCK_SIDE as i64;
        // The candidates (observed, near zero) from the block's mask, which integration
        // keeps: reading the whole distance field was a third of the scan.
        for (run, (&word, &selected)) in block.near_surface.iter().zip(mask).enumerate() {
            let mut bits = word & selected;
            while bits != 0 {
                let i = run * 64 + bits.trailing_zeros() as usize;
                bits &= bits - 1;
                if block.weight[i] < min_weight {
                    continue;
                }
                let local = [i % BLOCK_SIDE, (i / BLOCK_SIDE) % BLOCK_SIDE, i / (BLOCK_SIDE * BLOCK_SIDE)];
                let t = block.tsdf[i];
                let nb = Self::neighbours(block, &faces, i, local, min_weight);
                if !at_crossing(&nb, t) {
                    continue;
                }
                if let Some(n) = gradient(&nb, t) {
                    let [x, y, z] = local.map(|c| c as i64);
                    let v = [key[0] as i64 * s + x, key[1] as i64 * s + y, key[2] as i64 * s + z];
                    f(i, v, n);
                }
            }
        }
    }

    fn surface_of(&self, min_weight: f32, order: &[usize]) -> Surface {
        let trunc = self.config.truncation();
        let classes = self.config.num_classes;
        let scan = |&bi: &usize, out: &mut Surface| {
            let block = &self.blocks[bi];
            self.scan_block(bi, min_weight, &ALL_VOXELS, |i, v, n| {
                let t = block.tsdf[i];
                let c = block.color[i];
                out.voxels.push(v);
                out.centers.push(self.voxel_center(v));
                out.normals.push(n);
                out.sdf.push(t * trunc);
                out.colors.push([c[0].round() as u8, c[1].round() as u8, c[2].round() as u8]);
                out.weights.push(block.weight[i]);
                match block.labels.as_ref().and_then(|l| l.get(i, classes)) {
                    Some((p, n)) => {
                        out.labels.push(argmax(p));
                        out.probs.extend_from_slice(p);
                        out.observations.push(n);
                    }
                    None => {
                        out.labels.push(0);
                        out.probs.extend(std::iter::repeat_n(1.0 / classes as f32, classes));
                        out.observations.push(0);
                    }
                }
            })
        };
        gather(order, scan, |all, p| {
            all.voxels.extend(p.voxels);
            all.centers.extend(p.centers);
            all.normals.extend(p.normals);
            all.sdf.extend(p.sdf);
            all.colors.extend(p.colors);
            all.weights.extend(p.weights);
            all.labels.extend(p.labels);
            all.probs.extend(p.probs);
            all.observations.extend(p.observations);
        })
    }

    /// TSDF values of the six face neighbours of voxel `i` (at `local`) of `block`,
    /// ordered -x, +x, -y, +y, -z, +z, with a bit set in `seen` for each observed one.
    /// `faces` are the blocks across the block's faces, in the same order.
    #[inline]
    fn neighbours(
        block: &Block,
        faces: &[Option<&Block>; 6],
        i: usize,
        local: [usize; 3],
        min_weight: f32,
    ) -> Neighbours {
        const S: usize = BLOCK_SIDE;
        // Per face: the index step within the block, and whether the voxel lies on that
        // face (then the neighbour is the mirrored voxel of the block across it).
        const STEP: [usize; 3] = [1, S, S * S];
        let mut nb = Neighbours { tsdf: [0.0; 6], seen: 0 };
        for axis in 0..3 {
            let (c, step) = (local[axis], STEP[axis]);
            let wrap = (S - 1) * step;
            // -axis, then +axis.
            let sides = [(c == 0, i.wrapping_sub(step), i + wrap), (c == S - 1, i + step, i.wrapping_sub(wrap))];
            for (j, (across, inside, mirrored)) in sides.into_iter().enumerate() {
                let (b, k) = if across { (faces[2 * axis + j], mirrored) } else { (Some(block), inside) };
                if let Some(b) = b {
                    if b.weight[k] >= min_weight {
                        nb.tsdf[2 * axis + j] = b.tsdf[k];
                        nb.seen |= 1 << (2 * axis + j);
                    }
                }
            }
        }
        nb
    }
}

/// The weight a voxel needs to count as observed, given the caller's `min_weight`: some
/// weight always. (At `min_weight` 0 a voxel never measured, whose distance is the initial
/// +1, made a crossing with each negative voxel beside it: 12 % more surface voxels on a
/// synthetic room.)
#[inline]
fn observed(min_weight: f32) -> f32 {
    min_weight.max(f32::MIN_POSITIVE)
}

/// The six face neighbours of a voxel: TSDF values (-x, +x, -y, +y, -z, +z) and a bit
/// per observed one.
struct Neighbours {
    tsdf: [f32; 6],
    seen: u8,
}

impl Neighbours {
    fn get(&self, face: usize) -> Option<f32> {
        (self.seen & (1 << face) != 0).then_some(self.tsdf[face])
    }
}

/// Runs `scan` on the blocks `order` in parallel, appending in that order: each task
/// fills one part over a run of blocks (not one per block, which cost an allocation
/// for every block), then the parts are joined.
fn gather<B: Sync, T: Default + Send>(order: &[B], scan: impl Fn(&B, &mut T) + Sync, append: impl Fn(&mut T, T)) -> T {
    let parts: Vec<T> = order
        .par_iter()
        .with_min_len(64)
        .fold(T::default, |mut out, block| {
            scan(block, &mut out);
            out
        })
        .collect();
    let mut parts = parts.into_iter();
    let mut all = parts.next().unwrap_or_default();
    for p in parts {
        append(&mut all, p);
    }
    all
}

/// Whether a face neighbour has the other sign and is no closer to zero than `t`.
#[inline]
fn at_crossing(nb: &Neighbours, t: f32) -> bool {
    (0..6).any(|f| nb.seen & (1 << f) != 0 && (nb.tsdf[f] < 0.0) != (t < 0.0) && t.abs() <= nb.tsdf[f].abs())
}

/// Normalised TSDF gradient from the neighbours: central differences where both are
/// observed, one-sided where only one is.
#[inline]
fn gradient(nb: &Neighbours, t: f32) -> Option<[f32; 3]> {
    let mut g = [0.0f32; 3];
    for (axis, gi) in g.iter_mut().enumerate() {
        *gi = match (nb.get(2 * axis), nb.get(2 * axis + 1)) {
            (Some(a), Some(b)) => (b - a) / 2.0,
            (Some(a), None) => t - a,
            (None, Some(b)) => b - t,
            (None, None) => return None,
        };
    }
    let n = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt();
    (n > 1e-6).then(|| [g[0] / n, g[1] / n, g[2] / n])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::Intrinsics;
    use crate::map::MapConfig;
    use nalgebra::Isometry3;

    /// A wall 1 m in front of the camera, seen from the origin and then from 0.3 m to the side.
    fn two_views() -> (VoxelMap, u64) {
        let k = Intrinsics::scannet_like(80, 60);
        let mut map = VoxelMap::new(MapConfig::default()).unwrap();
        let depth: Vec<f32> = (0..80 * 60).map(|i| 1.0 + 0.003 * (i % 80) as f32).collect();
        map.integrate(&depth, None, &k, &Isometry3::identity()).unwrap();
        let before = map.revision();
        map.integrate(&depth, None, &k, &Isometry3::translation(0.3, 0.0, 0.0)).unwrap();
        (map, before)
    }

    #[test]
    fn changed_blocks_and_neighbours_are_the_allocated_blocks_across_a_face_of_a_change() {
        let (map, before) = two_views();
        let changed = map.changed_blocks(before);
        let mut want: Vec<super::super::BlockKey> = map
            .keys
            .iter()
            .copied()
            .filter(|k| changed.iter().any(|c| (0..3).map(|a| (k[a] - c[a]).abs()).sum::<i32>() <= 1))
            .collect();
        want.sort_unstable();
        let got = map.changed_blocks_and_neighbours(before);
        assert!(got.len() > changed.len() && changed.len() < map.block_count(), "{} {}", got.len(), changed.len());
        assert_eq!(got, want);
    }

    #[test]
    fn a_change_moves_the_surface_only_in_its_changed_region() {
        use crate::synthetic::{render, trajectory, Scene, SceneConfig};
        use std::collections::{HashMap, HashSet};
        let scene = Scene::generate(5, &SceneConfig::default());
        let k = Intrinsics::scannet_like(80, 60);
        let mut map = VoxelMap::new(MapConfig::default()).unwrap();
        let (mut kept, mut needed, mut outside, mut inside) = (0, 0, 0, 0);
        for pose in trajectory::walk(&scene, 60, &Default::default()).iter().step_by(6) {
            let all = map.keys.clone();
            let before: HashMap<_, _> = map.block_surfaces_in(0.0, &all).into_iter().collect();
            let revision = map.revision();
            let r = render::render(&scene, &k, pose);
            map.integrate(&r.depth, None, &k, pose).unwrap();
            let changed: HashSet<_> = map.changed_blocks(revision).into_iter().collect();
            let region: HashMap<_, _> = map.changed_region(revision).into_iter().collect();
            let ring: HashSet<_> = map.changed_blocks_and_neighbours(revision).into_iter().collect();
            assert_eq!(region.keys().copied().collect::<HashSet<_>>(), ring);
            for (key, now) in map.block_surfaces_in(0.0, &all) {
                let old = before.get(&key).cloned().unwrap_or_default();
                let Some(mask) = region.get(&key) else {
                    assert_eq!(now, old, "block {key:?} changed outside the ring");
                    kept += 1;
                    continue;
                };
                if !changed.contains(&key) && now != old {
                    needed += 1; // an unchanged block whose surface a neighbour's change moved
                }
                // Outside the block's mask nothing moved; the region read gives the rest.
                let selected = |p: &SurfacePoint| mask[p.index as usize / 64] & (1 << (p.index % 64)) != 0;
                let unselected = |ps: &[SurfacePoint]| ps.iter().filter(|p| !selected(p)).copied().collect::<Vec<_>>();
                assert_eq!(unselected(&now), unselected(&old), "block {key:?}");
                outside += unselected(&now).len();
                let region = map.block_surfaces_in_region(0.0, &[(key, *mask)]);
                assert_eq!((region.len(), region.key(0)), (1, key));
                let read = region.points(0);
                assert_eq!(read, now.iter().filter(|p| selected(p)).copied().collect::<Vec<_>>());
                inside += read.len();
            }
        }
        assert!(kept > 100 && needed > 0, "{kept} blocks kept, {needed} needed the ring");
        assert!(outside > 1000 && inside > 1000, "{outside} surface voxels outside the region, {inside} in it");
    }

    #[test]
    fn the_surface_is_the_crossing_rule_applied_voxel_by_voxel() {
        // A noisy synthetic room seen from a few poses; every allocated voxel is judged by
        // the rule through global lookups, inside blocks and on their faces alike.
        use crate::synthetic::{render, trajectory, Scene, SceneConfig};
        let scene = Scene::generate(3, &SceneConfig::default());
        let k = Intrinsics::scannet_like(80, 60);
        let mut map = VoxelMap::new(MapConfig::default()).unwrap();
        for pose in trajectory::walk(&scene, 40, &Default::default()).iter().step_by(8) {
            let r = render::render(&scene, &k, pose);
            map.integrate(&r.depth, None, &k, pose).unwrap();
        }
        let faces = [[-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, -1], [0, 0, 1]];
        for min_weight in [0.0, 2.0] {
            let measured = |v: [i64; 3]| map.voxel(v).filter(|&(_, w)| w > 0.0 && w >= min_weight).map(|(t, _)| t);
            let (mut want, mut normals) = (Vec::new(), std::collections::HashMap::new());
            for key in &map.keys {
                for i in 0..crate::map::BLOCK_VOXELS {
                    let v = VoxelMap::voxel_at(*key, i);
                    let Some(t) = measured(v) else { continue };
                    let nb: Vec<Option<f32>> =
                        faces.iter().map(|d| measured([v[0] + d[0], v[1] + d[1], v[2] + d[2]])).collect();
                    let crossing = nb.iter().flatten().any(|&u| (u < 0.0) != (t < 0.0) && t.abs() <= u.abs());
                    let g: Option<Vec<f32>> = (0..3)
                        .map(|a| match (nb[2 * a], nb[2 * a + 1]) {
                            (Some(lo), Some(hi)) => Some((hi - lo) / 2.0),
                            (Some(lo), None) => Some(t - lo),
                            (None, Some(hi)) => Some(hi - t),
                            (None, None) => None,
                        })
                        .collect();
                    let Some(g) = g else { continue };
                    let norm = g.iter().map(|x| x * x).sum::<f32>().sqrt();
                    if crossing && norm > 1e-6 && t.abs() < crate::map::MAX_SURFACE_TSDF {
                        want.push(v);
                        normals.insert(v, [g[0] / norm, g[1] / norm, g[2] / norm]);
                    }
                }
            }
            want.sort_unstable();
            let surface = map.surface(min_weight, 0);
            for (v, n) in surface.voxels.iter().zip(&surface.normals) {
                if let Some(m) = normals.get(v) {
                    assert!((0..3).all(|a| (n[a] - m[a]).abs() < 1e-6), "normal of {v:?}: {n:?}, by the rule {m:?}");
                }
            }
            let mut got = surface.voxels;
            got.sort_unstable();
            assert!(want.len() > 2000, "{} surface voxels", want.len());
            let extra: Vec<_> = got.iter().filter(|v| want.binary_search(v).is_err()).collect();
            let missing: Vec<_> = want.iter().filter(|v| got.binary_search(v).is_err()).collect();
            assert!(
                extra.is_empty() && missing.is_empty(),
                "min_weight {min_weight}: {} voxels not by the rule (e.g. {:?}), {} missing (e.g. {:?})",
                extra.len(),
                extra.first(),
                missing.len(),
                missing.first()
            );
        }
    }

    #[test]
    fn block_surfaces_are_the_surface_block_by_block() {
        let (map, before) = two_views();
        let blocks = map.changed_blocks_and_neighbours(before);
        let flat = map.surface_in(1.0, &blocks);
        let per_block = map.block_surfaces_in(1.0, &blocks);
        // Enough blocks for the parallel scan to read them in several parts, joined after.
        assert!(blocks.len() > 2 * 64, "{} blocks", blocks.len());
        assert_eq!(per_block.iter().map(|b| b.0).collect::<Vec<_>>(), blocks);
        let mut row = 0;
        for (key, points) in &per_block {
            for p in points {
                assert_eq!(VoxelMap::voxel_at(*key, p.index as usize), flat.voxels[row]);
                assert_eq!((p.center, p.normal), (flat.centers[row], flat.normals[row]));
                row += 1;
            }
        }
        assert!(row > 500 && row == flat.voxels.len(), "{row}");
    }
}
