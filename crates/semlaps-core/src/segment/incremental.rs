//! Incremental QPOS for a live voxel map: after each map update only the changed surface
//! voxels are processed.
//!
//! - Voxels that left the surface leave their segment (statistics subtracted); voxels
//!   that stayed but turned have their statistics replaced.
//! - New voxels first try to join a segment one of their (26-)neighbours belongs to: the
//!   cheapest by the clean-up cost C, if C is within `gate` and the segment is still
//!   below the expected size.
//! - The rest are grouped among themselves by the size-driven merges of batch QPOS and
//!   become new segments; groups below `min_size` join the cheapest bordering segment
//!   when there is one.
//! - Touched segments still below `min_size` merge into the bordering segment they fit
//!   best, when the cost is within the gate and the union is not too large.
//! - Touched segments above twice the expected size are split by the merges of batch QPOS
//!   among their own elements: with frequent updates, the new voxels come a few at a time,
//!   and groups too small to stand alone keep joining the segments beside them.
//!
//! Segment ids are stable (a segment keeps its id while it has elements) and every update
//! reports exactly which segments were created, changed and removed. The boundary
//! clean-up of batch QPOS runs on the segments an update touched, unless a segment has
//! kept its shape since its last clean-up (see `Settled`).
//!
//! Elements live per map block, in the block's voxel order, so a voxel's 26 neighbours are
//! found in the (at most 27) blocks around its own, resolved once per block, and work is
//! done block by block.

use nalgebra::Vector3;
use rayon::prelude::*;
use rustc_hash::FxHashMap;

use super::graph::{edge_weight, sort_edges, sort_pairs_by_weight, unit_normal};
use super::qpos::{merge_by_size, merge_small, QposConfig};
use super::stats::{CostModel, SegmentStats};
use crate::map::{
    prefetch, prefetch_address, prefetch_lines, BlockSurfaces, FuseUpdate, Fusion, SurfacePoint, VoxelMap, VoxelMask,
    ALL_VOXELS, BLOCK_SIDE, BLOCK_VOXELS,
};
use crate::{Error, Result};

type Voxel = [i64; 3];
type BlockKey = [i32; 3];

/// Normals that turned by less than this (about 2 degrees) do not update their segment.
const NORMAL_TOLERANCE_COS: f64 = 0.9994;
const NONE: u32 = u32::MAX;
/// Touched segments larger than this many times the expected size are split. (Updated on
/// every frame, a synthetic room's largest segments reached 8 to 13 times the expected
/// size, against 2.4 to 2.9 for batch QPOS; splitting at 1.5 or 1.75 times raised OSE.)
const SPLIT_FACTOR: f64 = 2.0;
const EMPTY_SLOT: u16 = u16::MAX;

/// A surface voxel. Centres and normals are kept as the map gives them (f32: half the
/// memory the elements of a room take, which the key-frame updates stream through) and
/// widened to f64 wherever they are summed or compared, so nothing is lost.
#[derive(Clone, Copy, Debug)]
struct Element {
    /// Index of the voxel in its block.
    local: u16,
    segment: u32,
    pos: [f32; 3],
    normal: [f32; 3],
}

impl Element {
    fn pos(&self) -> [f64; 3] {
        wide(&self.pos)
    }

    fn normal(&self) -> [f64; 3] {
        wide(&self.normal)
    }
}

#[inline]
fn wide(v: &[f32; 3]) -> [f64; 3] {
    v.map(|x| x as f64)
}

/// The surface elements of one map block.
#[derive(Clone)]
struct BlockElements {
    key: BlockKey,
    /// The blocks around this one (itself in the middle), kept up to date as blocks appear.
    window: Window,
    /// Index into `items` of each of the block's voxels, EMPTY_SLOT if not on the surface.
    slot: [u16; BLOCK_VOXELS],
    /// Segment of each of the block's voxels (NONE if not on the surface): the neighbour
    /// lookups, the hot loop, read only this.
    segment: [u32; BLOCK_VOXELS],
    items: Vec<Element>,
}

impl BlockElements {
    fn new(key: BlockKey) -> Self {
        BlockElements {
            key,
            window: [NO_BLOCK; 27],
            slot: [EMPTY_SLOT; BLOCK_VOXELS],
            segment: [NONE; BLOCK_VOXELS],
            items: Vec::new(),
        }
    }

    #[inline]
    fn get(&self, local: u16) -> Option<&Element> {
        let s = self.slot[local as usize];
        (s != EMPTY_SLOT).then(|| &self.items[s as usize])
    }

    #[inline]
    fn get_mut(&mut self, local: u16) -> Option<&mut Element> {
        let s = self.slot[local as usize];
        (s != EMPTY_SLOT).then(|| &mut self.items[s as usize])
    }

    /// Moves element `local` to segment `id`; returns its position and normal.
    fn set_segment(&mut self, local: u16, id: u32) -> ([f64; 3], [f64; 3]) {
        self.segment[local as usize] = id;
        let e = self.get_mut(local).expect("an element");
        e.segment = id;
        (e.pos(), e.normal())
    }

    /// Moves all elements of segment `from` to segment `to`.
    fn relabel(&mut self, from: u32, to: u32) {
        for e in self.items.iter_mut().filter(|e| e.segment == from) {
            e.segment = to;
            self.segment[e.local as usize] = to;
        }
    }

    fn insert(&mut self, e: Element) {
        debug_assert_eq!(self.slot[e.local as usize], EMPTY_SLOT);
        self.slot[e.local as usize] = self.items.len() as u16;
        self.segment[e.local as usize] = e.segment;
        self.items.push(e);
    }

    fn remove(&mut self, local: u16) -> Element {
        let s = self.slot[local as usize] as usize;
        self.slot[local as usize] = EMPTY_SLOT;
        self.segment[local as usize] = NONE;
        let e = self.items.swap_remove(s);
        if let Some(moved) = self.items.get(s) {
            self.slot[moved.local as usize] = s as u16;
        }
        e
    }

    fn voxel(&self, local: u16) -> Voxel {
        VoxelMap::voxel_at(self.key, local as usize)
    }

    /// Brings the block's elements in `region` up to `list`, all of its surface voxels
    /// there now, in voxel order: elements there not listed left the surface, those whose
    /// normal turned take the new one (and a new centre, if it moved). Appends what that
    /// does to the sums of each segment involved to `deltas` (one entry per segment), and
    /// the listed voxels that are not elements yet to `new`.
    fn apply_surface(
        &mut self,
        list: &[SurfacePoint],
        region: &VoxelMask,
        deltas: &mut Vec<SegmentDelta>,
        new: &mut Vec<SurfacePoint>,
    ) {
        // The reads below, in voxel order, are scattered over the block's elements (kept
        // in insertion order): all of them are requested first.
        prefetch_lines(&self.slot);
        prefetch_lines(&self.items);
        let first = deltas.len();
        let delta = |deltas: &mut Vec<SegmentDelta>, segment: u32| -> usize {
            match deltas[first..].iter().position(|d| d.segment == segment) {
                Some(k) => first + k,
                None => {
                    deltas.push(SegmentDelta { segment, ..Default::default() });
                    deltas.len() - 1
                }
            }
        };
        let mut listed = [0u64; BLOCK_VOXELS / 64];
        for point in list {
            let local = point.index;
            listed[local as usize / 64] |= 1 << (local % 64);
            let Some(e) = self.get_mut(local) else {
                new.push(*point);
                continue;
            };
            // Every integration nudges the normals of all voxels in view; below the
            // tolerance the element (and so its segment) is left as it was.
            let (c, n) = (&point.center, &point.normal);
            let (wn, en) = (wide(n), e.normal());
            let cos = wn[0] * en[0] + wn[1] * en[1] + wn[2] * en[2];
            if *c == e.pos && cos >= NORMAL_TOLERANCE_COS {
                continue;
            }
            let k = delta(deltas, e.segment);
            let d = &mut deltas[k];
            if *c == e.pos {
                for ((acc, to), from) in d.turned.iter_mut().zip(wn).zip(en) {
                    *acc += to - from;
                }
            } else {
                d.removed.add(&e.pos(), &en);
                d.added.add(&wide(c), &wn);
            }
            (e.pos, e.normal) = (*c, *n);
        }
        // Elements of the region no longer listed left the surface.
        let mut k = 0;
        while k < self.items.len() {
            let e = self.items[k];
            let (word, bit) = (e.local as usize / 64, 1 << (e.local % 64));
            if listed[word] & bit == 0 && region[word] & bit != 0 {
                let d = delta(deltas, e.segment);
                deltas[d].removed.add(&e.pos(), &e.normal());
                self.remove(e.local); // the last element takes its place
            } else {
                k += 1;
            }
        }
    }
}

/// What updating a block's elements did to one segment's sums: the elements that left
/// (or moved away from their old place), those that moved to a new place, and the sum
/// of the changes of the normals that turned in place.
#[derive(Default)]
struct SegmentDelta {
    segment: u32,
    removed: SegmentStats,
    added: SegmentStats,
    turned: [f64; 3],
}

/// A segment: its running sums, and how many of its elements each block holds.
#[derive(Clone, Debug, Default)]
struct Segment {
    stats: SegmentStats,
    /// (block, elements of this segment in it).
    blocks: Vec<(u32, u32)>,
    /// The update that last created or changed this segment.
    generation: u64,
    /// Its shape when the clean-up last ran on it (none: not since it was created).
    settled: Option<Settled>,
}

/// A segment's size, centroid and normal when the boundary clean-up last ran on it.
///
/// A touched segment that still has that shape is not cleaned again: its cost model is
/// nearly as before, and so are the choices its elements would make. (A bordering segment
/// that did change is cleaned itself, and its elements may still move into this one.)
/// Most touches on a key-frame are of that kind: surface voxels in view swap for the
/// other voxel of their crossing as frames average in, which leaves a segment where it was. (Over 30 synthetic rooms,
/// skipping them moved the incremental USE / OSE from 32.7 / 3.55 to 33.1 / 3.28 %.)
#[derive(Clone, Copy, Debug)]
struct Settled {
    count: u32,
    mean: [f64; 3],
    normal: [f64; 3],
}

/// A settled segment's count may change by this share, its centroid move by this share of
/// its RMS radius, and its normal turn by about 1 degree (cosine below).
const SETTLED_COUNT: f64 = 0.02;
const SETTLED_SHIFT: f64 = 0.015;
const SETTLED_COS: f64 = 0.99985;

impl Settled {
    fn of(s: &SegmentStats) -> Self {
        Settled { count: s.count, mean: s.mean().into(), normal: s.normal().into() }
    }

    /// Whether `now` still has this shape.
    fn holds(&self, now: &SegmentStats) -> bool {
        let (mean, normal) = (now.mean(), now.normal());
        let moved = (mean - Vector3::from(self.mean)).norm_squared();
        let radius2 = now.covariance().trace().max(0.0);
        (now.count as f64 - self.count as f64).abs() <= SETTLED_COUNT * self.count as f64
            && moved <= SETTLED_SHIFT * SETTLED_SHIFT * radius2
            && normal.dot(&Vector3::from(self.normal)) >= SETTLED_COS
    }
}

impl Segment {
    fn count_in(&mut self, block: u32, delta: i32) {
        match self.blocks.iter().position(|b| b.0 == block) {
            Some(k) => {
                let n = self.blocks[k].1 as i64 + delta as i64;
                debug_assert!(n >= 0);
                if n == 0 {
                    self.blocks.swap_remove(k);
                } else {
                    self.blocks[k].1 = n as u32;
                }
            }
            None => {
                debug_assert!(delta > 0);
                self.blocks.push((block, delta as u32));
            }
        }
    }
}

