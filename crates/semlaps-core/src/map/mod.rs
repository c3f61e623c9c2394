//! The dense map: a hashed grid of 8x8x8-voxel blocks holding a truncated signed
//! distance field (TSDF), integration weights and colour, allocated where depth is seen.
//!
//! - [`VoxelMap::integrate`] fuses a depth (+ colour) frame projectively, in parallel
//!   over the blocks the frame's truncation band touches, and reports which blocks changed;
//! - [`VoxelMap::fuse`] multiplies per-pixel class probabilities into the voxels near
//!   the observed surface (Bayesian fusion, kept separate from integration);
//! - [`VoxelMap::surface`] lists the voxels at the zero crossing with normals from the
//!   TSDF gradient (across block borders), optionally only those changed since a revision;
//! - [`VoxelMap::mesh`] extracts a labelled triangle mesh, [`VoxelMap::transfer_labels`]
//!   gives labels to arbitrary points, and [`persist`] saves and loads the whole map.
//!
//! Every call that changes the map bumps its revision; blocks remember the revision that
//! last changed them, so later stages can work on what changed only.

mod fusion;
mod integrate;
mod mesh;
pub mod persist;
mod scores;
mod surface;
mod transfer;

use rustc_hash::FxHashMap;

pub use fusion::{FuseUpdate, Fusion, ProbabilityImage};
pub use integrate::Update;
pub(crate) use mesh::argmax;
pub use scores::{class_planes_to_pixels, upsampled_labels, Scores};
pub use surface::{BlockSurface, BlockSurfaces, Surface, SurfacePoint};

pub use transfer::Transfer;

use crate::{Error, Result};

/// Voxels along each side of a block.
pub const BLOCK_SIDE: usize = 8;
pub const BLOCK_VOXELS: usize = BLOCK_SIDE * BLOCK_SIDE * BLOCK_SIDE;

/// Integer coordinates of a block: block (i, j, k) spans voxels 8i..8i+7 etc.
pub type BlockKey = [i32; 3];

#[derive(Clone, Debug)]
pub struct MapConfig {
    /// Edge of a voxel in metres.
    pub voxel_size: f32,
    /// Truncation distance in voxels.
    pub truncation_voxels: f32,
    /// Integration weights stop growing here, so the map can still follow changes.
    pub max_weight: f32,
    /// Depth outside [min_depth, max_depth] metres is ignored.
    pub min_depth: f32,
    pub max_depth: f32,
    /// Allocating more blocks than this is refused (memory bound).
    pub max_blocks: usize,
    /// Length of the fused class-probability vectors (21: unlabelled + ScanNet-20).
    pub num_classes: usize,
}

impl Default for MapConfig {
    fn default() -> Self {
        MapConfig {
            voxel_size: 0.02,
            truncation_voxels: 4.0,
            max_weight: 100.0,
            min_depth: 0.1,
            max_depth: 8.0,
            max_blocks: 400_000,
            num_classes: 21,
        }
    }
}

impl MapConfig {
    pub fn truncation(&self) -> f32 {
        self.voxel_size * self.truncation_voxels
    }

    /// Whether a depth measurement (metres) lies in [min_depth, max_depth]; NaN and
    /// infinities do not.
    #[inline]
    pub fn valid_depth(&self, d: f32) -> bool {
        d.is_finite() && d >= self.min_depth && d <= self.max_depth
    }

    /// Voxels with |tsdf| at most this (TSDF units) receive labels: 1.5 voxels, enough for
    /// the surface layer (whose projective distance can exceed half a voxel on slanted
    /// surfaces), few enough to keep fusion cheap.
    pub fn label_band(&self) -> f32 {
        1.5 / self.truncation_voxels
    }

