//! Projective TSDF integration of one depth frame.

use rayon::prelude::*;
use rustc_hash::FxHashSet;

use super::{
    blocks_in_image_order, has_avx2_fma, prefetch, voxel_index, Block, BlockKey, MapConfig, VoxelMap, BLOCK_SIDE,
    BLOCK_VOXELS,
};
use crate::camera::{Intrinsics, Pose};
use crate::{Error, Result};

/// What one integration changed.
#[derive(Clone, Debug, Default)]
pub struct Update {
    /// The map revision after this update.
    pub revision: u64,
    /// Blocks whose voxels changed, newly allocated ones included.
    pub blocks: Vec<BlockKey>,
    /// How many of them were allocated by this frame.
    pub allocated: usize,
}

/// Neighbouring rays cast to find the blocks a frame touches are at most this many
/// blocks apart at the frame's farthest depth: at 640 px (fx 578) and 0.02 m voxels,
/// every 2nd pixel when it is 8 m, every 5th when 4 m; at 320 px, every pixel and every 2nd.
const TOUCH_SPACING_BLOCKS: f64 = 0.25;

/// Pixels between those rays, across and down.
fn touch_stride(k: &Intrinsics, farthest: f32, block_size: f64) -> usize {
    let pixels = TOUCH_SPACING_BLOCKS * block_size * k.fx.min(k.fy) / farthest as f64;
    (pixels.floor() as usize).max(1)
}

/// floor() as a cast: the libm call showed up in profiles.
#[inline]
fn fast_floor(x: f64) -> i32 {
    let i = x as i32;
    if (i as f64) > x {
        i - 1
    } else {
        i
    }
}

/// The farthest depth in [dmin, dmax] (at least 1 mm), 16 lanes at a time: a plain
/// fold is one long dependency chain that does not vectorise.
fn farthest_valid(depth: &[f32], dmin: f32, dmax: f32) -> f32 {
    let mut lanes = [1e-3f32; 16];
    let chunks = depth.chunks_exact(16);
    let rest = chunks.remainder();
    for chunk in chunks {
        for (far, &d) in lanes.iter_mut().zip(chunk) {
            // NaN fails both comparisons.
            let d = if d >= dmin && d <= dmax { d } else { 0.0 };
            *far = if d > *far { d } else { *far };
        }
    }
    rest.iter().chain(&lanes).fold(1e-3, |far, &d| if d >= dmin && d <= dmax && d > far { d } else { far })
}

/// What integrating one frame reads, shared by the blocks.
struct DepthFrame<'a> {
    depth: &'a [f32],
    color: Option<&'a [u8]>,
    width: usize,
    height: usize,
    config: &'a MapConfig,
    /// World to camera.
    rot: nalgebra::Matrix3<f32>,
    tr: nalgebra::Vector3<f32>,
    /// fx, fy, cx, cy.
    focal: (f32, f32, f32, f32),
}

