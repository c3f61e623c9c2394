//! Incremental QPOS for a live voxel map: after each map update only the changed surface
//! voxels are processed.
//!
//! - Voxels that left the surface leave their segment (statistics subtracted); voxels
//!   that stayed but moved or turned have their statistics replaced.
//! - New voxels first try to join a segment one of their (26-)neighbours belongs to: the
//!   cheapest by the clean-up cost C, if C is within `gate` and the segment is still
//!   below the expected size.
//! - The rest are grouped among themselves by the size-driven merges of batch QPOS and
//!   become new segments; groups below `min_size` join the cheapest bordering segment
//!   when there is one.
//! - Touched segments still below `min_size` merge into the bordering segment they fit
//!   best, when the cost is within the gate and the union is not too large.
//!
//! Segment ids are stable (a segment keeps its id while it has elements) and every update
//! reports exactly which segments were created, changed and removed. The boundary
//! clean-up of batch QPOS runs on the segments an update touched.

use std::collections::BTreeSet;

use nalgebra::{Matrix3, Vector3};
use rustc_hash::{FxHashMap, FxHashSet};

use super::graph::Graph;
use super::qpos::{merge_by_size, QposConfig};
use super::stats::SegmentStats;
use crate::map::BLOCK_SIDE;
use crate::{Error, Result};

type Voxel = [i64; 3];

/// Normals that turned by less than this (about 2 degrees) do not update their segment.
const NORMAL_TOLERANCE_COS: f64 = 0.9994;
type BlockKey = [i32; 3];

#[derive(Clone, Copy, Debug)]
struct Element {
    pos: [f64; 3],
    normal: [f64; 3],
    segment: u32,
}

/// What an update did to the segments.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct SegmentChanges {
    pub created: Vec<u32>,
    pub changed: Vec<u32>,
    pub removed: Vec<u32>,
}

pub struct IncrementalQpos {
    cfg: QposConfig,
    /// Largest clean-up cost at which a new voxel joins an existing segment.
    gate: f64,
    elements: FxHashMap<Voxel, Element>,
    by_block: FxHashMap<BlockKey, FxHashSet<Voxel>>,
    pub(super) segments: FxHashMap<u32, SegmentStats>,
    pub(super) members: FxHashMap<u32, FxHashSet<Voxel>>,
    next_id: u32,
}

fn block_of(v: &Voxel) -> BlockKey {
    let s = BLOCK_SIDE as i64;
    [v[0].div_euclid(s) as i32, v[1].div_euclid(s) as i32, v[2].div_euclid(s) as i32]
}

fn neighbours(v: &Voxel) -> impl Iterator<Item = Voxel> + '_ {
    (-1..=1i64).flat_map(move |x| {
        (-1..=1i64).flat_map(move |y| {
            (-1..=1i64).filter(move |&z| (x, y, z) != (0, 0, 0)).map(move |z| [v[0] + x, v[1] + y, v[2] + z])
        })
    })
}

impl IncrementalQpos {
    pub fn new(cfg: QposConfig, gate: f64) -> Result<Self> {
        cfg.validate()?;
        if !(gate.is_finite() && gate >= 0.0) {
            return Err(Error::invalid(format!("gate must be non-negative, got {gate}")));
        }
        Ok(IncrementalQpos {
            cfg,
            gate,
            elements: FxHashMap::default(),
            by_block: FxHashMap::default(),
            segments: FxHashMap::default(),
            members: FxHashMap::default(),
            next_id: 0,
        })
    }

    pub fn segment_count(&self) -> usize {
        self.segments.len()
    }

    pub fn element_count(&self) -> usize {
        self.elements.len()
    }

    /// Segment of voxel `v`, if it is a surface element.
    pub fn segment_of(&self, v: &Voxel) -> Option<u32> {
        self.elements.get(v).map(|e| e.segment)
    }

    pub fn stats(&self, id: u32) -> Option<&SegmentStats> {
        self.segments.get(&id)
    }

    /// All (voxel, segment) pairs, sorted by voxel.
    pub fn assignments(&self) -> Vec<(Voxel, u32)> {
        let mut out: Vec<(Voxel, u32)> = self.elements.iter().map(|(v, e)| (*v, e.segment)).collect();
        out.sort_unstable();
        out
    }