    pub fn validate(&self) -> Result<()> {
        let positive = |v: f32| v.is_finite() && v > 0.0;
        if !(positive(self.voxel_size) && self.voxel_size >= 1e-3) {
            return Err(Error::invalid(format!("voxel_size must be at least 0.001 m, got {}", self.voxel_size)));
        }
        if !(positive(self.truncation_voxels) && self.truncation_voxels >= 1.0) {
            return Err(Error::invalid(format!("truncation must be at least 1 voxel, got {}", self.truncation_voxels)));
        }
        if !(positive(self.max_weight) && self.max_weight >= 1.0) {
            return Err(Error::invalid(format!("max_weight must be at least 1, got {}", self.max_weight)));
        }
        if !(self.min_depth.is_finite() && self.min_depth >= 0.0 && self.max_depth > self.min_depth) {
            return Err(Error::invalid(format!(
                "depth range must satisfy 0 <= min_depth < max_depth, got [{}, {}]",
                self.min_depth, self.max_depth
            )));
        }
        if self.max_blocks == 0 {
            return Err(Error::invalid("max_blocks must be positive"));
        }
        if !(2..=256).contains(&self.num_classes) {
            return Err(Error::invalid(format!("num_classes must be in 2..=256, got {}", self.num_classes)));
        }
        Ok(())
    }
}

/// One block's voxels, indexed x fastest: i = x + 8 (y + 8 z).
#[derive(Clone)]
pub struct Block {
    /// Signed distance divided by the truncation distance, in [-1, 1].
    pub tsdf: [f32; BLOCK_VOXELS],
    pub weight: [f32; BLOCK_VOXELS],
    /// Running mean colour, 0..255 per channel.
    pub color: [[f32; 3]; BLOCK_VOXELS],
    /// Fused class probabilities of the voxels that have been labelled.
    pub labels: Option<Box<LabelStore>>,
    /// Bit i (of word i / 64) is set when voxel i is observed and within the label band,
    /// so that fusion reads 64 bytes per block instead of its whole distance field.
    /// Integration keeps it; `refresh_masks` rebuilds it.
    pub(crate) label_band: [u64; BLOCK_VOXELS / 64],
    /// The same for observed voxels with |tsdf| < `MAX_SURFACE_TSDF`: the candidates
    /// for surface voxels, so the surface scan does not read the whole distance field.
    pub(crate) near_surface: [u64; BLOCK_VOXELS / 64],
}

/// A real crossing lies within a couple of voxels; beyond half the truncation a sign
/// change is an artefact (thin structures, noise). Surface voxels lie below this.
pub(crate) const MAX_SURFACE_TSDF: f32 = 0.5;

/// Class probabilities of a block's labelled voxels: `slot[i]` indexes the `C`-long
/// runs of `probs` and `observations` (u16::MAX: voxel i has none and keeps the prior).
/// `class` (by slot too) holds the arg-max of each run of probabilities, kept with
/// them: label look-ups (meshes, label images) then read one byte per voxel instead
/// of C probabilities scattered over memory.
#[derive(Clone)]
pub struct LabelStore {
    pub slot: [u16; BLOCK_VOXELS],
    pub probs: Vec<f32>,
    pub observations: Vec<u32>,
    pub class: Vec<u8>,
}

impl LabelStore {
    pub const NONE: u16 = u16::MAX;

    fn new() -> Box<LabelStore> {
        Box::new(LabelStore {
            slot: [Self::NONE; BLOCK_VOXELS],
            probs: Vec::new(),
            observations: Vec::new(),
            class: Vec::new(),
        })
    }

    /// The fused class of voxel `i`, if it has been labelled.
    #[inline]
    pub fn class_of(&self, i: usize) -> Option<u8> {
        let s = self.slot[i];
        (s != Self::NONE).then(|| self.class[s as usize])
    }

    /// Probabilities and observation count of voxel `i`, if it has been labelled.
    pub fn get(&self, i: usize, classes: usize) -> Option<(&[f32], u32)> {
        let s = self.slot[i];
        (s != Self::NONE).then(|| {
            let s = s as usize;
            (&self.probs[s * classes..(s + 1) * classes], self.observations[s])
        })
    }
}