impl DepthFrame<'_> {
    /// Integrates the frame into `block` (at `key`); whether any voxel changed.
    #[inline(always)]
    fn update_block(&self, key: BlockKey, block: &mut Block) -> bool {
        let (depth, color, w, h) = (self.depth, self.color, self.width, self.height);
        let cfg = self.config;
        let (trunc, vs) = (cfg.truncation(), cfg.voxel_size);
        let inv_trunc = 1.0 / trunc;
        let (rot, tr) = (&self.rot, &self.tr);
        let (fx, fy, cx, cy) = self.focal;
        let (max_weight, label_band) = (cfg.max_weight, cfg.label_band());
        let valid = |d: f32| cfg.valid_depth(d);
        let origin = [key[0] as f32, key[1] as f32, key[2] as f32].map(|c| c * BLOCK_SIDE as f32);
        let c0 =
            rot * nalgebra::Vector3::new((origin[0] + 0.5) * vs, (origin[1] + 0.5) * vs, (origin[2] + 0.5) * vs) + tr;
        let (ax, ay, az) = (rot.column(0) * vs, rot.column(1) * vs, rot.column(2) * vs);
        let mut any = false;
        let (w_f, h_f) = (w as f32, h as f32);
        // All voxels projected first (rows of eight in one branch-free pass, which
        // vectorises), their depth and colour pixels prefetched, then the updates: those
        // reads are scattered over the image, and requested together they overlap.
        let mut cam_z = [0f32; BLOCK_VOXELS];
        let mut pix = [u32::MAX; BLOCK_VOXELS];
        for z in 0..BLOCK_SIDE {
            for y in 0..BLOCK_SIDE {
                // Camera coordinates stepped along the block's axes (no matrix product per voxel).
                let row = c0 + ay * y as f32 + az * z as f32;
                let base = voxel_index(0, y, z);
                for x in 0..BLOCK_SIDE {
                    let c = row + ax * x as f32;
                    let iz = 1.0 / c.z;
                    let u = fx * c.x * iz + cx + 0.5;
                    let v = fy * c.y * iz + cy + 0.5;
                    let inside = c.z > 1e-6 && u >= 0.0 && u < w_f && v >= 0.0 && v < h_f;
                    cam_z[base + x] = c.z;
                    let p = (v as u32).wrapping_mul(w as u32).wrapping_add(u as u32);
                    pix[base + x] = if inside { p } else { u32::MAX };
                }
            }
        }
        for &p in &pix {
            if p != u32::MAX {
                prefetch(&depth[p as usize]);
                if let Some(col) = color {
                    prefetch(&col[3 * p as usize]);
                }
            }
        }
        for vi in 0..BLOCK_VOXELS {
            if pix[vi] == u32::MAX {
                continue;
            }
            let pix = pix[vi] as usize;
            let d = depth[pix];
            if !valid(d) {
                continue;
            }
            let sdf = d - cam_z[vi];
            if sdf < -trunc {
                continue; // behind the surface: unknown
            }
            let tsdf = (sdf * inv_trunc).min(1.0);
            let w_old = block.weight[vi];
            let w_new = (w_old + 1.0).min(max_weight);
            let inv = 1.0 / (w_old + 1.0);
            let fused = (block.tsdf[vi] * w_old + tsdf) * inv;
            block.tsdf[vi] = fused;
            block.set_masks(vi, fused, label_band);
            if let Some(col) = color {
                if sdf < trunc {
                    let rgb = &col[3 * pix..3 * pix + 3];
                    for (acc, &c) in block.color[vi].iter_mut().zip(rgb) {
                        *acc = (*acc * w_old + c as f32) * inv;
                    }
                }
            }
            block.weight[vi] = w_new;
            any = true;
        }
        any
    }

    /// `update_block` built for AVX2 and FMA (the same arithmetic: nothing is fused).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fn update_block_avx2(&self, key: BlockKey, block: &mut Block) -> bool {
        self.update_block(key, block)
    }

    fn update(&self, key: BlockKey, block: &mut Block, avx2: bool) -> bool {
        #[cfg(target_arch = "x86_64")]
        if avx2 {
            // SAFETY: the CPU has AVX2 and FMA (`has_avx2_fma`).
            return unsafe { self.update_block_avx2(key, block) };
        }
        let _ = avx2;
        self.update_block(key, block)
    }
}

