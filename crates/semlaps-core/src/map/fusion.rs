//! Bayesian label fusion (as in SemanticFusion): every voxel near the observed surface
//! that a frame sees multiplies the frame's class probabilities at its pixel into its
//! own vector, which is then renormalised. Voxels never seen keep the uniform prior.

use rayon::prelude::*;

use super::{
    argmax, blocks_in_image_order, nearest_pixel, prefetch, Block, BlockKey, LabelStore, MapConfig, VoxelMap,
    BLOCK_SIDE, BLOCK_VOXELS,
};
use crate::camera::{Intrinsics, Pose};
use crate::{Error, Result};

/// Input probabilities are floored here so that one confident frame cannot make a class
/// impossible for good.
const INPUT_FLOOR: f32 = 1e-3;
/// Stored probabilities never fall below this (f32 would underflow to 0 and stick).
const STATE_FLOOR: f32 = 1e-30;
/// Pixels per sample when finding the blocks in view, as a fraction of the image width:
/// the blocks exist already, and a 16 cm block 4 m away still spans 23 of 640 pixels.
const FUSE_TOUCH_SAMPLES_ACROSS: usize = 80;

#[derive(Clone, Debug, Default)]
pub struct FuseUpdate {
    /// The map revision after this fusion.
    pub revision: u64,
    /// Voxels that received this frame's probabilities.
    pub voxels: usize,
    /// Blocks with at least one such voxel.
    pub blocks: Vec<BlockKey>,
}

/// The arguments of `VoxelMap::fuse_in`, as one value (see there).
#[derive(Clone, Copy)]
pub struct Fusion<'a> {
    pub probs: &'a ProbabilityImage<'a>,
    pub depth: &'a [f32],
    pub intrinsics: &'a Intrinsics,
    pub pose: &'a Pose,
    pub tolerance: f32,
    pub blocks: Option<&'a [BlockKey]>,
}

/// A frame's class probabilities: `classes` values per pixel, row-major.
pub struct ProbabilityImage<'a> {
    pub data: &'a [f32],
    pub width: usize,
    pub height: usize,
    pub classes: usize,
}

/// Partial sums in `bayes_update`: a float sum in one accumulator is a chain of
/// dependent adds that the compiler must not reorder, so it would not vectorise.
const LANES: usize = 8;

/// Multiplies `obs` (floored) into `prior` and renormalises. The ScanNet class count
/// takes a copy compiled for its length: unrolled, without bounds checks or remainder
/// loops, a fused voxel costs about 145 instructions instead of 220. Both sum in the
/// same order, so they give the same bits.
/// Returns the arg-max class of the result.
#[inline]
fn bayes_update(prior: &mut [f32], obs: &[f32]) -> u16 {
    const SCANNET_CLASSES: usize = 21;
    match (<&mut [f32; SCANNET_CLASSES]>::try_from(&mut *prior), obs.first_chunk::<SCANNET_CLASSES>()) {
        (Ok(prior), Some(obs)) => {
            bayes_update_fixed(prior, obs);
            argmax_fixed(prior)
        }
        _ => {
            bayes_update_any(prior, obs);
            argmax(prior)
        }
    }
}

// Indexed loops: with the length known they unroll into whole vectors; the iterator
// form (split, chunks, zip) compiled to 15 % more instructions per fused frame.
#[allow(clippy::needless_range_loop)]
#[inline]
fn bayes_update_fixed<const N: usize>(prior: &mut [f32; N], obs: &[f32; N]) {
    // Whole runs of LANES go to their lane, the rest to lane 0, as in `bayes_update_any`.
    let whole = N / LANES * LANES;
    let mut acc = [0f32; LANES];
    for run in 0..N / LANES {
        for j in 0..LANES {
            let i = run * LANES + j;
            prior[i] *= obs[i].max(INPUT_FLOOR);
            acc[j] += prior[i];
        }
    }
    for i in whole..N {
        prior[i] *= obs[i].max(INPUT_FLOOR);
        acc[0] += prior[i];
    }
    let inv = 1.0 / acc.iter().sum::<f32>();
    for p in prior.iter_mut() {
        *p = (*p * inv).max(STATE_FLOOR);
    }
}