impl Block {
    fn new() -> Box<Block> {
        Box::new(Block {
            tsdf: [1.0; BLOCK_VOXELS],
            weight: [0.0; BLOCK_VOXELS],
            color: [[0.0; 3]; BLOCK_VOXELS],
            labels: None,
            label_band: [0; BLOCK_VOXELS / 64],
            near_surface: [0; BLOCK_VOXELS / 64],
        })
    }

    /// Rebuilds the label-band and near-surface masks from the distance field (`band` as
    /// in `MapConfig::label_band`). Written as masks per run of 64 voxels, which vectorises.
    pub(crate) fn refresh_masks(&mut self, band: f32) {
        for (run, (w, t)) in self.weight.chunks_exact(64).zip(self.tsdf.chunks_exact(64)).enumerate() {
            let (mut in_band, mut near) = (0u64, 0u64);
            for j in 0..64 {
                in_band |= (((w[j] > 0.0) & (t[j].abs() <= band)) as u64) << j;
                near |= (((w[j] > 0.0) & (t[j].abs() < MAX_SURFACE_TSDF)) as u64) << j;
            }
            self.label_band[run] = in_band;
            self.near_surface[run] = near;
        }
    }

    /// Updates voxel `i`'s mask bits after its distance became `tsdf` (it is observed).
    #[inline]
    pub(crate) fn set_masks(&mut self, i: usize, tsdf: f32, band: f32) {
        let (word, bit) = (i / 64, 1u64 << (i % 64));
        let set = |mask: &mut u64, on: bool| *mask = (*mask & !bit) | if on { bit } else { 0 };
        set(&mut self.label_band[word], tsdf.abs() <= band);
        set(&mut self.near_surface[word], tsdf.abs() < MAX_SURFACE_TSDF);
    }
}

/// Whether the CPU has AVX2 and FMA, for which the hottest loops are also built (a
/// block's integration, the class planes' softmax): they then run eight lanes wide
/// instead of four. The arithmetic stays the same (Rust fuses no multiply-add itself),
/// so both builds give the same bits.
pub(crate) fn has_avx2_fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    return is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma");
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// A hint that `value` is read soon (nothing where the target has no such instruction).
#[inline(always)]
pub(crate) fn prefetch<T>(value: &T) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: a prefetch never faults and reads nothing into the program; the pointer comes from a reference.
    unsafe {
        std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>((value as *const T).cast::<i8>())
    };
    #[cfg(not(target_arch = "x86_64"))]
    let _ = value;
}

/// `prefetch` for every cache line of `values`.
#[inline]
pub(crate) fn prefetch_lines<T>(values: &[T]) {
    prefetch_address(values.as_ptr() as usize, std::mem::size_of_val(values));
}

/// `prefetch_lines` for the `bytes` bytes at address `start`, taken without a reference:
/// for memory another thread may hold mutably (a prefetch reads nothing into the program).
#[inline]
pub(crate) fn prefetch_address(start: usize, bytes: usize) {
    const LINE: usize = 64;
    for offset in (0..bytes).step_by(LINE) {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: a prefetch never faults, whatever the address, and reads nothing.
        unsafe {
            std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>((start + offset) as *const i8)
        };
        #[cfg(not(target_arch = "x86_64"))]
        let _ = offset;
    }
}

/// Index of the pixel nearest to image coordinate `coord` (pixel centres at integers)
/// along an axis of `size` pixels, if inside. A plain cast: `round` is a libm call here.
/// Through i32, which is one instruction (the range is checked already; images are
/// far narrower than 2^31 pixels): to usize it is a branchy sequence without AVX-512.
#[inline]
pub(crate) fn nearest_pixel(coord: f32, size: usize) -> Option<usize> {
    let t = coord + 0.5;
    (t >= 0.0 && t < size as f32).then_some(t as i32 as usize)
}