impl VoxelMap {
    /// Fuses `depth` (metres, row-major, 0 = invalid) and optional `color` (RGB bytes, same
    /// size) seen with intrinsics `k` from camera-to-world `pose`. On error the map is unchanged.
    pub fn integrate(&mut self, depth: &[f32], color: Option<&[u8]>, k: &Intrinsics, pose: &Pose) -> Result<Update> {
        k.validate()?;
        let (w, h) = (k.width, k.height);
        if depth.len() != w * h {
            return Err(Error::invalid(format!("depth has {} values, expected {w}x{h}", depth.len())));
        }
        if let Some(c) = color {
            if c.len() != 3 * w * h {
                return Err(Error::invalid(format!("colour has {} values, expected {w}x{h}x3", c.len())));
            }
        }
        let (dmin, dmax) = (self.config.min_depth, self.config.max_depth);
        let valid = |d: f32| self.config.valid_depth(d);
        if !depth.iter().any(|&d| valid(d)) {
            return Err(Error::invalid(format!("depth frame has no valid pixel in [{dmin}, {dmax}] m")));
        }
        let farthest = farthest_valid(depth, dmin, dmax);

        // 1. Blocks the truncation band touches, gathered per row band in parallel.
        let block_size = self.config.voxel_size as f64 * BLOCK_SIDE as f64;
        let touched = self.touched_blocks(depth, k, pose, &valid, touch_stride(k, farthest, block_size));
        let new: Vec<BlockKey> = touched.iter().filter(|key| !self.index.contains_key(*key)).copied().collect();
        if self.blocks.len() + new.len() > self.config.max_blocks {
            return Err(Error::invalid(format!(
                "integrating this frame needs {} blocks, over the map's limit of {} (max_blocks)",
                self.blocks.len() + new.len(),
                self.config.max_blocks
            )));
        }
        for key in &new {
            self.push_block(*key, Block::new(), 0);
        }
        let mut selected = vec![false; self.blocks.len()];
        for key in &touched {
            selected[self.index[key] as usize] = true;
        }

        // 2. Update the voxels of those blocks, in parallel over blocks.
        self.frames += 1;
        self.revision += 1;
        let revision = self.revision;
        let world_to_cam = pose.inverse();
        let frame = DepthFrame {
            depth,
            color,
            width: w,
            height: h,
            config: &self.config,
            rot: world_to_cam.rotation.to_rotation_matrix().into_inner().cast::<f32>(),
            tr: world_to_cam.translation.vector.cast::<f32>(),
            focal: (k.fx as f32, k.fy as f32, k.cx as f32, k.cy as f32),
        };
        let avx2 = has_avx2_fma();
        let ordered =
            blocks_in_image_order(&mut self.blocks, &self.keys, &selected, self.config.voxel_size, &world_to_cam, k);
        let keys = &self.keys;
        let changed: Vec<usize> =
            ordered.into_par_iter().filter_map(|(i, block)| frame.update(keys[i], block, avx2).then_some(i)).collect();
        for &i in &changed {
            self.revisions[i] = revision;
        }
        Ok(Update { revision, blocks: changed.into_iter().map(|i| self.keys[i]).collect(), allocated: new.len() })
    }