/// The block slots of the 27 blocks around one block (NO_BLOCK where there is none).
type Window = [u32; 27];

/// The segment arrays of a block's window (see `IncrementalQpos::window_segments`).
type Window32<'a> = [&'a [u32; BLOCK_VOXELS]; 32];
const _: () = assert!(BLOCK_VOXELS.is_power_of_two());

/// The segments an update touched, each with its statistics from before the update first
/// touched it.
#[derive(Default)]
struct Touched {
    /// 1 + position in `list` of each segment id, 0 if untouched.
    at: Vec<u32>,
    list: Vec<(u32, SegmentStats)>,
}

impl Touched {
    fn touch(&mut self, segments: &[Segment], id: u32) {
        let Some(s) = segments.get(id as usize) else { return };
        if self.at.len() <= id as usize {
            self.at.resize(segments.len(), 0);
        }
        if self.at[id as usize] == 0 {
            self.list.push((id, s.stats));
            self.at[id as usize] = self.list.len() as u32;
        }
    }

    /// The touched ids (unordered, each once).
    fn ids(&self) -> impl Iterator<Item = u32> + '_ {
        self.list.iter().enumerate().filter(|(k, e)| self.at[e.0 as usize] as usize == k + 1).map(|(_, e)| e.0)
    }

    fn get(&self, id: u32) -> &SegmentStats {
        &self.list[self.at[id as usize] as usize - 1].1
    }

    fn forget(&mut self, id: u32) {
        if let Some(a) = self.at.get_mut(id as usize) {
            *a = 0;
        }
    }
}

/// The part of a map that `IncrementalQpos::update_from_map` reads: the surface (centres
/// and normals) of the blocks changed after a revision, and of the voxels across their
/// faces, whose normals and crossings a change reaches (`VoxelMap::changed_region`).
pub struct MapSurface {
    blocks: BlockSurfaces,
    /// Per block, the voxels read: elements outside it stay as they are.
    regions: Vec<VoxelMask>,
    /// The map read (`VoxelMap::id`), and each block's slot in it.
    map: u64,
    map_slots: Vec<u32>,
}

impl MapSurface {
    /// The surface voxels with at least `min_weight` of the blocks changed after `since`
    /// and of their face neighbours.
    pub fn read(map: &VoxelMap, since: u64, min_weight: f32) -> Result<MapSurface> {
        if !(min_weight.is_finite() && min_weight >= 0.0) {
            return Err(Error::invalid(format!("min_weight must be a non-negative number, got {min_weight}")));
        }
        let region = map.changed_region_slots(since);
        // Every block listed is allocated in the map, so each comes back, and the map's
        // surface is valid input (finite, in voxel order, each voxel once).
        let blocks = map.block_surfaces_in_slots(min_weight, &region);
        let (map_slots, regions) = region.into_iter().unzip();
        Ok(MapSurface { blocks, regions, map: map.id(), map_slots })
    }
}

/// Which block of an `IncrementalQpos` each block of one map is, by the map's block slot
/// (a map never moves or drops a block, and another map has another `id`). The changed
/// region of a key-frame names its blocks by slot, and finding them by key in the hash
/// table, out of the caches after the frames in between, was a twentieth of an update.
#[derive(Clone, Default)]
struct MapSlots {
    /// The map's `id` (0, which no map has: none yet).
    map: u64,
    /// Per map slot: the block's slot, NOT_HELD (it holds no elements), or NOT_SEEN.
    slot: Vec<u32>,
}

/// A block of the map that the `IncrementalQpos` holds no elements of; `MapSlots` knows
/// it stays so until the map path adds the block (any other path clears the table).
const NOT_HELD: u32 = u32::MAX - 1;
/// A block of the map not looked up yet.
const NOT_SEEN: u32 = u32::MAX;

/// How long the parts of `IncrementalQpos::update_from_map_and_fuse` took: the segment
/// update (reading the surface included) and fusion, which overlap, and the whole.
#[derive(Clone, Copy, Debug)]
pub struct KeyFrameTimes {
    pub segments: std::time::Duration,
    pub fusion: std::time::Duration,
    pub total: std::time::Duration,
}

/// What an update did to the segments.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct SegmentChanges {
    pub created: Vec<u32>,
    pub changed: Vec<u32>,
    pub removed: Vec<u32>,
}

#[derive(Clone)]
pub struct IncrementalQpos {
    cfg: QposConfig,
    /// Largest clean-up cost at which a new voxel joins an existing segment.
    gate: f64,
    blocks: Vec<BlockElements>,
    block_index: FxHashMap<BlockKey, u32>,
    /// `block_index` by the slots of the map the updates come from.
    by_map_slot: MapSlots,
    /// Indexed by segment id; a segment exists while it has elements.
    segments: Vec<Segment>,
    live: usize,
    elements: usize,
    /// Updates applied so far.
    updates: u64,
    /// How many segments the last update's boundary clean-up ran on.
    cleaned_last: usize,
}

fn split(v: &Voxel) -> (BlockKey, u16) {
    let (key, index) = VoxelMap::locate(*v);
    (key, index as u16)
}

/// For each voxel of a block, where its 26 neighbours are: (window index << 16) | voxel
/// index in that block. A table, so the hot loop does no index arithmetic.
static NEIGHBOURS: [[u32; 26]; BLOCK_VOXELS] = {
    let s = BLOCK_SIDE as i32;
    let mut t = [[0u32; 26]; BLOCK_VOXELS];
    let mut l = 0;
    while l < BLOCK_VOXELS {
        let (x, y, z) = (l as i32 % s, (l as i32 / s) % s, l as i32 / (s * s));
        let (mut k, mut i) = (0, 0);
        while i < 27 {
            if i != 13 {
                let (nx, ny, nz) = (x + i % 3 - 1, y + (i / 3) % 3 - 1, z + i / 9 - 1);
                let (bx, by, bz) = (nx.div_euclid(s), ny.div_euclid(s), nz.div_euclid(s));
                let w = (bx + 1) + 3 * ((by + 1) + 3 * (bz + 1));
                let n = nx.rem_euclid(s) + s * (ny.rem_euclid(s) + s * nz.rem_euclid(s));
                t[l][k] = ((w as u32) << 16) | n as u32;
                k += 1;
            }
            i += 1;
        }
        l += 1;
    }
    t
};

/// Whether all 26 neighbours of each voxel lie in its own block.
static INSIDE_BLOCK: [bool; BLOCK_VOXELS] = {
    let s = BLOCK_SIDE;
    let mut t = [false; BLOCK_VOXELS];
    let mut l = 0;
    while l < BLOCK_VOXELS {
        let (x, y, z) = (l % s, (l / s) % s, l / (s * s));
        t[l] = x > 0 && x < s - 1 && y > 0 && y < s - 1 && z > 0 && z < s - 1;
        l += 1;
    }
    t
};

/// Index offsets of the 26 neighbours of a voxel inside its block (same order as `NEIGHBOURS`).
static INNER_OFFSETS: [isize; 26] = {
    let s = BLOCK_SIDE as isize;
    let mut t = [0isize; 26];
    let (mut k, mut i) = (0, 0);
    while i < 27 {
        if i != 13 {
            t[k] = (i % 3 - 1) + s * ((i / 3) % 3 - 1) + s * s * (i / 9 - 1);
            k += 1;
        }
        i += 1;
    }
    t
};

/// Segments other than `exclude` among `ids` (NONE: no element), ascending and without
/// repeats, into `out`.
#[inline]
fn distinct_segments(ids: &[u32; 26], exclude: u32, out: &mut Vec<u32>) {
    out.clear();
    // A bit mask built in a branch-free pass (it vectorises): which neighbours belong to
    // another segment. None do for the interior of a segment, and a boundary element
    // borders one or two segments: their ids are read at the mask's bits.
    let mut others = 0u32;
    for (k, &id) in ids.iter().enumerate() {
        others |= u32::from((id != NONE) & (id != exclude)) << k;
    }
    while others != 0 {
        let id = ids[others.trailing_zeros() as usize];
        others &= others - 1;
        if !out.contains(&id) {
            out.push(id);
        }
    }
    if out.len() > 1 {
        out.sort_unstable();
    }
}

/// What the join and grouping steps read of the 26 neighbours of each of a list of new
/// voxels, found for all of them at once on the pool's threads: for voxel k,
/// `entries[start[k]..start[k + 1]]` holds the segments of the elements there (once
/// each) and, with the `NEW_VOXEL` bit set, the positions in the list of the new voxels
/// there.
struct Neighbourhoods {
    start: Vec<u32>,
    entries: Vec<u32>,
}

/// How many new voxels ahead `neighbourhoods` requests the segment array's line.
const AHEAD: usize = 8;

/// Marks a position in the list of new voxels (segment ids stay below it).
const NEW_VOXEL: u32 = 1 << 31;

impl Neighbourhoods {
    fn of(&self, k: usize) -> &[u32] {
        &self.entries[self.start[k] as usize..self.start[k + 1] as usize]
    }

    /// The new voxels beside voxel `k` (positions in the list).
    fn new_voxels(&self, k: usize) -> impl Iterator<Item = u32> + '_ {
        self.of(k).iter().filter(|&&e| e & NEW_VOXEL != 0).map(|&e| e & !NEW_VOXEL)
    }

    /// The segments beside voxel `k` now, ascending and once each, into `out`: those of
    /// the elements there before, and `segment_of` each new voxel beside it (NONE: none).
    fn segments(&self, k: usize, segment_of: impl Fn(u32) -> u32, out: &mut Vec<u32>) {
        out.clear();
        for &e in self.of(k) {
            let id = if e & NEW_VOXEL != 0 { segment_of(e & !NEW_VOXEL) } else { e };
            if id != NONE && !out.contains(&id) {
                out.push(id);
            }
        }
        if out.len() > 1 {
            out.sort_unstable();
        }
    }
}

/// The positions of `voxels` (distinct) in ascending (x, y, z) order. Where the
/// coordinates' spans and the count fit in 63 bits (a room, at any place: each span
/// takes the bits it needs), each voxel is one integer holding its offsets from the
/// smallest coordinates and its position: sorting coordinate triples was a tenth of an
/// update, and sorting (key, position) pairs took 1.75 times as long as this.
fn in_voxel_order(voxels: &[Voxel]) -> Vec<usize> {
    let bits = |n: u64| u64::BITS - n.leading_zeros();
    let (mut lo, mut hi) = ([i64::MAX; 3], [i64::MIN; 3]);
    for v in voxels {
        for a in 0..3 {
            lo[a] = lo[a].min(v[a]);
            hi[a] = hi[a].max(v[a]);
        }
    }
    let spans: [u32; 3] = std::array::from_fn(|a| bits(hi[a].abs_diff(lo[a])));
    let index_bits = bits(voxels.len() as u64);
    if voxels.is_empty() || spans.iter().sum::<u32>() + index_bits >= 64 {
        let mut order: Vec<usize> = (0..voxels.len()).collect();
        order.sort_unstable_by_key(|&k| voxels[k]);
        return order;
    }
    let (shift_z, shift_y) = (index_bits, index_bits + spans[2]);
    let shift_x = shift_y + spans[1];
    let mut keyed: Vec<u64> = voxels
        .iter()
        .enumerate()
        .map(|(k, v)| {
            let d = |a: usize| v[a].abs_diff(lo[a]);
            (d(0) << shift_x) | (d(1) << shift_y) | (d(2) << shift_z) | k as u64
        })
        .collect();
    keyed.sort_unstable();
    let mask = (1u64 << index_bits) - 1;
    keyed.into_iter().map(|key| (key & mask) as usize).collect()
}