/// One bit per voxel of a block (bit i of word i / 64 for voxel index i).
pub type VoxelMask = [u64; BLOCK_VOXELS / 64];

/// Every voxel of a block.
pub const ALL_VOXELS: VoxelMask = [u64::MAX; BLOCK_VOXELS / 64];

/// The voxels on each face of a block, in `face_neighbour` order (-x, +x, -y, +y, -z, +z).
static FACE_LAYERS: [VoxelMask; 6] = {
    let mut t = [[0u64; BLOCK_VOXELS / 64]; 6];
    let mut i = 0;
    while i < BLOCK_VOXELS {
        let c = [i % BLOCK_SIDE, (i / BLOCK_SIDE) % BLOCK_SIDE, i / (BLOCK_SIDE * BLOCK_SIDE)];
        let mut face = 0;
        while face < 6 {
            if c[face / 2] == if face % 2 == 0 { 0 } else { BLOCK_SIDE - 1 } {
                t[face][i / 64] |= 1 << (i % 64);
            }
            face += 1;
        }
        i += 1;
    }
    t
};

/// The block across face `face` of block `key`, faces ordered -x, +x, -y, +y, -z, +z.
#[inline]
pub(crate) fn face_neighbour(mut key: BlockKey, face: usize) -> BlockKey {
    key[face / 2] += if face % 2 == 0 { -1 } else { 1 };
    key
}

#[inline]
pub fn voxel_index(x: usize, y: usize, z: usize) -> usize {
    x + BLOCK_SIDE * (y + BLOCK_SIDE * z)
}

pub struct VoxelMap {
    /// Distinct for every map made in this process (caches of derived data check it).
    id: u64,
    config: MapConfig,
    index: FxHashMap<BlockKey, u32>,
    keys: Vec<BlockKey>,
    blocks: Vec<Box<Block>>,
    /// The revision that last changed each block (geometry or labels), beside the blocks
    /// rather than in them: every key-frame asks it of thousands of blocks, and a field of
    /// a 10 KB block out of the caches cost a miss per block.
    revisions: Vec<u64>,
    /// The slots of the blocks across each block's six faces (-x, +x, -y, +y, -z, +z;
    /// NO_BLOCK where none is allocated), kept as blocks are added: every key-frame's
    /// surface read asks them of every changed block, and looking them up by key made
    /// finding the changed region a fifth of the read.
    faces: Vec<[u32; 6]>,
    frames: u64,
    revision: u64,
}

/// A face without an allocated block across it, in `VoxelMap::faces`.
const NO_BLOCK: u32 = u32::MAX;

impl VoxelMap {
    pub fn new(config: MapConfig) -> Result<Self> {
        config.validate()?;
        static NEXT_ID: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(1);
        Ok(VoxelMap {
            id: NEXT_ID.fetch_add(1, std::sync::atomic::Ordering::Relaxed),
            config,
            index: FxHashMap::default(),
            keys: Vec::new(),
            blocks: Vec::new(),
            revisions: Vec::new(),
            faces: Vec::new(),
            frames: 0,
            revision: 0,
        })
    }

    /// An identity distinct for every map made in this process (a loaded map gets a new one).
    pub fn id(&self) -> u64 {
        self.id
    }

    pub fn config(&self) -> &MapConfig {
        &self.config
    }

    pub fn block_count(&self) -> usize {
        self.blocks.len()
    }

    /// Frames integrated so far.
    pub fn frame_count(&self) -> u64 {
        self.frames
    }

    /// Changes made so far (integrations and fusions).
    pub fn revision(&self) -> u64 {
        self.revision
    }

    /// Blocks whose contents changed after `revision`.
    pub fn changed_blocks(&self, revision: u64) -> Vec<BlockKey> {
        let mut keys: Vec<BlockKey> =
            (0..self.blocks.len()).filter(|&i| self.revisions[i] > revision).map(|i| self.keys[i]).collect();
        keys.sort_unstable();
        keys
    }