/// `argmax` for a length known at compile time (up to 32): the maximum in lanes, then
/// the first position holding it from a bit mask, without a branch per class (a
/// mispredicted exit from the search took 30 ns per fused voxel).
#[allow(clippy::needless_range_loop)]
#[inline]
fn argmax_fixed<const N: usize>(p: &[f32; N]) -> u16 {
    const { assert!(N <= 32) };
    let mut lanes = [f32::NEG_INFINITY; LANES];
    for run in 0..N / LANES {
        for j in 0..LANES {
            let v = p[run * LANES + j];
            lanes[j] = if v > lanes[j] { v } else { lanes[j] };
        }
    }
    for i in N / LANES * LANES..N {
        lanes[0] = if p[i] > lanes[0] { p[i] } else { lanes[0] };
    }
    let max = lanes.iter().fold(f32::NEG_INFINITY, |m, &v| if v > m { v } else { m });
    let mut at = 0u32;
    for i in 0..N {
        at |= ((p[i] == max) as u32) << i;
    }
    at.trailing_zeros().min(N as u32 - 1) as u16
}

#[inline]
fn bayes_update_any(prior: &mut [f32], obs: &[f32]) {
    let obs = &obs[..prior.len()];
    let mut acc = [0f32; LANES];
    let mut p_chunks = prior.chunks_exact_mut(LANES);
    let mut o_chunks = obs.chunks_exact(LANES);
    for (p, o) in (&mut p_chunks).zip(&mut o_chunks) {
        for j in 0..LANES {
            p[j] *= o[j].max(INPUT_FLOOR);
            acc[j] += p[j];
        }
    }
    for (p, o) in p_chunks.into_remainder().iter_mut().zip(o_chunks.remainder()) {
        *p *= o.max(INPUT_FLOOR);
        acc[0] += *p;
    }
    let inv = 1.0 / acc.iter().sum::<f32>();
    for p in prior.iter_mut() {
        *p = (*p * inv).max(STATE_FLOOR);
    }
}

/// Blocks fused one after the other by a task, so that each can prefetch for the next.
const RUN_OF_BLOCKS: usize = 16;

/// A voxel in view: (voxel index, depth in the camera, depth pixel, probability pixel).
type Seen = (u16, f32, u32, u32);

/// What fusing one frame reads, shared by the blocks.
struct Frame<'a> {
    probs: &'a [f32],
    classes: usize,
    depth: &'a [f32],
    width: usize,
    height: usize,
    config: &'a MapConfig,
    tolerance: f32,
    /// World to camera.
    rot: nalgebra::Matrix3<f32>,
    tr: nalgebra::Vector3<f32>,
    /// fx, fy, cx, cy.
    focal: (f32, f32, f32, f32),
    voxel_size: f32,
    /// The probability pixel under each depth column, and the row offset under each depth row.
    prob_col: Vec<usize>,
    prob_row: Vec<usize>,
}

/// Requests the label slots of the voxels in a block's label band.
fn prefetch_label_slots(block: &Block) {
    if let Some(store) = &block.labels {
        for (run, &word) in block.label_band.iter().enumerate() {
            if word != 0 {
                // 64 slots of 2 bytes: two cache lines.
                prefetch(&store.slot[run * 64]);
                prefetch(&store.slot[run * 64 + 32]);
            }
        }
    }
}