/// Slot of the empty block that stands for every block not (yet) holding elements, so
/// neighbour lookups need no branch.
const NO_BLOCK: u32 = 0;

impl IncrementalQpos {
    pub fn new(cfg: QposConfig, gate: f64) -> Result<Self> {
        cfg.validate()?;
        if !(gate.is_finite() && gate >= 0.0) {
            return Err(Error::invalid(format!("gate must be non-negative, got {gate}")));
        }
        Ok(IncrementalQpos {
            cfg,
            gate,
            blocks: vec![BlockElements::new([i32::MIN; 3])],
            block_index: FxHashMap::default(),
            by_map_slot: MapSlots::default(),
            segments: Vec::new(),
            live: 0,
            elements: 0,
            updates: 0,
            cleaned_last: 0,
        })
    }

    pub fn segment_count(&self) -> usize {
        self.live
    }

    pub fn element_count(&self) -> usize {
        self.elements
    }

    /// Updates applied so far: while it stays the same, so does every segment.
    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// Segment of voxel `v`, if it is a surface element.
    pub fn segment_of(&self, v: &Voxel) -> Option<u32> {
        let (key, local) = split(v);
        let b = self.block_index.get(&key)?;
        self.blocks[*b as usize].get(local).map(|e| e.segment)
    }

    /// The segment of every voxel of map block `key` (`u32::MAX` where the voxel is not
    /// an element), if the block holds elements: for lookups of many voxels per block.
    pub fn block_segments(&self, key: &BlockKey) -> Option<&[u32; BLOCK_VOXELS]> {
        self.block_index.get(key).map(|&b| &self.blocks[b as usize].segment)
    }

    pub fn stats(&self, id: u32) -> Option<&SegmentStats> {
        self.segments.get(id as usize).map(|s| &s.stats).filter(|s| s.count > 0)
    }

    /// The ids of all segments, ascending.
    pub fn segment_ids(&self) -> Vec<u32> {
        (0..self.segments.len() as u32).filter(|&id| self.segments[id as usize].stats.count > 0).collect()
    }

    /// The update that last created or changed segment `id` (0 if it does not exist):
    /// while it stays the same, so do the segment's elements.
    pub fn generation(&self, id: u32) -> u64 {
        self.segments.get(id as usize).map_or(0, |s| if s.stats.count > 0 { s.generation } else { 0 })
    }

    /// Which of the blocks holding elements (by slot, as `segment_block_slots` names
    /// them) satisfy `keep`, given their keys; in parallel.
    pub(super) fn blocks_where(&self, keep: impl Fn(&BlockKey) -> bool + Sync) -> Vec<bool> {
        self.blocks.par_iter().map(|b| keep(&b.key)).collect()
    }