    /// The blocks changed after `revision` and the allocated blocks across their faces:
    /// a change can turn voxels across a block border into (or out of) surface voxels,
    /// since the surface test and the normals read the six face neighbours of a voxel.
    /// (Blocks that only share an edge or a corner with a change read nothing of it.)
    pub fn changed_blocks_and_neighbours(&self, revision: u64) -> Vec<BlockKey> {
        self.changed_region(revision).into_iter().map(|(key, _)| key).collect()
    }

    /// What a change after `revision` may have done to the surface, block by block (by
    /// key): the changed blocks in full, and of each allocated block across a face of a
    /// change, the layer of voxels on that face. Nothing else of such a block can have
    /// changed: the surface test and the normals read only a voxel's six face neighbours.
    pub fn changed_region(&self, revision: u64) -> Vec<(BlockKey, VoxelMask)> {
        self.changed_region_slots(revision).into_iter().map(|(i, m)| (self.keys[i as usize], m)).collect()
    }

    /// `changed_region` by block slot (still in key order): what the surface read takes,
    /// without a lookup per block.
    pub(crate) fn changed_region_slots(&self, revision: u64) -> Vec<(u32, VoxelMask)> {
        // Masks only for the blocks in the region: `at` gives each block's place in `masks`.
        let mut at = vec![NO_BLOCK; self.blocks.len()];
        let mut masks: Vec<(u32, VoxelMask)> = Vec::new();
        let mut mask_of = |j: usize, masks: &mut Vec<(u32, VoxelMask)>| -> usize {
            if at[j] == NO_BLOCK {
                at[j] = masks.len() as u32;
                masks.push((j as u32, [0; BLOCK_VOXELS / 64]));
            }
            at[j] as usize
        };
        for (i, &changed) in self.revisions.iter().enumerate() {
            if changed <= revision {
                continue;
            }
            let m = mask_of(i, &mut masks);
            masks[m].1 = ALL_VOXELS;
            for (face, &j) in self.faces[i].iter().enumerate() {
                if j != NO_BLOCK {
                    // Block i lies across the opposite face of block j.
                    let m = mask_of(j as usize, &mut masks);
                    for (w, layer) in masks[m].1.iter_mut().zip(&FACE_LAYERS[face ^ 1]) {
                        *w |= layer;
                    }
                }
            }
        }
        // By key: sorting (key, place) pairs moves less than sorting the masks.
        let mut order: Vec<(BlockKey, u32)> =
            masks.iter().enumerate().map(|(k, &(j, _))| (self.keys[j as usize], k as u32)).collect();
        order.sort_unstable();
        order.into_iter().map(|(_, k)| masks[k as usize]).collect()
    }

    /// The blocks across the six faces of block slot `i` (-x, +x, -y, +y, -z, +z).
    #[inline]
    pub(crate) fn face_blocks(&self, i: usize) -> [Option<&Block>; 6] {
        self.faces[i].map(|j| (j != NO_BLOCK).then(|| &*self.blocks[j as usize]))
    }

    /// Block key and voxel index of global voxel `v`.
    #[inline]
    pub fn locate(v: [i64; 3]) -> (BlockKey, usize) {
        let s = BLOCK_SIDE as i64;
        let key = [v[0].div_euclid(s) as i32, v[1].div_euclid(s) as i32, v[2].div_euclid(s) as i32];
        (key, voxel_index(v[0].rem_euclid(s) as usize, v[1].rem_euclid(s) as usize, v[2].rem_euclid(s) as usize))
    }

    /// Global integer coordinates of voxel `index` of block `key` (the inverse of `locate`).
    #[inline]
    pub fn voxel_at(key: BlockKey, index: usize) -> [i64; 3] {
        let s = BLOCK_SIDE as i64;
        let i = index as i64;
        [key[0] as i64 * s + i % s, key[1] as i64 * s + (i / s) % s, key[2] as i64 * s + i / (s * s)]
    }