    pub(super) fn touched_blocks(
        &self,
        depth: &[f32],
        k: &Intrinsics,
        pose: &Pose,
        valid: &(impl Fn(f32) -> bool + Sync),
        stride: usize,
    ) -> Vec<BlockKey> {
        let (w, h) = (k.width, k.height);
        let trunc = self.config.truncation() as f64;
        let block_size = self.config.voxel_size as f64 * BLOCK_SIDE as f64;
        // Samples along each ray through the band, at most half a block apart.
        let steps = ((2.0 * trunc / (0.5 * block_size)).ceil() as usize).max(2);
        let rows: Vec<usize> = (0..h).step_by(stride).collect();
        // Rays are cast in the world frame and in block units: the origin, and per pixel a
        // direction stepped along the row (no matrix product per pixel).
        let inv_block = 1.0 / block_size;
        let origin = pose.translation.vector * inv_block;
        let rot = pose.rotation.to_rotation_matrix().into_inner();
        let along_row = rot.column(0) * (stride as f64 / k.fx * inv_block);
        let offsets: Vec<f64> = (0..=steps).map(|s| -trunc + 2.0 * trunc * s as f64 / steps as f64).collect();
        let sets: Vec<FxHashSet<BlockKey>> = rows
            .par_chunks(8)
            .map(|chunk| {
                let mut set = FxHashSet::default();
                // Neighbouring pixels hit the same blocks: a small direct-mapped cache of
                // recent keys spares most hash-set inserts.
                let mut recent = [[i32::MIN; 3]; 64];
                for &y in chunk {
                    let row_start = rot * k.ray(0.0, y as f64) * inv_block;
                    for (i, x) in (0..w).step_by(stride).enumerate() {
                        let d = depth[y * w + x];
                        if !valid(d) {
                            continue;
                        }
                        let dir = row_start + along_row * i as f64;
                        for &offset in &offsets {
                            let t = d as f64 + offset;
                            if t <= 0.0 {
                                continue;
                            }
                            let p = origin + dir * t;
                            let key = [fast_floor(p.x), fast_floor(p.y), fast_floor(p.z)];
                            let slot = (key[0].wrapping_mul(73_856_093)
                                ^ key[1].wrapping_mul(19_349_663)
                                ^ key[2].wrapping_mul(83_492_791)) as usize
                                & 63;
                            if recent[slot] != key {
                                recent[slot] = key;
                                set.insert(key);
                            }
                        }
                    }
                }
                set
            })
            .collect();
        let mut all: FxHashSet<BlockKey> = FxHashSet::default();
        for s in sets {
            all.extend(s);
        }
        let mut out: Vec<BlockKey> = all.into_iter().collect();
        out.sort_unstable(); // deterministic allocation order
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::map::MapConfig;
    use nalgebra::{Isometry3, Vector3};

    /// A camera at the origin looking along +z at a wall z = 1 m.
    fn wall_frame(k: &Intrinsics) -> Vec<f32> {
        vec![1.0; k.width * k.height]
    }

    #[test]
    fn rays_that_find_blocks_are_spaced_by_the_farthest_valid_depth() {
        // 35 values: two chunks of 16 and a remainder; invalid values (NaN, out of range) do not count.
        let mut depth = vec![1.0f32; 35];
        depth[3] = f32::NAN;
        depth[20] = 9.5; // beyond max_depth
        depth[33] = 3.5; // in the remainder
        assert_eq!(farthest_valid(&depth, 0.1, 8.0), 3.5);
        depth[7] = 4.0;
        assert_eq!(farthest_valid(&depth, 0.1, 8.0), 4.0);
        assert_eq!(farthest_valid(&[0.0, f32::NAN], 0.1, 8.0), 1e-3);
        // A quarter of a 16 cm block at that depth: at 640 px (fx 577.87) every 5th pixel
        // at 4 m, every 2nd at 8 m; never less than every pixel.
        let k = Intrinsics::scannet_like(640, 480);
        assert_eq!(touch_stride(&k, 4.0, 0.16), 5);
        assert_eq!(touch_stride(&k, 8.0, 0.16), 2);
        assert_eq!(touch_stride(&k, 100.0, 0.16), 1);
    }

    #[test]
    fn fronto_parallel_wall_gives_exact_tsdf() {
        let k = Intrinsics::scannet_like(80, 60);
        let mut map = VoxelMap::new(MapConfig::default()).unwrap();
        let up = map.integrate(&wall_frame(&k), None, &k, &Isometry3::identity()).unwrap();
        assert!(!up.blocks.is_empty() && up.allocated == up.blocks.len());
        let vs = 0.02f32;
        let trunc = 0.08f32;
        // Voxel column on the optical axis: centres at z = (i + 0.5) * vs.
        let mut checked = 0;
        for iz in 40..60 {
            let z = (iz as f32 + 0.5) * vs;
            if let Some((tsdf, weight)) = map.voxel([0, 0, iz]) {
                let sdf = 1.0 - z;
                if sdf >= -trunc && weight > 0.0 {
                    assert!((tsdf - (sdf / trunc).min(1.0)).abs() < 1e-5, "z={z}: {tsdf}");
                    checked += 1;
                }
            }
        }
        assert!(checked >= 8, "{checked}");
        // Behind the wall, beyond the truncation band, nothing is known.
        assert!(map.voxel([0, 0, 56]).is_none_or(|(_, w)| w == 0.0));
    }

    #[test]
    fn bad_frames_leave_the_map_unchanged() {
        let k = Intrinsics::scannet_like(40, 30);
        let mut map = VoxelMap::new(MapConfig::default()).unwrap();
        let pose = Isometry3::translation(0.0, 0.0, 0.0);
        assert!(map.integrate(&vec![0.0; 1200], None, &k, &pose).unwrap_err().to_string().contains("no valid pixel"));
        assert!(map.integrate(&[1.0; 10], None, &k, &pose).is_err());
        assert!(map.integrate(&wall_frame(&k), Some(&[0; 5]), &k, &pose).is_err());
        let tiny = MapConfig { max_blocks: 3, ..MapConfig::default() };
        let mut small = VoxelMap::new(tiny).unwrap();
        assert!(small.integrate(&wall_frame(&k), None, &k, &pose).unwrap_err().to_string().contains("max_blocks"));
        assert_eq!((map.block_count(), map.frame_count(), small.block_count()), (0, 0, 0));
        let _ = Vector3::<f64>::zeros();
    }
}