    /// The slots of the blocks segment `id` has elements in (see `blocks_where`).
    pub(super) fn segment_block_slots(&self, id: u32) -> impl Iterator<Item = usize> + '_ {
        self.segments.get(id as usize).into_iter().flat_map(|s| s.blocks.iter().map(|b| b.0 as usize))
    }

    /// The elements of segment `id`, block by block: (block key, voxel indices in the block).
    pub fn members(&self, id: u32) -> impl Iterator<Item = (BlockKey, impl Iterator<Item = usize> + '_)> + '_ {
        self.segments.get(id as usize).into_iter().flat_map(move |s| {
            s.blocks.iter().map(move |&(b, _)| {
                let blk = &self.blocks[b as usize];
                (blk.key, blk.items.iter().filter(move |e| e.segment == id).map(|e| e.local as usize))
            })
        })
    }

    /// All (voxel, segment) pairs, sorted by voxel if `sort`, else in storage order.
    pub fn assignments(&self, sort: bool) -> Vec<(Voxel, u32)> {
        let mut out: Vec<(Voxel, u32)> = Vec::with_capacity(self.elements);
        for b in &self.blocks {
            out.extend(b.items.iter().map(|e| (b.voxel(e.local), e.segment)));
        }
        if sort {
            out.sort_unstable();
        }
        out
    }

    /// A segment takes one more new voxel while it is below the expected size. (Both
    /// batch merge rules would let a segment absorb single voxels without bound: adding one
    /// element to a segment of any size lowers the mean size cost when it removes a singleton.)
    fn accepts_growth(&self, count: u32) -> bool {
        (count as f64) < self.cfg.expected_size
    }

    fn cost(&self, stats: &SegmentStats, p: &[f64; 3], n: &[f64; 3]) -> f64 {
        stats.cost_model(self.cfg.eps, self.cfg.nu).cost(p, n)
    }

    /// The segment ids (NONE: no element) at the 26 neighbours of voxel `local` of block `b`.
    #[inline]
    fn neighbour_ids(&self, b: u32, local: u16) -> [u32; 26] {
        let blk = &self.blocks[b as usize];
        let l = local as usize;
        let mut out = [NONE; 26];
        if INSIDE_BLOCK[l] {
            // All 26 neighbours are in this block: fixed index offsets.
            for (o, d) in out.iter_mut().zip(INNER_OFFSETS) {
                *o = blk.segment[(l as isize + d) as usize];
            }
        } else {
            for (o, &n) in out.iter_mut().zip(&NEIGHBOURS[l]) {
                *o = self.blocks[blk.window[(n >> 16) as usize] as usize].segment[n as usize & (BLOCK_VOXELS - 1)];
            }
        }
        out
    }

    /// The segment arrays of the 27 blocks around block `b` (its window), for many
    /// lookups in one block; padded to 32 so that a 5-bit index needs no bounds check.
    fn window_segments(&self, b: u32) -> Window32<'_> {
        let blk = &self.blocks[b as usize];
        let empty = &self.blocks[NO_BLOCK as usize].segment;
        std::array::from_fn(|w| blk.window.get(w).map_or(empty, |&n| &self.blocks[n as usize].segment))
    }

    /// `neighbour_ids` through a block's `window_segments`.
    #[inline]
    fn neighbour_ids_in(window: &Window32<'_>, local: u16) -> [u32; 26] {
        let l = local as usize;
        let mut out = [NONE; 26];
        if INSIDE_BLOCK[l] {
            for (o, d) in out.iter_mut().zip(INNER_OFFSETS) {
                *o = window[13][(l as isize + d) as usize];
            }
        } else {
            // Masked indices: the window has 32 entries and a block BLOCK_VOXELS (512).
            for (o, &n) in out.iter_mut().zip(&NEIGHBOURS[l]) {
                *o = window[(n >> 16) as usize & 31][n as usize & (BLOCK_VOXELS - 1)];
            }
        }
        out
    }

    /// The segments other than `exclude` of the elements among the 26 neighbours of voxel
    /// `local` of block `b`, ascending and without repeats, into `out`.
    #[inline]
    fn neighbour_segments(&self, b: u32, local: u16, exclude: u32, out: &mut Vec<u32>) {
        distinct_segments(&self.neighbour_ids(b, local), exclude, out);
    }

    /// The `Neighbourhoods` of `voxels` (block, voxel, _), none of which is an element
    /// yet. They are marked in their blocks' segment arrays for the while, so that the
    /// lookups through the block windows find them too.
    fn neighbourhoods(&mut self, voxels: &[(u32, u16, u32)]) -> Neighbourhoods {
        for (k, &(b, l, _)) in voxels.iter().enumerate() {
            debug_assert_eq!(self.blocks[b as usize].segment[l as usize], NONE);
            self.blocks[b as usize].segment[l as usize] = NEW_VOXEL | k as u32;
        }
        let this = &*self;
        let parts: Vec<(Vec<u32>, Vec<u32>)> = voxels
            .par_chunks(256)
            .map(|chunk| {
                let (mut counts, mut entries) = (Vec::with_capacity(chunk.len()), Vec::with_capacity(chunk.len() * 12));
                for (k, &(b, l, _)) in chunk.iter().enumerate() {
                    // The voxels come in voxel order: the line a few voxels ahead is
                    // requested now, so that it is there when its turn comes.
                    if let Some(&(nb, nl, _)) = chunk.get(k + AHEAD) {
                        prefetch(&this.blocks[nb as usize].segment[nl as usize]);
                    }
                    let ids = this.neighbour_ids(b, l);
                    let before = entries.len();
                    let mut found = 0u32;
                    for (n, &id) in ids.iter().enumerate() {
                        found |= u32::from(id != NONE) << n;
                    }
                    while found != 0 {
                        let id = ids[found.trailing_zeros() as usize];
                        found &= found - 1;
                        // New voxels are distinct; a segment is listed once.
                        if id & NEW_VOXEL != 0 || !entries[before..].contains(&id) {
                            entries.push(id);
                        }
                    }
                    counts.push((entries.len() - before) as u32);
                }
                (counts, entries)
            })
            .collect();
        for &(b, l, _) in voxels {
            self.blocks[b as usize].segment[l as usize] = NONE;
        }
        let mut start = Vec::with_capacity(voxels.len() + 1);
        start.push(0u32);
        let mut entries = Vec::with_capacity(parts.iter().map(|p| p.1.len()).sum());
        for (counts, part) in parts {
            for c in counts {
                start.push(start.last().unwrap() + c);
            }
            entries.extend(part);
        }
        Neighbourhoods { start, entries }
    }

    /// The 26-neighbour pairs (i < j) among `voxels` (block, voxel, _), the elements of
    /// segment `id`: found through the block windows, by marking them in their blocks'
    /// segment arrays for the while (they hold `id` again on return).
    fn pairs_within(&mut self, voxels: &[(u32, u16, u32)], id: u32) -> Vec<(u32, u32)> {
        const MARK: u32 = NEW_VOXEL;
        for (k, &(b, l, _)) in voxels.iter().enumerate() {
            debug_assert_eq!(self.blocks[b as usize].segment[l as usize], id);
            self.blocks[b as usize].segment[l as usize] = MARK | k as u32;
        }
        let mut pairs = Vec::with_capacity(voxels.len() * 8);
        for (k, &(b, l, _)) in voxels.iter().enumerate() {
            let ids = self.neighbour_ids(b, l);
            // Which neighbours are marked voxels later in the list: a branch-free pass.
            let mut later = 0u32;
            for (n, &id) in ids.iter().enumerate() {
                later |= u32::from((id != NONE) & (id & MARK != 0) & ((id & !MARK) > k as u32)) << n;
            }
            while later != 0 {
                pairs.push((k as u32, ids[later.trailing_zeros() as usize] & !MARK));
                later &= later - 1;
            }
        }
        for &(b, l, _) in voxels {
            self.blocks[b as usize].segment[l as usize] = id;
        }
        pairs
    }

    /// Splits segment `id` by the merges of batch QPOS among its own elements (and the
    /// pieces below `min_size` into the piece across their cheapest edge). The largest
    /// piece keeps the id; the new ids of the others are returned.
    fn split(&mut self, id: u32, min_size: u32) -> Vec<u32> {
        let mut own: Vec<(u32, u16, u32)> = Vec::new();
        let (mut centers, mut units) = (Vec::new(), Vec::new());
        for &(b, _) in &self.segments[id as usize].blocks {
            for e in self.blocks[b as usize].items.iter().filter(|e| e.segment == id) {
                own.push((b, e.local, own.len() as u32));
                centers.push(e.pos());
                units.push(unit_normal(&e.normal()));
            }
        }
        let pairs = self.pairs_within(&own, id);
        let edges = sort_edges(pairs.into_iter().map(|(i, j)| {
            let (i_, j_) = (i as usize, j as usize);
            (i, j, edge_weight(&centers[i_], &units[i_], &centers[j_], &units[j_]))
        }));
        let groups = merge_small(own.len(), &edges, &merge_by_size(own.len(), &edges, &self.cfg), min_size);
        let mut sizes = vec![0u32; own.len()];
        for &g in &groups {
            sizes[g as usize] += 1;
        }
        let keep = (0..sizes.len()).max_by_key(|&g| (sizes[g], std::cmp::Reverse(g))).unwrap_or(0);
        let mut ids = vec![NONE; own.len()];
        ids[keep] = id;
        let mut created = Vec::new();
        for (&(b, local, _), &g) in own.iter().zip(&groups) {
            if ids[g as usize] == NONE {
                ids[g as usize] = self.new_segment();
                created.push(ids[g as usize]);
            }
            if ids[g as usize] != id {
                self.move_element(b, local, id, ids[g as usize]);
            }
        }
        created
    }

    /// Moves element (block `b`, voxel `local`) from segment `from` to segment `to`.
    fn move_element(&mut self, b: u32, local: u16, from: u32, to: u32) {
        let (p, n) = self.blocks[b as usize].set_segment(local, to);
        let f = &mut self.segments[from as usize];
        f.stats.remove(&p, &n);
        f.count_in(b, -1);
        let t = &mut self.segments[to as usize];
        t.stats.add(&p, &n);
        t.count_in(b, 1);
    }

    fn block_slot(&mut self, key: BlockKey) -> u32 {
        if let Some(&b) = self.block_index.get(&key) {
            return b;
        }
        let b = self.blocks.len() as u32;
        let mut blk = BlockElements::new(key);
        for k in 0..27 {
            let o = [(k % 3) as i32 - 1, ((k / 3) % 3) as i32 - 1, (k / 9) as i32 - 1];
            let other = if k == 13 {
                Some(b)
            } else {
                self.block_index.get(&[key[0] + o[0], key[1] + o[1], key[2] + o[2]]).copied()
            };
            if let Some(n) = other {
                blk.window[k] = n;
                if n != b {
                    // This block sits at the mirrored offset of the other's window.
                    self.blocks[n as usize].window[26 - k] = b;
                }
            }
        }
        self.blocks.push(blk);
        self.block_index.insert(key, b);
        b
    }

    fn new_segment(&mut self) -> u32 {
        self.segments.push(Segment::default());
        (self.segments.len() - 1) as u32
    }

    /// Adds element (block `b`, voxel `local`) to segment `id`.
    fn add_element(&mut self, b: u32, local: u16, pos: [f32; 3], normal: [f32; 3], id: u32) {
        self.blocks[b as usize].insert(Element { local, segment: id, pos, normal });
        let seg = &mut self.segments[id as usize];
        seg.stats.add(&wide(&pos), &wide(&normal));
        seg.count_in(b, 1);
        self.elements += 1;
    }

    /// Follows `map` after it changed: the surface of the blocks changed after revision
    /// `since` (and of the blocks around them, whose normals and crossings a change reaches)
    /// with at least `min_weight`. The same as `update` with those inputs.
    pub fn update_from_map(&mut self, map: &VoxelMap, since: u64, min_weight: f32) -> Result<SegmentChanges> {
        let surface = MapSurface::read(map, since, min_weight)?;
        self.update_from_surface(&surface)
    }

    /// A key-frame's native work: `update_from_map` and then `map.fuse_in` with `fusion`,
    /// but once the surface is read, the segments update while the labels fuse (the
    /// segments read only geometry, fusion writes only labels): the same result, sooner
    /// on several cores. Also returns how long each took. Inputs fusion would refuse
    /// are refused first, and then nothing changes.
    pub fn update_from_map_and_fuse(
        &mut self,
        map: &mut VoxelMap,
        since: u64,
        min_weight: f32,
        fusion: &Fusion,
    ) -> Result<(SegmentChanges, FuseUpdate, KeyFrameTimes)> {
        map.check_fusion(fusion)?;
        let start = std::time::Instant::now();
        let surface = MapSurface::read(map, since, min_weight)?;
        let read = start.elapsed();
        let ((changes, segments), (fused, fusing)) = rayon::join(
            || {
                let t = std::time::Instant::now();
                (self.update_from_surface(&surface), read + t.elapsed())
            },
            || {
                let t = std::time::Instant::now();
                (map.fuse_checked(fusion), t.elapsed())
            },
        );
        Ok((changes?, fused, KeyFrameTimes { segments, fusion: fusing, total: start.elapsed() }))
    }

    /// The second half of `update_from_map`, from the surface it reads: the map itself is
    /// not needed, so it may change meanwhile (e.g. take a key-frame's labels, which the
    /// segments do not depend on).
    pub fn update_from_surface(&mut self, surface: &MapSurface) -> Result<SegmentChanges> {
        if self.by_map_slot.map != surface.map {
            self.by_map_slot = MapSlots { map: surface.map, slot: Vec::new() };
        }
        let (blocks, mut table) = (&surface.blocks, std::mem::take(&mut self.by_map_slot.slot));
        let found = (0..blocks.len())
            .filter_map(|p| {
                let listed = !blocks.points(p).is_empty();
                self.slot_by_map_slot(&mut table, surface.map_slots[p], blocks.key(p), listed).map(|b| (b, p))
            })
            .collect();
        self.by_map_slot.slot = table;
        self.apply(blocks, &surface.regions, found)
    }

    /// Applies a map update: `blocks` are the blocks that changed, and `voxels` (with
    /// `centers` and `normals`) all surface voxels those blocks now hold.
    pub fn update(
        &mut self,
        blocks: &[BlockKey],
        voxels: &[Voxel],
        centers: &[[f32; 3]],
        normals: &[[f32; 3]],
    ) -> Result<SegmentChanges> {
        if centers.len() != voxels.len() || normals.len() != voxels.len() {
            return Err(Error::invalid("voxels, centers and normals must have one row per voxel"));
        }
        // The incoming voxels by changed block, checked before anything changes.
        let mut sorted_blocks: Vec<BlockKey> = blocks.to_vec();
        sorted_blocks.sort_unstable();
        sorted_blocks.dedup();
        let position: FxHashMap<BlockKey, usize> = sorted_blocks.iter().enumerate().map(|(i, b)| (*b, i)).collect();
        // Each voxel's block (by position), then the voxels in one list, block after block.
        let mut block_of: Vec<usize> = Vec::with_capacity(voxels.len());
        let mut counts = vec![0usize; sorted_blocks.len()];
        let mut last: Option<(BlockKey, usize)> = None; // surfaces come block by block
        for (i, v) in voxels.iter().enumerate() {
            let key = split(v).0;
            let p = match last {
                Some((k, p)) if k == key => p,
                _ => {
                    let Some(&p) = position.get(&key) else {
                        return Err(Error::invalid(format!("voxel {v:?} lies outside the changed blocks")));
                    };
                    last = Some((key, p));
                    p
                }
            };
            if centers[i].iter().chain(&normals[i]).any(|x| !x.is_finite()) {
                return Err(Error::invalid(format!("voxel {v:?} has a non-finite centre or normal")));
            }
            block_of.push(p);
            counts[p] += 1;
        }
        let mut ends = Vec::with_capacity(counts.len());
        let mut end = 0;
        for &n in &counts {
            end += n;
            ends.push(end);
        }
        let mut next: Vec<usize> = ends.iter().zip(&counts).map(|(e, n)| e - n).collect();
        let blank = SurfacePoint { index: 0, center: [0.0; 3], normal: [0.0; 3] };
        let mut points = vec![blank; voxels.len()]; // every slot is written below
        for (i, (v, &p)) in voxels.iter().zip(&block_of).enumerate() {
            points[next[p]] = SurfacePoint { index: split(v).1, center: centers[i], normal: normals[i] };
            next[p] += 1;
        }
        let mut start = 0;
        for (&key, &end) in sorted_blocks.iter().zip(&ends) {
            let list = &mut points[start..end];
            list.sort_by_key(|point| point.index);
            if let Some(w) = list.windows(2).find(|w| w[0].index == w[1].index) {
                return Err(Error::invalid(format!(
                    "voxel {:?} is listed twice",
                    VoxelMap::voxel_at(key, w[0].index as usize)
                )));
            }
            start = end;
        }
        let incoming = BlockSurfaces::from_parts(sorted_blocks, ends, points);
        let held = self.blocks.len();
        let found = (0..incoming.len())
            .filter_map(|p| self.slot_by_key(incoming.key(p), !incoming.points(p).is_empty()).map(|b| (b, p)))
            .collect();
        if self.blocks.len() != held {
            self.by_map_slot = MapSlots::default(); // its NOT_HELD entries may be wrong now
        }
        self.apply(&incoming, &vec![ALL_VOXELS; incoming.len()], found)
    }

    /// The slot of block `key`, if it holds elements; a block listing its first elements
    /// (`listed`) gets one.
    fn slot_by_key(&mut self, key: BlockKey, listed: bool) -> Option<u32> {
        if listed {
            Some(self.block_slot(key))
        } else {
            self.block_index.get(&key).copied()
        }
    }

    /// `slot_by_key` of the block at slot `m` of the map whose `MapSlots::slot` is `table`.
    fn slot_by_map_slot(&mut self, table: &mut Vec<u32>, m: u32, key: BlockKey, listed: bool) -> Option<u32> {
        let m = m as usize;
        if table.len() <= m {
            table.resize(m + 1, NOT_SEEN);
        }
        match table[m] {
            NOT_HELD if !listed => None,
            b if b < NOT_HELD => Some(b),
            _ => {
                let b = self.slot_by_key(key, listed);
                table[m] = b.unwrap_or(NOT_HELD);
                b
            }
        }
    }

    /// `update` with its input checked and by block: every changed block (ascending keys,
    /// each once) with all of its surface voxels now among those its `regions` mask
    /// selects, in voxel order; `found` holds the slot of each of those blocks that has one
    /// (slot, position in `incoming`).
    fn apply(
        &mut self,
        incoming: &BlockSurfaces,
        regions: &[VoxelMask],
        found: Vec<(u32, usize)>,
    ) -> Result<SegmentChanges> {
        // Statistics of every segment as it was before this update first touched it.
        let mut before = Touched::default();
        let touch = |before: &mut Touched, segments: &[Segment], id: u32| before.touch(segments, id);

        // 1. Elements of the changed blocks that left the surface, or turned; and the new
        //    voxels. Every changed block updates its own elements, in parallel, and sums
        //    what that does to each of its segments; the sums are then applied to the
        //    segments one block after the other.
        // Each block's position in `incoming`, if it is there (by block slot).
        let mut at = vec![usize::MAX; self.blocks.len()];
        for (b, p) in found {
            at[b as usize] = p;
        }
        let mut work: Vec<(u32, usize, &mut BlockElements)> = self
            .blocks
            .iter_mut()
            .zip(at)
            .enumerate()
            .filter(|(_, (_, p))| *p != usize::MAX)
            .map(|(b, (blk, p))| (b as u32, p, blk))
            .collect();
        work.sort_unstable_by_key(|w| w.1);
        // Where each block's slots and elements lie: a task requests the next block's
        // while it updates one (the blocks are out of the caches after integration).
        let ahead: Vec<[(usize, usize); 2]> = work
            .iter()
            .map(|(_, _, blk)| {
                let (slot, items) = (blk.slot.as_slice(), blk.items.as_slice());
                [(slot.as_ptr() as usize, size_of_val(slot)), (items.as_ptr() as usize, size_of_val(items))]
            })
            .collect();
        // Each task appends the results of a run of blocks to its own lists (a list per
        // block was an allocation per block), in block order.
        #[derive(Default)]
        struct Applied {
            /// (block, how many deltas, how many new voxels).
            blocks: Vec<(u32, usize, usize)>,
            deltas: Vec<SegmentDelta>,
            new: Vec<SurfacePoint>,
        }
        let parts: Vec<Applied> = work
            .into_par_iter()
            .enumerate()
            .with_min_len(16)
            .fold(Applied::default, |mut out, (k, (b, p, blk))| {
                for &(start, bytes) in ahead.get(k + 1).into_iter().flatten() {
                    prefetch_address(start, bytes);
                }
                let (d, n) = (out.deltas.len(), out.new.len());
                blk.apply_surface(incoming.points(p), &regions[p], &mut out.deltas, &mut out.new);
                out.blocks.push((b, out.deltas.len() - d, out.new.len() - n));
                out
            })
            .collect();
        // The new voxels: (block, voxel in it, row of `centers` and `normals`).
        let mut fresh: Vec<(u32, u16, u32)> = Vec::new();
        let (mut centers, mut normals) = (Vec::new(), Vec::new());
        for part in parts {
            let (mut deltas, mut new) = (part.deltas.iter(), part.new.iter());
            for (b, nd, nn) in part.blocks {
                for d in deltas.by_ref().take(nd) {
                    touch(&mut before, &self.segments, d.segment);
                    let seg = &mut self.segments[d.segment as usize];
                    seg.stats.subtract(&d.removed);
                    seg.stats.merge(&d.added);
                    seg.stats.shift_normal_sum(&d.turned);
                    let net = d.added.count as i32 - d.removed.count as i32;
                    if net != 0 {
                        seg.count_in(b, net);
                        self.elements = (self.elements as i64 + net as i64) as usize;
                    }
                }
                for point in new.by_ref().take(nn) {
                    fresh.push((b, point.index, centers.len() as u32));
                    centers.push(point.center);
                    normals.push(point.normal);
                }
            }
        }

        // New voxels are taken in global (x, y, z) order: growing segments sweep across
        // block borders. Block by block grew blocky segments (OSE 1.7 -> 2.7 % on the
        // qpos bench).
        let voxels: Vec<Voxel> = fresh.iter().map(|&(b, l, _)| self.blocks[b as usize].voxel(l)).collect();
        let fresh: Vec<(u32, u16, u32)> = in_voxel_order(&voxels).into_iter().map(|k| fresh[k]).collect();

        // 2. New voxels join a bordering segment when cheap enough. Cost models are kept
        //    until their segment grows. What lies around each new voxel is read for all
        //    of them first, on the pool's threads; a new voxel that joins a segment is
        //    then around the later ones as an element of it.
        let around = self.neighbourhoods(&fresh);
        // The segment each new voxel is in so far (NONE: none yet).
        let mut placed = vec![NONE; fresh.len()];
        // The new voxels left (with their positions among the new voxels), and the
        // position among them of each new voxel (NONE: joined).
        let mut rest: Vec<(u32, u16, u32)> = Vec::new();
        let mut rest_new: Vec<usize> = Vec::new();
        let mut rest_at = vec![NONE; fresh.len()];
        let mut candidates = Vec::new();
        let mut models: Vec<Option<CostModel>> = vec![None; self.segments.len()];
        for (k, &(b, local, i)) in fresh.iter().enumerate() {
            // Where the new voxel a few ahead will be written if it joins: its slot and
            // the end of its block's elements.
            if let Some(&(nb, nl, _)) = fresh.get(k + AHEAD) {
                let blk = &self.blocks[nb as usize];
                prefetch(&blk.slot[nl as usize]);
                prefetch_address(blk.items.as_ptr_range().end as usize, 1);
            }
            around.segments(k, |j| placed[j as usize], &mut candidates);
            let (c, n) = (wide(&centers[i as usize]), wide(&normals[i as usize]));
            let mut best: Option<(f64, u32)> = None;
            for &id in &candidates {
                let st = &self.segments[id as usize].stats;
                if st.count == 0 || !self.accepts_growth(st.count) {
                    continue;
                }
                let model = models[id as usize].get_or_insert_with(|| st.cost_model(self.cfg.eps, self.cfg.nu));
                let cost = model.cost(&c, &n);
                if cost <= self.gate && best.is_none_or(|(bc, _)| cost < bc) {
                    best = Some((cost, id));
                }
            }
            match best {
                Some((_, id)) => {
                    touch(&mut before, &self.segments, id);
                    models[id as usize] = None;
                    placed[k] = id;
                    self.add_element(b, local, centers[i as usize], normals[i as usize], id);
                }
                None => {
                    rest_at[k] = rest.len() as u32;
                    rest.push((b, local, i));
                    rest_new.push(k);
                }
            }
        }

        // 3. The rest: grouped among themselves, each group a new segment (or, if too
        //    small, absorbed by the cheapest bordering segment).
        let mut created = Vec::new();
        let min_size = self.cfg.min_size.unwrap_or((self.cfg.expected_size / 2.0).floor() as u32);
        if !rest.is_empty() {
            // The graph of batch QPOS among them: the 26-neighbour pairs (i < j).
            let mut pairs = Vec::with_capacity(rest.len() * 8);
            for (k, &r) in rest_at.iter().enumerate().filter(|(_, &r)| r != NONE) {
                let later = around.new_voxels(k).filter(|&j| j as usize > k).map(|j| rest_at[j as usize]);
                pairs.extend(later.filter(|&q| q != NONE).map(|q| (r, q)));
            }
            let units: Vec<[f64; 3]> = rest.iter().map(|r| unit_normal(&wide(&normals[r.2 as usize]))).collect();
            let pos = |k: u32| wide(&centers[rest[k as usize].2 as usize]);
            let edges = sort_pairs_by_weight(&pairs, |i, j| {
                edge_weight(&pos(i), &units[i as usize], &pos(j), &units[j as usize])
            });
            let groups = merge_by_size(rest.len(), &edges, &self.cfg);
            // The members of each group, ascending: group g is `member[first[g]..first[g + 1]]`.
            let count = groups.iter().max().map_or(0, |&m| m as usize + 1);
            let mut first = vec![0usize; count + 1];
            for &g in &groups {
                first[g as usize + 1] += 1;
            }
            for g in 0..count {
                first[g + 1] += first[g];
            }
            let mut next = first.clone();
            let mut member = vec![0usize; groups.len()];
            for (k, &g) in groups.iter().enumerate() {
                member[next[g as usize]] = k;
                next[g as usize] += 1;
            }
            for g in 0..count {
                let group = &member[first[g]..first[g + 1]];
                let mut target = None;
                if group.len() < min_size as usize {
                    let mut best: Option<(f64, u32)> = None;
                    for &k in group {
                        let i = rest[k].2;
                        // Around it: the elements, and the new voxels placed so far.
                        around.segments(rest_new[k], |j| placed[j as usize], &mut candidates);
                        for &id in &candidates {
                            if models.len() <= id as usize {
                                models.resize(self.segments.len(), None);
                            }
                            let st = &self.segments[id as usize].stats;
                            let model =
                                models[id as usize].get_or_insert_with(|| st.cost_model(self.cfg.eps, self.cfg.nu));
                            let c = model.cost(&wide(&centers[i as usize]), &wide(&normals[i as usize]));
                            if best.is_none_or(|(bc, bid)| c < bc || (c == bc && id < bid)) {
                                best = Some((c, id));
                            }
                        }
                    }
                    target = best.map(|b| b.1);
                }
                let id = match target {
                    Some(id) => {
                        touch(&mut before, &self.segments, id);
                        models[id as usize] = None;
                        id
                    }
                    None => {
                        let id = self.new_segment();
                        created.push(id);
                        id
                    }
                };
                for &k in group {
                    let (b, local, i) = rest[k];
                    placed[rest_new[k]] = id;
                    self.add_element(b, local, centers[i as usize], normals[i as usize], id);
                }
            }
        }

        // 4. Segments left below the minimum size join the bordering segment they fit best
        //    (by the cost of their centroid and normal), when it is within the gate and the
        //    union stays below 1.5 times the expected size.
        let mut small: Vec<u32> = created
            .iter()
            .copied()
            .chain(before.ids())
            .filter(|&id| self.stats(id).is_some_and(|s| s.count < min_size))
            .collect();
        small.sort_unstable();
        small.dedup();
        for id in small {
            let Some(st) = self.stats(id).copied() else { continue };
            if st.count >= min_size {
                continue;
            }
            let mut bordering: Vec<u32> = Vec::new();
            for &(b, _) in &self.segments[id as usize].blocks {
                for e in self.blocks[b as usize].items.iter().filter(|e| e.segment == id) {
                    self.neighbour_segments(b, e.local, id, &mut candidates);
                    bordering.extend(&candidates);
                }
            }
            bordering.sort_unstable();
            bordering.dedup();
            let centroid: [f64; 3] = st.mean().into();
            let normal: [f64; 3] = st.normal().into();
            let mut best: Option<(f64, u32)> = None;
            for other in bordering {
                let os = &self.segments[other as usize].stats;
                if (os.count + st.count) as f64 > 1.5 * self.cfg.expected_size {
                    continue;
                }
                let c = self.cost(os, &centroid, &normal);
                if c <= self.gate && best.is_none_or(|(bc, _)| c < bc) {
                    best = Some((c, other));
                }
            }
            let Some((_, target)) = best else { continue };
            touch(&mut before, &self.segments, target);
            touch(&mut before, &self.segments, id);
            let moved = std::mem::take(&mut self.segments[id as usize]);
            for &(b, n) in &moved.blocks {
                self.blocks[b as usize].relabel(id, target);
                self.segments[target as usize].count_in(b, n as i32);
            }
            self.segments[target as usize].stats.merge(&moved.stats);
        }

        // 4b. Segments that grew far beyond the expected size (small groups keep joining
        //     them when updates are frequent) are split as batch QPOS would group them.
        let split_above = SPLIT_FACTOR * self.cfg.expected_size;
        let mut large: Vec<u32> =
            before.ids().filter(|&id| self.stats(id).is_some_and(|s| s.count as f64 > split_above)).collect();
        large.sort_unstable();
        for id in large {
            touch(&mut before, &self.segments, id);
            let pieces = self.split(id, min_size);
            created.extend(pieces);
        }

        // 5. Boundary clean-up on the touched segments that changed shape since their last
        //    one, as in batch QPOS: elements of segments of at least the expected size
        //    move to the bordering segment (or stay) by the lowest cost, judged against the
        //    statistics before the moves.
        self.cleaned_last = 0;
        if self.cfg.cleanup {
            let mut ids: Vec<u32> = created.iter().copied().chain(before.ids()).collect();
            ids.sort_unstable();
            ids.dedup();
            ids.retain(|&id| {
                let s = &self.segments[id as usize];
                s.stats.count as f64 >= self.cfg.expected_size && !s.settled.is_some_and(|t| t.holds(&s.stats))
            });
            self.cleaned_last = ids.len();
            let models: Vec<Option<CostModel>> = self
                .segments
                .par_iter()
                .map(|s| (s.stats.count > 0).then(|| s.stats.cost_model(self.cfg.eps, self.cfg.nu)))
                .collect();
            // Block by block (in key order), so that the blocks around each are read once.
            let mut cleaned = vec![false; self.segments.len()];
            let mut blocks: Vec<u32> = Vec::new();
            for &id in &ids {
                cleaned[id as usize] = true;
                blocks.extend(self.segments[id as usize].blocks.iter().map(|b| b.0));
            }
            // Each block once, then in key order: deduplicated by slot first, and the keys
            // (which sit in the blocks, far apart in memory) read once each, not at every
            // comparison of the sort (that was a twentieth of an update).
            blocks.sort_unstable();
            blocks.dedup();
            let mut keyed: Vec<(BlockKey, u32)> = blocks.iter().map(|&b| (self.blocks[b as usize].key, b)).collect();
            keyed.sort_unstable();
            let blocks: Vec<u32> = keyed.into_iter().map(|(_, b)| b).collect();
            // Each task fills one list of moves over a run of blocks, in block order, and
            // reuses one scratch list (two lists per block were allocations per block).
            let moves: Vec<Vec<(u32, u16, u32, u32)>> = (0..blocks.len())
                .into_par_iter()
                .fold(
                    || (Vec::new(), Vec::new()),
                    |(mut out, mut bordering), i| {
                        let b = blocks[i];
                        let window = self.window_segments(b);
                        // The elements are visited in storage order, scattered over the
                        // block: its segment array and elements are requested at once first.
                        prefetch_lines(window[13]);
                        prefetch_lines(&self.blocks[b as usize].items);
                        if let Some(&next) = blocks.get(i + 1) {
                            prefetch_lines(&self.blocks[next as usize].segment);
                            prefetch_lines(&self.blocks[next as usize].items);
                        }
                        for e in self.blocks[b as usize].items.iter().filter(|e| cleaned[e.segment as usize]) {
                            let id = e.segment;
                            distinct_segments(&Self::neighbour_ids_in(&window, e.local), id, &mut bordering);
                            if bordering.is_empty() {
                                continue; // interior element
                            }
                            let own = models[id as usize].expect("cleaned segment exists");
                            let (p, n) = (e.pos(), e.normal());
                            let mut best = (own.cost(&p, &n), id);
                            for &other in &bordering {
                                let m = models[other as usize].expect("element's segment exists");
                                let c = m.cost(&p, &n);
                                if c < best.0 {
                                    best = (c, other);
                                }
                            }
                            if best.1 != id {
                                out.push((b, e.local, id, best.1));
                            }
                        }
                        (out, bordering)
                    },
                )
                .map(|(out, _)| out)
                .collect();
            for (b, local, from, to) in moves.into_iter().flatten() {
                touch(&mut before, &self.segments, from);
                touch(&mut before, &self.segments, to);
                self.move_element(b, local, from, to);
            }
            for &id in &ids {
                let s = &mut self.segments[id as usize];
                s.settled = (s.stats.count > 0).then(|| Settled::of(&s.stats));
            }
        }

        // Segments created and emptied within this update never existed for the caller.
        created.retain(|&id| {
            let alive = self.segments[id as usize].stats.count > 0;
            if !alive {
                before.forget(id);
            }
            alive
        });

        // 6. What changed.
        let mut changes = SegmentChanges { created, ..Default::default() };
        let mut ids: Vec<u32> = before.ids().collect();
        ids.sort_unstable();
        for id in ids {
            let now = self.segments[id as usize].stats;
            if now.count == 0 {
                if before.get(id).count > 0 {
                    changes.removed.push(id);
                }
                self.segments[id as usize] = Segment::default();
            } else if now != *before.get(id) && !changes.created.contains(&id) {
                changes.changed.push(id);
            }
        }
        self.live = self.live + changes.created.len() - changes.removed.len();
        self.updates += 1;
        for &id in changes.created.iter().chain(&changes.changed) {
            self.segments[id as usize].generation = self.updates;
        }
        Ok(changes)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fusing_alongside_the_update_equals_fusing_then_updating() {
        use crate::camera::Intrinsics;
        use crate::map::{MapConfig, ProbabilityImage};
        use crate::synthetic::{render, trajectory, Scene, SceneConfig};
        let scene = Scene::generate(5, &SceneConfig::default());
        let k = Intrinsics::scannet_like(80, 60);
        let cfg = QposConfig { expected_size: 20.0, ..Default::default() };
        let (mut map_a, mut map_b) =
            (VoxelMap::new(MapConfig::default()).unwrap(), VoxelMap::new(MapConfig::default()).unwrap());
        let (mut qa, mut qb) =
            (IncrementalQpos::new(cfg.clone(), 9.0).unwrap(), IncrementalQpos::new(cfg, 9.0).unwrap());
        let mut since = 0;
        for (i, pose) in trajectory::walk(&scene, 40, &Default::default()).iter().enumerate().step_by(4) {
            let r = render::render(&scene, &k, pose);
            let blocks = map_a.integrate(&r.depth, Some(&r.color), &k, pose).unwrap().blocks;
            map_b.integrate(&r.depth, Some(&r.color), &k, pose).unwrap();
            let probs: Vec<f32> = (0..80 * 60 * 21).map(|j| ((j * 7 + i) % 11) as f32 + 0.5).collect();
            let img = ProbabilityImage { data: &probs, width: 80, height: 60, classes: 21 };
            let fa = map_a.fuse_in(&img, &r.depth, &k, pose, 0.05, Some(&blocks)).unwrap();
            let ca = qa.update_from_map(&map_a, since, 1.0).unwrap();
            let fusion =
                Fusion { probs: &img, depth: &r.depth, intrinsics: &k, pose, tolerance: 0.05, blocks: Some(&blocks) };
            let (cb, fb, _) = qb.update_from_map_and_fuse(&mut map_b, since, 1.0, &fusion).unwrap();
            assert_eq!((ca, fa.voxels, fa.blocks, fa.revision), (cb, fb.voxels, fb.blocks, fb.revision));
            since = map_a.revision();
        }
        assert!(qa.segment_count() > 20);
        assert_eq!(qa.assignments(true), qb.assignments(true));
        let (sa, sb) = (map_a.surface(1.0, 0), map_b.surface(1.0, 0));
        assert!(sa.probs == sb.probs && sa.voxels == sb.voxels && !sa.voxels.is_empty());

        // Inputs fusion refuses are refused before anything changes.
        let pose = trajectory::walk(&scene, 40, &Default::default())[39];
        let r = render::render(&scene, &k, &pose);
        map_b.integrate(&r.depth, None, &k, &pose).unwrap();
        let (revision, updates) = (map_b.revision(), qb.updates());
        let few = vec![0.5f32; 80 * 60 * 3];
        let img = ProbabilityImage { data: &few, width: 80, height: 60, classes: 3 };
        let fusion =
            Fusion { probs: &img, depth: &r.depth, intrinsics: &k, pose: &pose, tolerance: 0.05, blocks: None };
        let err = qb.update_from_map_and_fuse(&mut map_b, since, 1.0, &fusion).unwrap_err();
        assert!(err.to_string().contains("classes"), "{err}");
        assert_eq!((map_b.revision(), qb.updates()), (revision, updates));
    }

    #[test]
    fn following_the_changed_region_equals_updating_with_the_whole_ring() {
        // update_from_map reads only the face layers of the blocks around a change; the
        // same updates with every surface voxel of those blocks give the same segments.
        use crate::synthetic::{render, trajectory, Scene, SceneConfig};
        let scene = Scene::generate(5, &SceneConfig::default());
        let k = crate::camera::Intrinsics::scannet_like(80, 60);
        let cfg = QposConfig { expected_size: 20.0, ..Default::default() };
        let mut map = VoxelMap::new(crate::map::MapConfig::default()).unwrap();
        let (mut region, mut whole) =
            (IncrementalQpos::new(cfg.clone(), 9.0).unwrap(), IncrementalQpos::new(cfg, 9.0).unwrap());
        let (mut since, mut partial) = (0, 0);
        for pose in trajectory::walk(&scene, 60, &Default::default()).iter().step_by(3) {
            let r = render::render(&scene, &k, pose);
            map.integrate(&r.depth, None, &k, pose).unwrap();
            let ring = map.changed_blocks_and_neighbours(since);
            partial += map.changed_region(since).iter().filter(|(_, m)| *m != ALL_VOXELS).count();
            let s = map.surface_in(1.0, &ring);
            let want = whole.update(&ring, &s.voxels, &s.centers, &s.normals).unwrap();
            assert_eq!(region.update_from_map(&map, since, 1.0).unwrap(), want);
            since = map.revision();
        }
        assert!(partial > 100 && region.segment_count() > 20, "{partial} blocks read in part");
        assert_eq!(region.assignments(true), whole.assignments(true));
    }

    #[test]
    fn updates_from_two_maps_and_from_lists_in_turn_equal_updates_from_lists() {
        // Updates from a map find their blocks by the map's slots: another map (the same
        // keys at other slots), and blocks that `update` adds in between, must not mislead
        // them. `lists` takes every update through `update`, which looks blocks up by key.
        use crate::map::MapConfig;
        use crate::synthetic::{render, trajectory, Scene, SceneConfig};
        let scene = Scene::generate(5, &SceneConfig::default());
        let k = crate::camera::Intrinsics::scannet_like(80, 60);
        let cfg = QposConfig { expected_size: 20.0, ..Default::default() };
        let (mut q, mut lists) =
            (IncrementalQpos::new(cfg.clone(), 9.0).unwrap(), IncrementalQpos::new(cfg, 9.0).unwrap());
        let follow = |q: &mut IncrementalQpos, lists: &mut IncrementalQpos, map: &VoxelMap, since: u64| {
            let ring = map.changed_blocks_and_neighbours(since);
            let s = map.surface_in(1.0, &ring);
            let want = lists.update(&ring, &s.voxels, &s.centers, &s.normals).unwrap();
            assert_eq!(q.update_from_map(map, since, 1.0).unwrap(), want);
        };
        let see = |map: &mut VoxelMap, pose: &crate::camera::Pose| {
            let r = render::render(&scene, &k, pose);
            map.integrate(&r.depth, None, &k, pose).unwrap();
        };
        let poses: Vec<_> = trajectory::walk(&scene, 40, &Default::default()).into_iter().step_by(4).collect();
        // Map a follows the walk forwards, key-frame by key-frame.
        let mut a = VoxelMap::new(MapConfig::default()).unwrap();
        for pose in &poses[..5] {
            let since = a.revision();
            see(&mut a, pose);
            follow(&mut q, &mut lists, &a, since);
        }
        // Map b sees the walk backwards, so its slots hold other blocks; all of it at once,
        // as the elements outside a change must be the map's surface.
        let mut b = VoxelMap::new(MapConfig::default()).unwrap();
        poses.iter().rev().for_each(|pose| see(&mut b, pose));
        let slots = |m: &VoxelMap| m.changed_region_slots(0).iter().take(20).map(|r| r.0).collect::<Vec<_>>();
        assert_ne!(slots(&a), slots(&b), "the maps allocate blocks in the same order");
        follow(&mut q, &mut lists, &b, 0);
        // A block of b without surface, which the last update listed empty: `update` gives
        // it elements, and the next update from b, where it is empty again, removes them.
        let since = b.revision();
        see(&mut b, &poses[0]);
        let again = MapSurface::read(&b, since, 1.0).unwrap();
        let (empty, _) = (again.blocks.iter())
            .find(|(key, list)| list.is_empty() && !q.block_index.contains_key(key))
            .expect("a changed block without surface");
        let vox: Vec<Voxel> = (0..64).map(|i| VoxelMap::voxel_at(empty, i)).collect();
        let centers: Vec<[f32; 3]> = vox.iter().map(|v| v.map(|c| c as f32 * 0.02)).collect();
        let normals = vec![[0.0, 0.0, 1.0]; vox.len()];
        assert_eq!(
            q.update(&[empty], &vox, &centers, &normals).unwrap(),
            lists.update(&[empty], &vox, &centers, &normals).unwrap()
        );
        assert!(q.segment_of(&vox[0]).is_some());
        follow(&mut q, &mut lists, &b, since);
        assert_eq!(q.segment_of(&vox[0]), None);
        // Back to map a: all of it (the elements outside a change must be its surface),
        // then a change.
        follow(&mut q, &mut lists, &a, 0);
        let since = a.revision();
        poses[5..].iter().for_each(|pose| see(&mut a, pose));
        follow(&mut q, &mut lists, &a, since);
        assert!(q.segment_count() > 20);
        assert_eq!(q.assignments(true), lists.assignments(true));
    }

    fn plane(xs: std::ops::Range<i64>) -> (Vec<Voxel>, Vec<[f32; 3]>, Vec<[f32; 3]>) {
        let vox: Vec<Voxel> = xs.flat_map(|x| (0..16i64).map(move |y| [x, y, 0])).collect();
        let c = vox.iter().map(|v| [v[0] as f32 * 0.02, v[1] as f32 * 0.02, 0.0]).collect();
        let n = vec![[0.0, 0.0, 1.0]; vox.len()];
        (vox, c, n)
    }

    fn blocks_of(vox: &[Voxel]) -> Vec<BlockKey> {
        let mut b: Vec<BlockKey> = vox.iter().map(|v| split(v).0).collect();
        b.sort_unstable();
        b.dedup();
        b
    }

    #[test]
    fn bad_updates_are_refused_with_one_message_and_change_nothing() {
        let (vox, c, n) = plane(0..12);
        let mut q = IncrementalQpos::new(QposConfig::default(), 9.0).unwrap();
        q.update(&blocks_of(&vox), &vox, &c, &n).unwrap();
        let state = (q.assignments(true), q.segment_count(), q.updates());
        // A second strip in the next blocks, spoilt in one way at a time.
        let (v2, c2, n2) = plane(16..24);
        let b2 = blocks_of(&v2);
        let twice: Vec<Voxel> = [v2.clone(), vec![v2[3]]].concat();
        let (c_twice, n_twice) = ([c2.clone(), vec![c2[3]]].concat(), [n2.clone(), vec![n2[3]]].concat());
        let mut nan = c2.clone();
        nan[5][1] = f32::NAN;
        type Case<'a> = (&'a [BlockKey], &'a [Voxel], &'a [[f32; 3]], &'a [[f32; 3]], &'a str);
        let cases: [Case; 4] = [
            (&b2[1..], &v2, &c2, &n2, "lies outside the changed blocks"),
            (&b2, &twice, &c_twice, &n_twice, "is listed twice"),
            (&b2, &v2, &nan, &n2, "non-finite centre or normal"),
            (&b2, &v2, &c2[1..], &n2, "one row per voxel"),
        ];
        for (blocks, voxels, centers, normals, message) in cases {
            let err = q.update(blocks, voxels, centers, normals).unwrap_err().to_string();
            assert!(err.contains(message), "{err:?} should say {message:?}");
            assert_eq!((q.assignments(true), q.segment_count(), q.updates()), state, "after {message:?}");
        }
        q.update(&b2, &v2, &c2, &n2).unwrap();
        assert_eq!(q.element_count(), vox.len() + v2.len());
    }

    #[test]
    fn the_clean_up_skips_segments_that_kept_their_shape() {
        let (vox, c, mut n) = plane(0..24);
        let blocks = blocks_of(&vox);
        let mut q = IncrementalQpos::new(QposConfig::default(), 9.0).unwrap();
        q.update(&blocks, &vox, &c, &n).unwrap();
        let cleaned = q.cleaned_last;
        assert!(cleaned > 0);
        // One element of the largest segment turns by 3 degrees (above the 2 degrees at
        // which elements update), which touches its segment; that update also splits a
        // segment of more than twice the expected size (on an exactly flat plane the
        // merges sweep wide) and cleans what the first clean-up's moves brought up to
        // the expected size. Turned back, the element touches its segment again, whose
        // normal turns by a fraction of a degree: it is not cleaned again.
        let size = |q: &IncrementalQpos, k: usize| q.stats(q.segment_of(&vox[k]).unwrap()).unwrap().count;
        let k = (0..vox.len()).max_by_key(|&k| (size(&q, k), std::cmp::Reverse(k))).unwrap();
        let (tilt, flat) = (3f32.to_radians(), n[k]);
        n[k] = [tilt.sin(), 0.0, tilt.cos()];
        q.update(&blocks, &vox, &c, &n).unwrap();
        let id = q.segment_of(&vox[k]).unwrap();
        assert!(size(&q, k) >= 70, "{}", size(&q, k));
        n[k] = flat;
        let ch = q.update(&blocks, &vox, &c, &n).unwrap();
        assert_eq!(ch.changed, vec![id]);
        assert_eq!(q.cleaned_last, 0);
        // Five of its elements leave the surface: it has changed shape and is cleaned.
        let members: Vec<usize> = (0..vox.len()).filter(|&j| q.segment_of(&vox[j]) == Some(id)).collect();
        let gone: Vec<usize> = members.iter().copied().step_by(members.len() / 5).take(5).collect();
        let keep = |j: &usize| !gone.contains(j);
        let pick = |xs: &[[f32; 3]]| (0..xs.len()).filter(keep).map(|j| xs[j]).collect::<Vec<_>>();
        let v2: Vec<Voxel> = (0..vox.len()).filter(keep).map(|j| vox[j]).collect();
        q.update(&blocks, &v2, &pick(&c), &pick(&n)).unwrap();
        assert!(q.cleaned_last >= 1);
        assert!(q.cleaned_last < cleaned, "only the segments the removal reshaped");
    }

    #[test]
    fn segments_fed_a_strip_at_a_time_are_split_near_the_expected_size() {
        // A 16-voxel-wide floor revealed one column per update: each column is too small
        // to be a segment of its own and joins one beside it, which would grow without
        // bound; segments above twice the expected size are split. The normals are a
        // little noisy, as a map's are (on an exactly flat floor all edges weigh the same,
        // and the size-driven merges sweep the floor into one piece of about twice the
        // expected size, as batch QPOS would).
        let normal = |v: &Voxel| {
            let h = (v[0] * 7919 + v[1] * 104729).rem_euclid(1000) as f32 / 1000.0;
            [0.05 * (std::f32::consts::TAU * h).cos(), 0.05 * (std::f32::consts::TAU * h).sin(), 1.0]
        };
        let cfg = QposConfig::default();
        let mut q = IncrementalQpos::new(cfg.clone(), 9.0).unwrap();
        let mut members: FxHashMap<u32, Vec<Voxel>> = FxHashMap::default();
        let mut splits = 0;
        for x in 0..64 {
            // All voxels of the blocks of column x (blocks are 8 voxels wide).
            let (v, c, _) = plane(x / 8 * 8..x + 1);
            let n: Vec<[f32; 3]> = v.iter().map(normal).collect();
            let ch = q.update(&blocks_of(&v), &v, &c, &n).unwrap();
            let mut now: FxHashMap<u32, Vec<Voxel>> = FxHashMap::default();
            for (v, id) in q.assignments(true) {
                now.entry(id).or_default().push(v);
            }
            let max = now.values().map(Vec::len).max().unwrap();
            // (Unsplit, the first segment reaches 192 voxels by column 11 and keeps growing.)
            assert!(max as f64 <= 2.5 * cfg.expected_size, "column {x}: a segment of {max}");
            // A split keeps the id on its largest piece and reports the others as created.
            let mut created: Vec<u32> = now.keys().filter(|id| !members.contains_key(id)).copied().collect();
            created.sort_unstable();
            assert_eq!(ch.created, created);
            let mut changed: Vec<u32> =
                now.iter().filter(|(id, m)| members.get(id).is_some_and(|old| old != *m)).map(|(id, _)| *id).collect();
            changed.sort_unstable();
            assert_eq!(ch.changed, changed);
            assert!(ch.removed.is_empty());
            for (id, m) in &now {
                let mut fresh = SegmentStats::default();
                for v in m {
                    fresh.add(&wide(&[v[0] as f32 * 0.02, v[1] as f32 * 0.02, 0.0]), &wide(&normal(v)));
                }
                assert!(fresh.approx_eq(q.stats(*id).unwrap(), 1e-9), "segment {id}");
            }
            splits += now.iter().filter(|(id, m)| members.get(id).is_some_and(|old| m.len() < old.len())).count();
            members = now;
        }
        assert!(splits > 0);
        // The floor (1024 voxels) ends in fewer segments than batch QPOS makes (9 against
        // 15: each piece grows again up to the split size), but in the same range.
        let (v, c, _) = plane(0..64);
        let n: Vec<[f32; 3]> = v.iter().map(normal).collect();
        let wide_all = |xs: &[[f32; 3]]| xs.iter().map(wide).collect::<Vec<_>>();
        let graph = super::super::Graph::from_voxels(&v, &wide_all(&c), &wide_all(&n), 26).unwrap();
        let batch = super::super::qpos::segment(&graph, &cfg).unwrap();
        let batch_count = *batch.iter().max().unwrap() as usize + 1;
        assert!(members.len() as f64 >= 0.5 * batch_count as f64, "{} segments, batch {batch_count}", members.len());
    }

    #[test]
    fn statistics_match_recomputation_and_changes_are_exact() {
        let mut q = IncrementalQpos::new(QposConfig::default(), 9.0).unwrap();
        let (v1, c1, n1) = plane(0..16);
        let ch = q.update(&blocks_of(&v1), &v1, &c1, &n1).unwrap();
        assert!(!ch.created.is_empty() && ch.changed.is_empty() && ch.removed.is_empty());
        // Grow the plane into new blocks, and drop the first 8 columns (they left the surface).
        let (v2, c2, n2) = plane(8..32);
        let mut blocks = blocks_of(&v2);
        blocks.extend(blocks_of(&v1));
        blocks.sort_unstable();
        blocks.dedup();
        let before: Vec<u32> = q.segment_ids();
        let ch = q.update(&blocks, &v2, &c2, &n2).unwrap();
        assert_eq!(q.element_count(), v2.len());
        for id in &ch.removed {
            assert!(before.contains(id) && q.stats(*id).is_none());
        }
        // Every segment's running sums equal a recomputation from its elements.
        let mut fresh: FxHashMap<u32, SegmentStats> = FxHashMap::default();
        let at: FxHashMap<Voxel, usize> = v2.iter().enumerate().map(|(i, v)| (*v, i)).collect();
        for (v, id) in q.assignments(true) {
            fresh.entry(id).or_default().add(&wide(&c2[at[&v]]), &wide(&n2[at[&v]]));
        }
        assert_eq!(fresh.len(), q.segment_count());
        for (id, st) in &fresh {
            assert!(st.approx_eq(q.stats(*id).unwrap(), 1e-9), "segment {id}");
        }
        // An update that changes nothing reports nothing.
        let ch = q.update(&blocks, &v2, &c2, &n2).unwrap();
        assert_eq!(ch, SegmentChanges::default());
        assert!(q.update(&[[0, 0, 0]], &[[100, 0, 0]], &[[0.0; 3]], &[[0.0, 0.0, 1.0]]).is_err());
    }
}