    pub fn block(&self, key: &BlockKey) -> Option<&Block> {
        self.index.get(key).map(|&i| &*self.blocks[i as usize])
    }

    /// The revision that last changed block `key` (geometry or labels), if allocated.
    pub fn block_revision(&self, key: &BlockKey) -> Option<u64> {
        self.index.get(key).map(|&i| self.revisions[i as usize])
    }

    /// Adds `block` at `key` (not yet in the map), last changed at `revision`.
    fn push_block(&mut self, key: BlockKey, block: Box<Block>, revision: u64) {
        let slot = self.blocks.len() as u32;
        let mut faces = [NO_BLOCK; 6];
        for (face, across) in faces.iter_mut().enumerate() {
            if let Some(&j) = self.index.get(&face_neighbour(key, face)) {
                *across = j;
                self.faces[j as usize][face ^ 1] = slot; // the new block lies across j's opposite face
            }
        }
        self.index.insert(key, slot);
        self.keys.push(key);
        self.blocks.push(block);
        self.revisions.push(revision);
        self.faces.push(faces);
    }

    /// (tsdf, weight) of the voxel with global integer coordinates `v`, if allocated.
    pub fn voxel(&self, v: [i64; 3]) -> Option<(f32, f32)> {
        let (key, i) = Self::locate(v);
        let b = self.block(&key)?;
        Some((b.tsdf[i], b.weight[i]))
    }

    /// Centre of the voxel with global integer coordinates `v`.
    #[inline]
    pub fn voxel_center(&self, v: [i64; 3]) -> [f32; 3] {
        let s = self.config.voxel_size;
        [(v[0] as f32 + 0.5) * s, (v[1] as f32 + 0.5) * s, (v[2] as f32 + 0.5) * s]
    }
}

/// The selected blocks, mutable, ordered by where their centres project into the image
/// (row-major). Workers then take contiguous runs of blocks that read nearby pixels, which
/// keeps the image lookups in cache; in allocation order they miss it most of the time.
pub(crate) fn blocks_in_image_order<'a>(
    blocks: &'a mut [Box<Block>],
    keys: &[BlockKey],
    selected: &[bool],
    voxel_size: f32,
    world_to_cam: &nalgebra::Isometry3<f64>,
    k: &crate::camera::Intrinsics,
) -> Vec<(usize, &'a mut Box<Block>)> {
    let half = BLOCK_SIDE as f64 / 2.0;
    let mut out: Vec<(u64, usize, &'a mut Box<Block>)> = blocks
        .iter_mut()
        .enumerate()
        .filter(|(i, _)| selected[*i])
        .map(|(i, b)| {
            let key = keys[i];
            let centre = nalgebra::Point3::new(
                (key[0] as f64 * BLOCK_SIDE as f64 + half) * voxel_size as f64,
                (key[1] as f64 * BLOCK_SIDE as f64 + half) * voxel_size as f64,
                (key[2] as f64 * BLOCK_SIDE as f64 + half) * voxel_size as f64,
            );
            let c = world_to_cam * centre;
            let z = c.z.max(1e-3);
            let u = (k.fx * c.x / z + k.cx).clamp(0.0, (k.width - 1) as f64) as u64;
            let v = (k.fy * c.y / z + k.cy).clamp(0.0, (k.height - 1) as f64) as u64;
            (v * k.width as u64 + u, i, b)
        })
        .collect();
    out.sort_unstable_by_key(|e| (e.0, e.1));
    out.into_iter().map(|(_, i, b)| (i, b)).collect()
}

impl std::fmt::Debug for VoxelMap {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VoxelMap")
            .field("voxel_size", &self.config.voxel_size)
            .field("blocks", &self.blocks.len())
            .field("frames", &self.frames)
            .field("revision", &self.revision)
            .finish()
    }
}