impl Frame<'_> {
    /// The voxels of the block's label band (a mask integration keeps: reading the distance
    /// field was a quarter of fusion's time) that project into the image, as (voxel, depth
    /// in the camera, depth pixel, probability pixel), into `seen`. Requests the lines that
    /// fusing them will read, scattered and mostly cache misses (prefetch hints).
    #[inline]
    fn project(&self, key: BlockKey, block: &Block, seen: &mut Vec<Seen>) {
        let (c, w, h, vs) = (self.classes, self.width, self.height, self.voxel_size);
        let (fx, fy, cx, cy) = self.focal;
        let origin = key.map(|v| (v * BLOCK_SIDE as i32) as f32);
        let c0 = self.rot
            * nalgebra::Vector3::new((origin[0] + 0.5) * vs, (origin[1] + 0.5) * vs, (origin[2] + 0.5) * vs)
            + self.tr;
        let (ax, ay, az) = (self.rot.column(0) * vs, self.rot.column(1) * vs, self.rot.column(2) * vs);
        seen.clear();
        for (run, &word) in block.label_band.iter().enumerate() {
            let mut bits = word;
            while bits != 0 {
                let i = run * 64 + bits.trailing_zeros() as usize;
                bits &= bits - 1;
                let (x, y, z) = (i % BLOCK_SIDE, (i / BLOCK_SIDE) % BLOCK_SIDE, i / (BLOCK_SIDE * BLOCK_SIDE));
                // Camera coordinates stepped along the block's axes (no matrix product per voxel).
                let cam = c0 + ax * x as f32 + ay * y as f32 + az * z as f32;
                if cam.z <= 1e-6 {
                    continue;
                }
                let inv_z = 1.0 / cam.z;
                let (Some(u), Some(v)) =
                    (nearest_pixel(fx * cam.x * inv_z + cx, w), nearest_pixel(fy * cam.y * inv_z + cy, h))
                else {
                    continue;
                };
                let (di, px) = (v * w + u, self.prob_row[v] + self.prob_col[u]);
                prefetch(&self.depth[di]);
                prefetch(&self.probs[px * c]);
                prefetch(&self.probs[px * c + c - 1]);
                if let Some(store) = &block.labels {
                    let s = store.slot[i] as usize;
                    if s != LabelStore::NONE as usize {
                        prefetch(&store.probs[s * c]);
                        prefetch(&store.probs[s * c + c - 1]);
                    }
                }
                seen.push((i as u16, cam.z, di as u32, px as u32));
            }
        }
    }

    /// Fuses the frame into the voxels `project` found in `block` where the measured depth
    /// agrees; returns how many.
    #[inline]
    fn fuse_seen(&self, block: &mut Block, seen: &[Seen]) -> usize {
        let c = self.classes;
        let mut fused = 0;
        for &(vi, z, di, px) in seen.iter() {
            let d = self.depth[di as usize];
            if !self.config.valid_depth(d) || (d - z).abs() > self.tolerance {
                continue;
            }
            let (vi, px) = (vi as usize, px as usize);
            let store = block.labels.get_or_insert_with(LabelStore::new);
            if store.slot[vi] == LabelStore::NONE {
                store.slot[vi] = store.observations.len() as u16;
                store.observations.push(0);
                store.class.push(0);
                store.probs.extend(std::iter::repeat_n(1.0 / c as f32, c));
            }
            let s = store.slot[vi] as usize;
            // num_classes <= 256: a class fits a byte.
            store.class[s] =
                bayes_update(&mut store.probs[s * c..(s + 1) * c], &self.probs[px * c..(px + 1) * c]) as u8;
            store.observations[s] += 1;
            fused += 1;
        }
        fused
    }
}

impl VoxelMap {
    /// Fuses `probs` (possibly at a lower resolution than depth, same field of view) into
    /// the voxels that `depth` (metres, seen with `k` from `pose`) shows: a voxel is seen
    /// when it projects inside the image and its depth is within `tolerance` metres of the
    /// measurement. On error the map is unchanged.
    pub fn fuse(
        &mut self,
        probs: &ProbabilityImage,
        depth: &[f32],
        k: &Intrinsics,
        pose: &Pose,
        tolerance: f32,
    ) -> Result<FuseUpdate> {
        self.fuse_in(probs, depth, k, pose, tolerance, None)
    }

    /// `fuse`, looking for the voxels only in `blocks` when given: the blocks that
    /// integrating the same frame changed (its `Update::blocks`) hold every voxel the
    /// frame can label, and passing them spares finding the blocks in view again. Keys
    /// of blocks the map does not hold are skipped.
    pub fn fuse_in(
        &mut self,
        probs: &ProbabilityImage,
        depth: &[f32],
        k: &Intrinsics,
        pose: &Pose,
        tolerance: f32,
        blocks: Option<&[BlockKey]>,
    ) -> Result<FuseUpdate> {
        let fusion = Fusion { probs, depth, intrinsics: k, pose, tolerance, blocks };
        self.check_fusion(&fusion)?;
        Ok(self.fuse_checked(&fusion))
    }