#[cfg(test)]
mod storage_tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use std::collections::{BTreeSet, HashMap};

    /// Everything the per-block storage keeps, checked against a plain recomputation.
    fn check(q: &IncrementalQpos, truth: &HashMap<Voxel, ([f32; 3], [f32; 3])>) {
        let assigned: HashMap<Voxel, u32> = q.assignments(true).into_iter().collect();
        assert_eq!(assigned.len(), truth.len());
        assert_eq!(q.element_count(), truth.len());
        let mut counts: HashMap<(u32, u32), u32> = HashMap::new();
        let mut fresh: HashMap<u32, SegmentStats> = HashMap::new();
        for (b, blk) in q.blocks.iter().enumerate() {
            if b as u32 != NO_BLOCK {
                assert_eq!(q.block_index[&blk.key], b as u32);
            }
            for (k, &w) in blk.window.iter().enumerate().filter(|_| b as u32 != NO_BLOCK) {
                let o = [(k % 3) as i32 - 1, ((k / 3) % 3) as i32 - 1, (k / 9) as i32 - 1];
                let key = [blk.key[0] + o[0], blk.key[1] + o[1], blk.key[2] + o[2]];
                assert_eq!(w, q.block_index.get(&key).copied().unwrap_or(NO_BLOCK), "window of {:?}", blk.key);
            }
            for local in 0..BLOCK_VOXELS as u16 {
                match blk.get(local) {
                    Some(e) => {
                        assert_eq!(e.local, local);
                        assert_eq!(blk.segment[local as usize], e.segment);
                        let v = blk.voxel(local);
                        assert_eq!(assigned[&v], e.segment);
                        assert_eq!(truth[&v], (e.pos, e.normal));
                        *counts.entry((e.segment, b as u32)).or_default() += 1;
                        fresh.entry(e.segment).or_default().add(&e.pos(), &e.normal());
                    }
                    None => assert_eq!(blk.segment[local as usize], NONE),
                }
            }
        }
        assert_eq!(q.segment_ids(), fresh.keys().copied().collect::<BTreeSet<_>>().into_iter().collect::<Vec<_>>());
        assert_eq!(q.segment_count(), fresh.len());
        for (id, st) in &fresh {
            assert!(st.approx_eq(q.stats(*id).unwrap(), 1e-9), "segment {id}");
            let mut listed: Vec<(u32, u32)> = q.segments[*id as usize].blocks.clone();
            listed.sort_unstable();
            let mut want: Vec<(u32, u32)> =
                counts.iter().filter(|((s, _), _)| s == id).map(|((_, b), n)| (*b, *n)).collect();
            want.sort_unstable();
            assert_eq!(listed, want, "blocks of segment {id}");
        }
        // Neighbour lookups agree with the 26 neighbours of the plain assignment.
        let mut out = Vec::new();
        for (v, id) in &assigned {
            let (key, local) = split(v);
            q.neighbour_segments(q.block_index[&key], local, *id, &mut out);
            let mut want: Vec<u32> = (-1..=1i64)
                .flat_map(|x| (-1..=1i64).flat_map(move |y| (-1..=1i64).map(move |z| [v[0] + x, v[1] + y, v[2] + z])))
                .filter_map(|n| assigned.get(&n).copied())
                .filter(|s| s != id)
                .collect();
            want.sort_unstable();
            want.dedup();
            assert_eq!(out, want, "neighbours of {v:?}");
        }
    }

    #[test]
    fn block_storage_stays_consistent_through_random_updates() {
        // A bumpy sheet around the origin (negative coordinates, many blocks), redrawn a
        // little differently each update: voxels leave, arrive, turn and move.
        let mut rng = rand_pcg::Pcg64::seed_from_u64(5);
        let mut q = IncrementalQpos::new(QposConfig { expected_size: 20.0, ..Default::default() }, 9.0).unwrap();
        let mut truth: HashMap<Voxel, ([f32; 3], [f32; 3])> = HashMap::new();
        for step in 0..12 {
            let (x0, x1) = (-20 + step, 4 + 2 * step);
            let mut voxels = Vec::new();
            let mut now = HashMap::new();
            for x in x0..x1 {
                for y in -12..12i64 {
                    let z = ((x as f64 * 0.3).sin() * 3.0 + rng.random_range(-0.6..0.6)).round() as i64;
                    let v = [x, y, z];
                    let t = rng.random_range(-0.2..0.2f32);
                    let n = [t.sin(), 0.0, t.cos()];
                    // Some centres move a little between updates (off the voxel centre and back).
                    let nudge = if rng.random_bool(0.1) { 0.003 } else { 0.0 };
                    let p = [x as f32 * 0.02 + nudge, y as f32 * 0.02, z as f32 * 0.02];
                    if now.insert(v, (p, n)).is_none() {
                        voxels.push(v);
                    }
                }
            }
            let mut blocks: BTreeSet<BlockKey> = now.keys().chain(truth.keys()).map(|v| split(v).0).collect();
            blocks.insert([40, 40, 40]); // a changed block with nothing in it
            let blocks: Vec<BlockKey> = blocks.into_iter().collect();
            let c: Vec<[f32; 3]> = voxels.iter().map(|v| now[v].0).collect();
            let n: Vec<[f32; 3]> = voxels.iter().map(|v| now[v].1).collect();
            q.update(&blocks, &voxels, &c, &n).unwrap();
            // Elements whose normal turned by less than the tolerance keep their old one.
            for (v, (p, nn)) in &now {
                let keep = truth.get(v).filter(|(op, on)| {
                    let (on, nn) = (wide(on), wide(nn));
                    op == p && on[0] * nn[0] + on[1] * nn[1] + on[2] * nn[2] >= NORMAL_TOLERANCE_COS
                });
                if keep.is_none() {
                    truth.insert(*v, (*p, *nn));
                }
            }
            truth.retain(|v, _| now.contains_key(v));
            check(&q, &truth);
        }
    }

    #[test]
    fn voxel_order_is_the_order_of_the_coordinates() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(7);
        // Negative and positive coordinates around the origin and far from it (packed as
        // offsets), and spans too wide to pack with the count (sorted as triples).
        for (offset, span) in [(0i64, 40i64), (1 << 40, 40), (-(1 << 50), 1 << 12), (0, 1 << 19), (7, 1 << 30)] {
            let mut voxels: BTreeSet<Voxel> = BTreeSet::new();
            while voxels.len() < 3000 {
                let near = [0; 3].map(|_| offset + rng.random_range(-40..40i64));
                let wide = [0; 3].map(|_| offset + rng.random_range(-span..span));
                voxels.insert(if rng.random_bool(0.1) { wide } else { near });
            }
            let mut voxels: Vec<Voxel> = voxels.into_iter().collect();
            let sorted = voxels.clone();
            voxels.reverse();
            voxels.swap(0, 1500);
            let order = in_voxel_order(&voxels);
            assert_eq!(order.iter().map(|&k| voxels[k]).collect::<Vec<_>>(), sorted, "offset {offset}, span {span}");
        }
    }

    #[test]
    fn distinct_segments_are_the_other_ids_ascending_once() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(9);
        let mut out = Vec::new();
        for case in 0..2000 {
            // Few distinct values, so that repeats, NONE and the excluded id all occur.
            let pick = |rng: &mut rand_pcg::Pcg64| [NONE, 5, 5, 5, 7, 9, 2][rng.random_range(0..7)];
            let ids: [u32; 26] = std::array::from_fn(|_| pick(&mut rng));
            let exclude = [5, 7, NONE][case % 3];
            distinct_segments(&ids, exclude, &mut out);
            let want: Vec<u32> = ids
                .iter()
                .copied()
                .filter(|&id| id != NONE && id != exclude)
                .collect::<BTreeSet<_>>()
                .into_iter()
                .collect();
            assert_eq!(out, want, "{ids:?} without {exclude}");
        }
    }

    #[test]
    fn neighbourhoods_of_new_voxels_are_the_segments_and_new_voxels_around_them() {
        // Elements in some blocks, and new voxels among and around them (across block
        // borders, negative coordinates too): read through the block windows, the new
        // voxels around each are its 26-neighbour edges in the graph of the new voxels
        // alone, and the segments around it those of the elements among its neighbours.
        let mut rng = rand_pcg::Pcg64::seed_from_u64(9);
        let mut q = IncrementalQpos::new(QposConfig { expected_size: 8.0, ..Default::default() }, 9.0).unwrap();
        let mut taken: BTreeSet<Voxel> = BTreeSet::new();
        let old: Vec<Voxel> = (0..400).map(|_| [0, 1, 2].map(|_| rng.random_range(-10..10i64))).collect();
        let old: Vec<Voxel> = old.into_iter().filter(|v| taken.insert(*v)).collect();
        let blocks: Vec<BlockKey> = old.iter().map(|v| split(v).0).collect::<BTreeSet<_>>().into_iter().collect();
        let c: Vec<[f32; 3]> = old.iter().map(|v| v.map(|x| x as f32 * 0.02)).collect();
        q.update(&blocks, &old, &c, &vec![[0.0, 0.0, 1.0]; old.len()]).unwrap();
        assert!(q.segment_count() > 10, "{} segments", q.segment_count());
        let new: Vec<Voxel> = (0..600).map(|_| [0, 1, 2].map(|_| rng.random_range(-12..12i64))).collect();
        let new: Vec<Voxel> = new.into_iter().filter(|v| taken.insert(*v)).collect();
        let slots: Vec<(u32, u16, u32)> = new
            .iter()
            .map(|v| {
                let (key, local) = split(v);
                (q.block_slot(key), local, 0)
            })
            .collect();
        let around = q.neighbourhoods(&slots);
        let mut pairs: Vec<(u32, u32)> = (0..new.len())
            .flat_map(|k| around.new_voxels(k).filter(move |&j| j as usize > k).map(move |j| (k as u32, j)))
            .collect();
        pairs.sort_unstable();
        let c: Vec<[f64; 3]> = new.iter().map(|v| v.map(|x| x as f64 * 0.02)).collect();
        let graph = crate::segment::Graph::from_voxels(&new, &c, &vec![[0.0, 0.0, 1.0]; new.len()], 26).unwrap();
        let mut want: Vec<(u32, u32)> = graph.edges.iter().map(|e| (e.0, e.1)).collect();
        want.sort_unstable();
        assert!(want.len() > 100, "{} pairs", want.len());
        assert_eq!(pairs, want);
        // The segments around each: of the old voxels among its 26 neighbours; and a new
        // voxel given a segment counts as one of it.
        let mut segments = Vec::new();
        let mut bordering = 0;
        for (k, v) in new.iter().enumerate() {
            let mut want: Vec<u32> = (0..27)
                .filter(|&n| n != 13)
                .filter_map(|n| q.segment_of(&[v[0] + n % 3 - 1, v[1] + (n / 3) % 3 - 1, v[2] + n / 9 - 1]))
                .collect::<BTreeSet<_>>()
                .into_iter()
                .collect();
            around.segments(k, |_| NONE, &mut segments);
            assert_eq!(segments, want, "around {v:?}");
            bordering += usize::from(want.len() > 1);
            if let Some(j) = around.new_voxels(k).next() {
                around.segments(k, |i| if i == j { 7 } else { NONE }, &mut segments);
                want.push(7);
                want.sort_unstable();
                want.dedup();
                assert_eq!(segments, want, "around {v:?}, with new voxel {j} in segment 7");
            }
        }
        assert!(bordering > 20, "{bordering} new voxels between segments");
        // The marks are gone: the blocks hold exactly the old elements.
        assert_eq!(q.element_count(), old.len());
        assert!(q.blocks.iter().all(|b| b.segment.iter().all(|&id| id == NONE || (id as usize) < q.segments.len())));
    }
}