    /// A segment takes one more new voxel while it is below the expected size. (Both
    /// batch merge rules would let a segment absorb single voxels without bound: adding one
    /// element to a segment of any size lowers the mean size cost when it removes a singleton.)
    fn accepts_growth(&self, count: u32) -> bool {
        (count as f64) < self.cfg.expected_size
    }

    fn cost(&self, stats: &SegmentStats, p: &[f64; 3], n: &[f64; 3]) -> f64 {
        let inv =
            (stats.covariance() + Matrix3::identity() * self.cfg.eps).try_inverse().unwrap_or_else(Matrix3::zeros);
        let d = Vector3::from(*p) - stats.mean();
        (d.transpose() * inv * d)[0] + self.cfg.nu * (1.0 - Vector3::from(*n).dot(&stats.normal()).abs())
    }

    /// Applies a map update: `blocks` are the blocks that changed, and `voxels` (with
    /// `centers` and `normals`) all surface voxels those blocks now hold.
    pub fn update(
        &mut self,
        blocks: &[BlockKey],
        voxels: &[Voxel],
        centers: &[[f64; 3]],
        normals: &[[f64; 3]],
    ) -> Result<SegmentChanges> {
        if centers.len() != voxels.len() || normals.len() != voxels.len() {
            return Err(Error::invalid("voxels, centers and normals must have one row per voxel"));
        }
        let block_set: FxHashSet<BlockKey> = blocks.iter().copied().collect();
        let mut incoming: FxHashMap<Voxel, usize> = FxHashMap::default();
        for (i, v) in voxels.iter().enumerate() {
            if !block_set.contains(&block_of(v)) {
                return Err(Error::invalid(format!("voxel {v:?} lies outside the changed blocks")));
            }
            if centers[i].iter().chain(&normals[i]).any(|x| !x.is_finite()) {
                return Err(Error::invalid(format!("voxel {v:?} has a non-finite centre or normal")));
            }
            if incoming.insert(*v, i).is_some() {
                return Err(Error::invalid(format!("voxel {v:?} is listed twice")));
            }
        }
        // Statistics of every segment as it was before this update first touched it.
        let mut before: FxHashMap<u32, SegmentStats> = FxHashMap::default();
        let touch = |before: &mut FxHashMap<u32, SegmentStats>, segments: &FxHashMap<u32, SegmentStats>, id: u32| {
            if let Some(st) = segments.get(&id) {
                before.entry(id).or_insert(*st);
            }
        };

        // 1. Elements of the changed blocks that left the surface, or moved.
        let mut sorted_blocks: Vec<BlockKey> = block_set.iter().copied().collect();
        sorted_blocks.sort_unstable();
        for b in &sorted_blocks {
            let Some(old) = self.by_block.get(b) else { continue };
            let mut old: Vec<Voxel> = old.iter().copied().collect();
            old.sort_unstable();
            for v in old {
                let e = self.elements[&v];
                if let Some(&i) = incoming.get(&v) {
                    // Every integration nudges the normals of all voxels in view; below
                    // the tolerance the element (and so its segment) is left as it was.
                    let n = &normals[i];
                    let cos = n[0] * e.normal[0] + n[1] * e.normal[1] + n[2] * e.normal[2];
                    if centers[i] == e.pos && cos >= NORMAL_TOLERANCE_COS {
                        continue;
                    }
                }
                touch(&mut before, &self.segments, e.segment);
                let st = self.segments.get_mut(&e.segment).expect("element's segment exists");
                st.remove(&e.pos, &e.normal);
                match incoming.get(&v) {
                    Some(&i) => {
                        st.add(&centers[i], &normals[i]);
                        self.elements.insert(v, Element { pos: centers[i], normal: normals[i], segment: e.segment });
                    }
                    None => {
                        self.elements.remove(&v);
                        self.by_block.get_mut(b).expect("block listed").remove(&v);
                        self.members.get_mut(&e.segment).expect("segment has members").remove(&v);
                    }
                }
            }
        }

        // 2. New voxels join a bordering segment when cheap enough.
        let mut fresh: Vec<Voxel> = incoming.keys().filter(|v| !self.elements.contains_key(*v)).copied().collect();
        fresh.sort_unstable();
        let mut rest = Vec::new();
        for v in fresh {
            let i = incoming[&v];
            let candidates: BTreeSet<u32> =
                neighbours(&v).filter_map(|n| self.elements.get(&n).map(|e| e.segment)).collect();
            let mut best: Option<(f64, u32)> = None;
            for id in candidates {
                let st = &self.segments[&id];
                if st.count == 0 || !self.accepts_growth(st.count) {
                    continue;
                }
                let c = self.cost(st, &centers[i], &normals[i]);
                if c <= self.gate && best.is_none_or(|(bc, _)| c < bc) {
                    best = Some((c, id));
                }
            }
            match best {
                Some((_, id)) => {
                    touch(&mut before, &self.segments, id);
                    self.segments.get_mut(&id).expect("candidate exists").add(&centers[i], &normals[i]);
                    self.insert(v, centers[i], normals[i], id);
                }
                None => rest.push(v),
            }
        }

        // 3. The rest: grouped among themselves, each group a new segment (or, if too
        //    small, absorbed by the cheapest bordering segment).
        let mut created = Vec::new();
        if !rest.is_empty() {
            let idx: Vec<usize> = rest.iter().map(|v| incoming[v]).collect();
            let graph = Graph::from_voxels(
                &rest,
                &idx.iter().map(|&i| centers[i]).collect::<Vec<_>>(),
                &idx.iter().map(|&i| normals[i]).collect::<Vec<_>>(),
                26,
            )?;
            let groups = merge_by_size(&graph, &graph.sorted_edges(), &self.cfg);
            let count = groups.iter().max().map_or(0, |&m| m as usize + 1);
            let mut members: Vec<Vec<usize>> = vec![Vec::new(); count];
            for (k, &g) in groups.iter().enumerate() {
                members[g as usize].push(k);
            }
            let min_size = self.cfg.min_size.unwrap_or((self.cfg.expected_size / 2.0).floor() as u32) as usize;
            for group in members {
                let mut target = None;
                if group.len() < min_size {
                    let mut best: Option<(f64, u32)> = None;
                    for &k in &group {
                        let i = idx[k];
                        for n in neighbours(&rest[k]) {
                            if let Some(e) = self.elements.get(&n) {
                                let c = self.cost(&self.segments[&e.segment], &centers[i], &normals[i]);
                                if best.is_none_or(|(bc, bid)| c < bc || (c == bc && e.segment < bid)) {
                                    best = Some((c, e.segment));
                                }
                            }
                        }
                    }
                    target = best.map(|b| b.1);
                }
                let id = match target {
                    Some(id) => {
                        touch(&mut before, &self.segments, id);
                        id
                    }
                    None => {
                        let id = self.next_id;
                        self.next_id += 1;
                        self.segments.insert(id, SegmentStats::default());
                        created.push(id);
                        id
                    }
                };
                for &k in &group {
                    let i = idx[k];
                    self.segments.get_mut(&id).expect("segment exists").add(&centers[i], &normals[i]);
                    self.insert(rest[k], centers[i], normals[i], id);
                }
            }
        }

        // 4. Segments left below the minimum size join the bordering segment they fit best
        //    (by the cost of their centroid and normal), when it is within the gate and the
        //    union stays below 1.5 times the expected size.
        let min_size = self.cfg.min_size.unwrap_or((self.cfg.expected_size / 2.0).floor() as u32);
        let mut small: Vec<u32> = created
            .iter()
            .chain(before.keys())
            .copied()
            .filter(|id| self.segments.get(id).is_some_and(|s| s.count > 0 && s.count < min_size))
            .collect();
        small.sort_unstable();
        small.dedup();
        for id in small {
            let Some(st) = self.segments.get(&id).copied() else { continue };
            if st.count == 0 || st.count >= min_size {
                continue;
            }
            let mut bordering: BTreeSet<u32> = BTreeSet::new();
            for v in &self.members[&id] {
                for n in neighbours(v) {
                    if let Some(e) = self.elements.get(&n) {
                        if e.segment != id {
                            bordering.insert(e.segment);
                        }
                    }
                }
            }
            let centroid: [f64; 3] = st.mean().into();
            let normal: [f64; 3] = st.normal().into();
            let mut best: Option<(f64, u32)> = None;
            for other in bordering {
                let os = &self.segments[&other];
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
            let moved: Vec<Voxel> = self.members.remove(&id).expect("members").into_iter().collect();
            for v in &moved {
                self.elements.get_mut(v).expect("member is an element").segment = target;
            }
            self.members.get_mut(&target).expect("target members").extend(moved);
            self.segments.get_mut(&target).expect("target").merge(&st);
            *self.segments.get_mut(&id).expect("small") = SegmentStats::default();
        }
        // 5. Boundary clean-up on the touched segments, as in batch QPOS: elements of
        //    segments of at least the expected size move to the bordering segment (or stay)
        //    by the lowest cost, judged against the statistics before the moves.
        if self.cfg.cleanup {
            let mut ids: Vec<u32> = created.iter().chain(before.keys()).copied().collect();
            ids.sort_unstable();
            ids.dedup();
            let snapshot: FxHashMap<u32, SegmentStats> = self.segments.clone();
            let mut moves: Vec<(Voxel, u32, u32)> = Vec::new();
            for id in ids {
                let Some(st) = snapshot.get(&id) else { continue };
                if (st.count as f64) < self.cfg.expected_size {
                    continue;
                }
                let mut mine: Vec<Voxel> = self.members[&id].iter().copied().collect();
                mine.sort_unstable();
                for v in mine {
                    let e = self.elements[&v];
                    let mut best = (self.cost(st, &e.pos, &e.normal), id);
                    let bordering: BTreeSet<u32> = neighbours(&v)
                        .filter_map(|n| self.elements.get(&n).map(|o| o.segment))
                        .filter(|&o| o != id)
                        .collect();
                    for other in bordering {
                        let c = self.cost(&snapshot[&other], &e.pos, &e.normal);
                        if c < best.0 {
                            best = (c, other);
                        }
                    }
                    if best.1 != id {
                        moves.push((v, id, best.1));
                    }
                }
            }
            for (v, from, to) in moves {
                let e = self.elements[&v];
                touch(&mut before, &self.segments, from);
                touch(&mut before, &self.segments, to);
                self.segments.get_mut(&from).expect("from").remove(&e.pos, &e.normal);
                self.segments.get_mut(&to).expect("to").add(&e.pos, &e.normal);
                self.members.get_mut(&from).expect("from members").remove(&v);
                self.members.get_mut(&to).expect("to members").insert(v);
                self.elements.get_mut(&v).expect("element").segment = to;
            }
        }

        // Segments created and emptied within this update never existed for the caller.
        created.retain(|id| {
            let alive = self.segments.get(id).is_some_and(|s| s.count > 0);
            if !alive {
                self.segments.remove(id);
                self.members.remove(id);
                before.remove(id);
            }
            alive
        });

        // 6. What changed.
        let mut changes = SegmentChanges { created, ..Default::default() };
        let mut ids: Vec<u32> = before.keys().copied().collect();
        ids.sort_unstable();
        for id in ids {
            let now = self.segments[&id];
            if now.count == 0 {
                self.segments.remove(&id);
                self.members.remove(&id);
                changes.removed.push(id);
            } else if now != before[&id] && !changes.created.contains(&id) {
                changes.changed.push(id);
            }
        }
        Ok(changes)
    }

    fn insert(&mut self, v: Voxel, pos: [f64; 3], normal: [f64; 3], segment: u32) {
        self.elements.insert(v, Element { pos, normal, segment });
        self.by_block.entry(block_of(&v)).or_default().insert(v);
        self.members.entry(segment).or_default().insert(v);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plane(xs: std::ops::Range<i64>) -> (Vec<Voxel>, Vec<[f64; 3]>, Vec<[f64; 3]>) {
        let vox: Vec<Voxel> = xs.flat_map(|x| (0..16i64).map(move |y| [x, y, 0])).collect();
        let c = vox.iter().map(|v| [v[0] as f64 * 0.02, v[1] as f64 * 0.02, 0.0]).collect();
        let n = vec![[0.0, 0.0, 1.0]; vox.len()];
        (vox, c, n)
    }

    fn blocks_of(vox: &[Voxel]) -> Vec<BlockKey> {
        let mut b: Vec<BlockKey> = vox.iter().map(block_of).collect();
        b.sort_unstable();
        b.dedup();
        b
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
        let before: Vec<u32> = q.segments.keys().copied().collect();
        let ch = q.update(&blocks, &v2, &c2, &n2).unwrap();
        assert_eq!(q.element_count(), v2.len());
        for id in &ch.removed {
            assert!(before.contains(id) && q.stats(*id).is_none());
        }
        // Every segment's running sums equal a recomputation from its elements.
        let mut fresh: FxHashMap<u32, SegmentStats> = FxHashMap::default();
        for e in q.elements.values() {
            fresh.entry(e.segment).or_default().add(&e.pos, &e.normal);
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