    /// The checks of `fuse_in`: whether it would refuse these inputs (changing nothing).
    pub fn check_fusion(&self, fusion: &Fusion) -> Result<()> {
        let Fusion { probs, depth, intrinsics: k, tolerance, .. } = *fusion;
        k.validate()?;
        let c = self.config.num_classes;
        let (w, h) = (k.width, k.height);
        if probs.classes != c {
            return Err(Error::invalid(format!("probabilities have {} classes, the map has {c}", probs.classes)));
        }
        if probs.width == 0 || probs.height == 0 || probs.data.len() != probs.width * probs.height * c {
            return Err(Error::invalid(format!(
                "probability image holds {} values, expected {}x{}x{c}",
                probs.data.len(),
                probs.height,
                probs.width
            )));
        }
        // One vectorisable pass (NaN fails both comparisons); find the culprit only on failure.
        if !probs.data.iter().fold(true, |ok, &v| ok & (0.0..=f32::MAX).contains(&v)) {
            let bad = probs.data.iter().find(|v| !(v.is_finite() && **v >= 0.0)).expect("a bad value");
            return Err(Error::invalid(format!("probabilities must be finite and non-negative, found {bad}")));
        }
        if depth.len() != w * h {
            return Err(Error::invalid(format!("depth has {} values, expected {w}x{h}", depth.len())));
        }
        if !(tolerance.is_finite() && tolerance > 0.0) {
            return Err(Error::invalid(format!("tolerance must be positive, got {tolerance}")));
        }
        let (dmin, dmax) = (self.config.min_depth, self.config.max_depth);
        let valid = |d: f32| self.config.valid_depth(d);

        if !depth.iter().any(|&d| valid(d)) {
            return Err(Error::invalid(format!("depth frame has no valid pixel in [{dmin}, {dmax}] m")));
        }
        Ok(())
    }

    /// `fuse_in` on inputs that passed `check_fusion`.
    pub(crate) fn fuse_checked(&mut self, fusion: &Fusion) -> FuseUpdate {
        let Fusion { probs, depth, intrinsics: k, pose, tolerance, blocks } = *fusion;
        let c = self.config.num_classes;
        let (w, h) = (k.width, k.height);
        let valid = |d: f32| self.config.valid_depth(d);
        let in_view;
        let keys = match blocks {
            Some(b) => b,
            None => {
                in_view = self.touched_blocks(depth, k, pose, &valid, (w / FUSE_TOUCH_SAMPLES_ACROSS).max(1));
                &in_view
            }
        };
        let candidates: Vec<usize> = keys.iter().filter_map(|key| self.index.get(key).map(|&i| i as usize)).collect();
        let mut selected = vec![false; self.blocks.len()];
        for &i in &candidates {
            selected[i] = true;
        }

        self.revision += 1;
        let revision = self.revision;
        let world_to_cam = pose.inverse();
        // The probability pixel under each depth pixel (pixel centres at integers), as a
        // row offset plus a column.
        let scaled = |i: usize, from: usize, to: usize| {
            nearest_pixel((i as f32 + 0.5) * to as f32 / from as f32 - 0.5, to).unwrap_or(to - 1)
        };
        let frame = Frame {
            probs: probs.data,
            classes: c,
            depth,
            width: w,
            height: h,
            config: &self.config,
            tolerance,
            rot: world_to_cam.rotation.to_rotation_matrix().into_inner().cast::<f32>(),
            tr: world_to_cam.translation.vector.cast::<f32>(),
            focal: (k.fx as f32, k.fy as f32, k.cx as f32, k.cy as f32),
            voxel_size: self.config.voxel_size,
            prob_col: (0..w).map(|u| scaled(u, w, probs.width)).collect(),
            prob_row: (0..h).map(|v| scaled(v, h, probs.height) * probs.width).collect(),
        };
        let mut ordered =
            blocks_in_image_order(&mut self.blocks, &self.keys, &selected, frame.voxel_size, &world_to_cam, k);
        let keys = &self.keys;
        let results: Vec<(usize, usize)> = ordered
            .par_chunks_mut(RUN_OF_BLOCKS)
            // Per-task scratch: the band voxels of a block that project into the image.
            .map_init(
                || Vec::with_capacity(BLOCK_VOXELS),
                |seen, run| {
                    // Each block's first reads (its masks, then its label slots) are cache
                    // misses: they are requested ahead, the slots one block ahead.
                    for (_, block) in run.iter() {
                        prefetch(&block.label_band);
                        prefetch(&block.labels);
                    }
                    let mut out = Vec::with_capacity(run.len());
                    for j in 0..run.len() {
                        if let Some((_, next)) = run.get(j + 1) {
                            prefetch_label_slots(next);
                        }
                        let (i, block) = &mut run[j];
                        frame.project(keys[*i], block, seen);
                        let fused = frame.fuse_seen(block, seen);
                        if fused > 0 {
                            out.push((*i, fused));
                        }
                    }
                    out
                },
            )
            .flatten_iter()
            .collect();
        for &(i, _) in &results {
            self.revisions[i] = revision;
        }
        FuseUpdate {
            revision,
            voxels: results.iter().map(|r| r.1).sum(),
            blocks: results.into_iter().map(|r| self.keys[r.0]).collect(),
        }
    }

    /// Fused probabilities of voxel `v` (the uniform prior if never labelled) and its
    /// observation count.
    pub fn voxel_probabilities(&self, v: [i64; 3]) -> (Vec<f32>, u32) {
        let c = self.config.num_classes;
        let (key, i) = Self::locate(v);
        match self.block(&key).and_then(|b| b.labels.as_ref()).and_then(|l| l.get(i, c)) {
            Some((p, n)) => (p.to_vec(), n),
            None => (vec![1.0 / c as f32; c], 0),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::map::MapConfig;
    use nalgebra::Isometry3;

    fn wall(k: &Intrinsics) -> Vec<f32> {
        vec![1.0; k.width * k.height]
    }

    fn one_hot(w: usize, h: usize, c: usize, class: usize) -> Vec<f32> {
        let mut v = vec![0.0; w * h * c];
        for px in 0..w * h {
            v[px * c + class] = 1.0;
        }
        v
    }

    #[test]
    fn the_21_class_update_gives_the_bits_of_the_general_one() {
        use rand::{RngExt, SeedableRng};
        let mut rng = rand_pcg::Pcg64::seed_from_u64(21);
        for _ in 0..2000 {
            // Observations both above and below the input floor, priors down to the state floor.
            let obs: Vec<f32> = (0..21).map(|_| rng.random_range(0.0f32..1.0).powi(4)).collect();
            let prior: Vec<f32> = (0..21).map(|_| rng.random_range(0.0f32..1.0).powi(8).max(STATE_FLOOR)).collect();
            let (mut fixed, mut any) = (prior.clone(), prior);
            let class = bayes_update(&mut fixed, &obs);
            bayes_update_any(&mut any, &obs);
            // The fixed-length arg-max is the general one, ties (to the first) included.
            assert_eq!(class, argmax(&any));
            let mut tied = any.clone();
            tied[17] = tied[argmax(&any) as usize];
            let first = (argmax(&any) as usize).min(17);
            assert_eq!(argmax_fixed::<21>(tied.as_slice().try_into().unwrap()) as usize, first);
            assert_eq!(argmax(&tied) as usize, first);
            assert_eq!(
                fixed.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                any.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
            );
            let sum: f32 = fixed.iter().sum();
            assert!((sum - 1.0).abs() < 1e-5, "{sum}");
        }
    }

    #[test]
    fn repeated_evidence_accumulates_and_majority_wins() {
        let k = Intrinsics::scannet_like(40, 30);
        let pose = Isometry3::identity();
        let cfg = MapConfig { num_classes: 3, ..MapConfig::default() };
        let mut map = VoxelMap::new(cfg).unwrap();
        map.integrate(&wall(&k), None, &k, &pose).unwrap();
        // Probabilities at half resolution: fusion maps pixels across resolutions.
        let soft: Vec<f32> = (0..20 * 15).flat_map(|_| [0.2f32, 0.5, 0.3]).collect();
        let img = ProbabilityImage { data: &soft, width: 20, height: 15, classes: 3 };
        let up = map.fuse(&img, &wall(&k), &k, &pose, 0.05).unwrap();
        assert!(up.voxels > 0 && !up.blocks.is_empty());
        // The voxel on the optical axis at the wall (z = 0.99 m).
        let v = [0, 0, 49];
        let (p, n) = map.voxel_probabilities(v);
        assert_eq!(n, 1);
        for (a, b) in p.iter().zip([0.2, 0.5, 0.3]) {
            assert!((a - b).abs() < 1e-6);
        }
        map.fuse(&img, &wall(&k), &k, &pose, 0.05).unwrap();
        let (p, n) = map.voxel_probabilities(v);
        let expected = [0.04f32, 0.25, 0.09].map(|x| x / 0.38);
        assert_eq!(n, 2);
        for (a, b) in p.iter().zip(expected) {
            assert!((a - b).abs() < 1e-6, "{p:?}");
        }
        // Two frames saying class 0 against one saying 2: class 0 wins.
        let mut map = VoxelMap::new(MapConfig { num_classes: 3, ..MapConfig::default() }).unwrap();
        map.integrate(&wall(&k), None, &k, &pose).unwrap();
        for class in [0, 2, 0] {
            let d = one_hot(40, 30, 3, class);
            map.fuse(&ProbabilityImage { data: &d, width: 40, height: 30, classes: 3 }, &wall(&k), &k, &pose, 0.05)
                .unwrap();
        }
        let (p, n) = map.voxel_probabilities(v);
        assert_eq!(n, 3);
        assert!(p[0] > 0.99 && p[2] < 0.01, "{p:?}");
        // Never-seen voxels keep the uniform prior.
        assert_eq!(map.voxel_probabilities([100, 100, 100]), (vec![1.0 / 3.0; 3], 0));
    }

    #[test]
    fn voxel_masks_follow_the_distance_field_and_survive_a_reload() {
        // A slanted, bumpy wall seen from a few poses: voxels enter and leave the band.
        let k = Intrinsics::scannet_like(80, 60);
        let mut map = VoxelMap::new(MapConfig::default()).unwrap();
        for step in 0..4 {
            let depth: Vec<f32> =
                (0..80 * 60).map(|i| 1.0 + 0.01 * (i % 80) as f32 + 0.03 * ((i / 80 + step) % 7) as f32).collect();
            let pose = Isometry3::translation(0.02 * step as f64, 0.0, -0.05 * step as f64);
            map.integrate(&depth, None, &k, &pose).unwrap();
        }
        let band = map.config().label_band();
        let mask = |b: &crate::map::Block, limit: f32, inclusive: bool| {
            let mut bits = [0u64; BLOCK_VOXELS / 64];
            for i in 0..BLOCK_VOXELS {
                let t = b.tsdf[i].abs();
                if b.weight[i] > 0.0 && if inclusive { t <= limit } else { t < limit } {
                    bits[i / 64] |= 1 << (i % 64);
                }
            }
            bits
        };
        let expected = |b: &crate::map::Block| mask(b, band, true);
        let near = |b: &crate::map::Block| mask(b, crate::map::MAX_SURFACE_TSDF, false);
        let (mut set, mut clear) = (0, 0);
        for b in &map.blocks {
            assert_eq!(b.label_band, expected(b));
            assert_eq!(b.near_surface, near(b));
            set += b.label_band.iter().map(|w| w.count_ones()).sum::<u32>();
            clear += b.weight.iter().filter(|&&w| w > 0.0).count() as u32;
        }
        assert!(set > 0 && (set as f32) < clear as f32 * 0.8, "{set} of {clear} observed voxels in the band");
        let loaded = crate::map::persist::decode(&crate::map::persist::encode(&map)).unwrap();
        assert!(loaded.blocks.iter().all(|b| b.label_band == expected(b) && b.near_surface == near(b)));
    }

    #[test]
    fn occluded_voxels_are_not_labelled_and_bad_input_changes_nothing() {
        let k = Intrinsics::scannet_like(40, 30);
        let pose = Isometry3::identity();
        let mut map = VoxelMap::new(MapConfig::default()).unwrap();
        map.integrate(&wall(&k), None, &k, &pose).unwrap();
        let rev = map.revision();
        let probs = one_hot(40, 30, 21, 5);
        let img = ProbabilityImage { data: &probs, width: 40, height: 30, classes: 21 };
        // A closer object now hides the wall: no wall voxel is within tolerance.
        let near = vec![0.5; 40 * 30];
        let up = map.fuse(&img, &near, &k, &pose, 0.05).unwrap();
        assert_eq!(up.voxels, 0);
        assert_eq!(map.voxel_probabilities([0, 0, 49]).1, 0);
        let bad = ProbabilityImage { data: &probs, width: 40, height: 30, classes: 3 };
        assert!(map.fuse(&bad, &wall(&k), &k, &pose, 0.05).unwrap_err().to_string().contains("21"));
        let mut nan = probs.clone();
        nan[7] = f32::NAN;
        let img = ProbabilityImage { data: &nan, width: 40, height: 30, classes: 21 };
        assert!(map.fuse(&img, &wall(&k), &k, &pose, 0.05).is_err());
        let short = ProbabilityImage { data: &probs[..100], width: 40, height: 30, classes: 21 };
        assert!(map.fuse(&short, &wall(&k), &k, &pose, 0.05).is_err());
        let img = ProbabilityImage { data: &probs, width: 40, height: 30, classes: 21 };
        let err = map.fuse(&img, &vec![0.0; 40 * 30], &k, &pose, 0.05).unwrap_err().to_string();
        assert!(err.contains("no valid pixel"), "{err}");
        assert_eq!(map.revision(), rev + 1, "only the valid call counted");
    }

    #[test]
    fn fusing_in_the_blocks_integration_changed_labels_what_fusion_finds_itself() {
        use crate::synthetic::{render, trajectory, Scene, SceneConfig};
        let scene = Scene::generate(7, &SceneConfig::default());
        let k = Intrinsics::scannet_like(160, 120);
        let poses = trajectory::walk(&scene, 40, &Default::default());
        let (mut searched, mut hinted) =
            (VoxelMap::new(MapConfig::default()).unwrap(), VoxelMap::new(MapConfig::default()).unwrap());
        for (f, pose) in poses.iter().enumerate().step_by(10) {
            let r = render::render(&scene, &k, pose);
            let probs: Vec<f32> = (0..160 * 120 * 21).map(|i| ((i * 7 + f) % 19) as f32 + 0.5).collect();
            let img = ProbabilityImage { data: &probs, width: 160, height: 120, classes: 21 };
            searched.integrate(&r.depth, Some(&r.color), &k, pose).unwrap();
            let a = searched.fuse(&img, &r.depth, &k, pose, 0.05).unwrap();
            let up = hinted.integrate(&r.depth, Some(&r.color), &k, pose).unwrap();
            let b = hinted.fuse_in(&img, &r.depth, &k, pose, 0.05, Some(&up.blocks)).unwrap();
            assert!(a.voxels > 1000 && b.voxels >= a.voxels && b.voxels <= a.voxels + a.voxels / 100);
        }
        let (sa, sb) = (searched.surface(0.0, 0), hinted.surface(0.0, 0));
        assert_eq!(sa.voxels, sb.voxels);
        // The blocks in view were found by sampling the depth image: a few voxels at their
        // edges get labels only with the hint. Every other voxel is labelled the same.
        let mut more = 0;
        for i in 0..sa.voxels.len() {
            let (p, q) = (&sa.probs[i * 21..(i + 1) * 21], &sb.probs[i * 21..(i + 1) * 21]);
            assert!(sb.observations[i] >= sa.observations[i]);
            if sb.observations[i] > sa.observations[i] {
                more += 1;
            } else {
                assert_eq!(p, q);
            }
        }
        assert!(more * 100 < sa.voxels.len(), "{more} of {} surface voxels", sa.voxels.len());
        // Each labelled voxel's class is the arg-max of its probabilities (mixed evidence:
        // the class changes from frame to frame).
        let mut labelled = 0;
        for b in &hinted.blocks {
            let Some(store) = &b.labels else { continue };
            for i in 0..BLOCK_VOXELS {
                if let Some((p, _)) = store.get(i, 21) {
                    assert_eq!(store.class_of(i), Some(argmax(p) as u8));
                    labelled += 1;
                } else {
                    assert_eq!(store.class_of(i), None);
                }
            }
        }
        assert!(labelled > 1000, "{labelled}");
    }
}
