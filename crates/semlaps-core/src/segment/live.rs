//! The segment table of a live map, straight from incremental QPOS: geometry from its
//! running sums (so a segment that did not change keeps bit-identical values), mean
//! colour and fused probabilities read from the map's voxels. No surface extraction and
//! no element graph, which makes it cheap enough for every key-frame.

use rayon::prelude::*;

use super::incremental::IncrementalQpos;
use super::table::{NearestSearch, SegmentTable};
use crate::map::{prefetch, Block, LabelStore, VoxelMap};
use crate::spatial::{distance2, PointGrid};
use crate::{Error, Result};

/// A segment's mean colour and mean class probabilities, read from the map.
type MapMeans = ([f64; 3], Vec<f64>);

/// Mean colours and probabilities from earlier tables of one map, per segment id: a row
/// is reused while its segment keeps its generation and none of the map blocks it lies
/// in has changed since. Reading every segment's voxels from the map was most of the
/// table's time, and the segments out of view do not change between key-frames.
#[derive(Clone, Debug, Default)]
pub struct TableCache {
    /// The map (`VoxelMap::id`) and its revision when the rows were read.
    map: Option<(u64, u64)>,
    /// Per segment id: its generation and means.
    rows: Vec<Option<(u64, MapMeans)>>,
    reused: usize,
    /// Per segment id: its centroid in the last table (None: it had no row) ...
    nearest: Vec<Option<[f64; 3]>>,
    /// ... and its nearest segments (ids), `nearest_k` per id, flat: one allocation
    /// for all rows.
    nearest_ids: Vec<u32>,
    nearest_k: usize,
    /// Median distance to the farthest of a row's nearest segments in the last table.
    reach: f64,
    nearest_reused: usize,
}

impl TableCache {
    /// Rows of means the last table took from the cache.
    pub fn reused(&self) -> usize {
        self.reused
    }

    /// Rows of nearest segments the last table took from the cache.
    pub fn nearest_reused(&self) -> usize {
        self.nearest_reused
    }
}

impl IncrementalQpos {
    /// The segment ids (ascending) and their table, rows in that order; `knn` holds row
    /// indices and `adjacency` is left empty. Fewer than `k` segments is an error.
    pub fn table(&self, map: &VoxelMap, k: usize) -> Result<(Vec<u32>, SegmentTable)> {
        self.table_cached(map, k, &mut TableCache::default())
    }

    /// `table`, reading from the map only the segments that `cache` (filled by earlier
    /// calls for the same map) does not hold up to date. The result is the same.
    pub fn table_cached(&self, map: &VoxelMap, k: usize, cache: &mut TableCache) -> Result<(Vec<u32>, SegmentTable)> {
        let ids = self.segment_ids();
        if k == 0 || k > ids.len() {
            return Err(Error::invalid(format!("k = {k} neighbours asked for, but there are {} segments", ids.len())));
        }
        let c = map.config().num_classes;
        let since = match cache.map {
            Some((id, revision)) if id == map.id() && revision <= map.revision() => Some(revision),
            _ => None,
        };
        // Which blocks are unchanged since the cached rows were read: looked up once
        // per block, not once per segment in it.
        let unchanged = match since {
            Some(since) => self.blocks_where(|key| map.block_revision(key).is_some_and(|r| r <= since)),
            None => Vec::new(),
        };
        let cached = |id: u32| -> Option<MapMeans> {
            since?;
            let (generation, means) = cache.rows.get(id as usize)?.as_ref()?;
            let fresh = *generation == self.generation(id) && self.segment_block_slots(id).all(|b| unchanged[b]);
            fresh.then(|| means.clone())
        };
        let rows: Vec<(bool, MapMeans)> = ids
            .par_iter()
            .map_init(Vec::new, |voxels, &id| {
                if let Some(row) = cached(id) {
                    return (true, row);
                }
                (false, segment_means(map, self.members(id), voxels))
            })
            .collect();
        cache.map = Some((map.id(), map.revision()));
        cache.reused = rows.iter().filter(|r| r.0).count();
        cache.rows.clear();
        let mut t = SegmentTable { classes: c, k, ..Default::default() };
        for (&id, (_, (colour, probs))) in ids.iter().zip(rows) {
            let s = self.stats(id).expect("listed segment");
            t.counts.push(s.count);
            t.centroids.push(s.mean().into());
            let cov = s.covariance();
            t.covariances.push(std::array::from_fn(|i| cov[(i / 3, i % 3)]));
            t.normals.push(s.normal().into());
            t.colors.push(colour);
            t.probs.extend(&probs);
            if cache.rows.len() <= id as usize {
                cache.rows.resize(id as usize + 1, None);
            }
            cache.rows[id as usize] = Some((self.generation(id), (colour, probs)));
        }
        t.knn = nearest_rows(&ids, &t.centroids, k, cache);
        Ok((ids, t))
    }
}

/// A segment's mean colour and probabilities over `members` (the uniform prior for voxels
/// never labelled). The voxels lie scattered over the map, mostly out of the caches: their
/// colours and label slots are requested first, then the probabilities the slots point
/// to, and only then summed, so the misses overlap instead of queueing one by one.
fn segment_means<'m, B, V>(map: &'m VoxelMap, members: B, voxels: &mut Vec<(&'m Block, usize)>) -> MapMeans
where
    B: Iterator<Item = ([i32; 3], V)>,
    V: Iterator<Item = usize>,
{
    let c = map.config().num_classes;
    voxels.clear();
    let mut n = 0usize;
    for (key, members) in members {
        let block = map.block(&key);
        for i in members {
            n += 1;
            if let Some(b) = block {
                prefetch(&b.color[i]);
                if let Some(l) = &b.labels {
                    prefetch(&l.slot[i]);
                }
                voxels.push((b, i));
            }
        }
    }
    for &(b, i) in voxels.iter() {
        if let Some(l) = &b.labels {
            let s = l.slot[i];
            if s != LabelStore::NONE {
                prefetch(&l.probs[s as usize * c]);
                prefetch(&l.probs[s as usize * c + c - 1]);
            }
        }
    }
    let mut colour = [0.0f64; 3];
    let mut probs = vec![0.0f64; c];
    for &(b, i) in voxels.iter() {
        for (acc, x) in colour.iter_mut().zip(b.color[i]) {
            *acc += x as f64;
        }
        match b.labels.as_ref().and_then(|l| l.get(i, c)) {
            Some((p, _)) => probs.iter_mut().zip(p).for_each(|(acc, &x)| *acc += x as f64),
            None => probs.iter_mut().for_each(|acc| *acc += 1.0 / c as f64),
        }
    }
    // Voxels of blocks the map no longer holds count with nothing added, as before.
    let n = n.max(1) as f64;
    (colour.map(|x| x / n), probs.into_iter().map(|x| x / n).collect())
}

/// The k nearest segments of every row (as `table::nearest_segments`). A row is the
/// same as in the last table when its segment's centroid is, all its members still
/// exist, and no centroid appeared, moved or went away within the distance of its
/// farthest member: nothing inside that ball changed and nothing outside came nearer,
/// and surviving rows keep their order, so even ties fall the same way. Otherwise the
/// farthest of the last members, where they all exist, bounds the search.
fn nearest_rows(ids: &[u32], centroids: &[[f64; 3]], k: usize, cache: &mut TableCache) -> Vec<u32> {
    // A row's centroid and nearest ids in the last table, if it had one with this k.
    let last = |id: u32| {
        let c = cache.nearest.get(id as usize)?.as_ref().filter(|_| cache.nearest_k == k)?;
        Some((c, &cache.nearest_ids[id as usize * k..(id as usize + 1) * k]))
    };
    let mut row_of = vec![u32::MAX; cache.nearest.len()];
    // Where centroids appeared, moved (both places) or went away since the last table.
    let mut changed: Vec<[f64; 3]> = Vec::new();
    for (r, (&id, c)) in ids.iter().zip(centroids).enumerate() {
        if let Some(slot) = row_of.get_mut(id as usize) {
            *slot = r as u32;
        }
        match cache.nearest.get(id as usize).and_then(|e| e.as_ref()) {
            Some(last) if last == c => {}
            Some(last) => changed.extend([*last, *c]),
            None => changed.push(*c),
        }
    }
    for (id, e) in cache.nearest.iter().enumerate() {
        if let (Some(last), u32::MAX) = (e, row_of[id]) {
            changed.push(*last);
        }
    }
    let changed = PointGrid::new(&changed, cache.reach);
    let search = NearestSearch::new(centroids, k, (cache.reach > 0.0).then_some(cache.reach));
    let mut rows = vec![0u32; ids.len() * k];
    let reused: Vec<bool> = rows
        .par_chunks_mut(k)
        .zip(ids.par_iter().zip(centroids))
        .enumerate()
        .map_init(Vec::new, |found, (r, (row, (&id, c)))| {
            let Some((last_centroid, last_ids)) = last(id) else {
                search.row(r, None, found, row);
                return false;
            };
            // The last members, as rows of this table, and the farthest of them.
            let mut far = 0f64;
            for (slot, &m) in row.iter_mut().zip(last_ids) {
                match row_of.get(m as usize).copied().filter(|&q| q != u32::MAX) {
                    Some(q) => {
                        *slot = q;
                        far = far.max(distance2(c, &centroids[q as usize]));
                    }
                    None => {
                        search.row(r, None, found, row);
                        return false;
                    }
                }
            }
            if last_centroid == c && !changed.any_within(c, far) {
                return true;
            }
            search.row(r, Some(far), found, row);
            false
        })
        .collect();
    cache.nearest_reused = reused.iter().filter(|&&r| r).count();
    let mut reach: Vec<f64> =
        rows.chunks_exact(k).zip(centroids).map(|(row, c)| distance2(c, &centroids[row[k - 1] as usize])).collect();
    let mid = reach.len() / 2;
    cache.reach = if reach.is_empty() { 0.0 } else { reach.select_nth_unstable_by(mid, f64::total_cmp).1.sqrt() };
    let max_id = ids.last().map_or(0, |&id| id as usize + 1).max(cache.rows.len());
    cache.nearest.clear();
    cache.nearest.resize(max_id, None);
    cache.nearest_ids.clear();
    cache.nearest_ids.resize(max_id * k, 0);
    cache.nearest_k = k;
    for (row, (&id, c)) in rows.chunks_exact(k).zip(ids.iter().zip(centroids)) {
        cache.nearest[id as usize] = Some(*c);
        for (slot, &j) in cache.nearest_ids[id as usize * k..].iter_mut().zip(row) {
            *slot = ids[j as usize];
        }
    }
    rows
}

#[cfg(test)]
mod tests {
    use crate::camera::Intrinsics;
    use crate::map::{MapConfig, VoxelMap};
    use crate::segment::incremental::IncrementalQpos;
    use crate::segment::{table, Graph, QposConfig};
    use nalgebra::Isometry3;

    #[test]
    fn live_table_equals_the_table_of_the_surface() {
        // A camera 1 m in front of a wall, and a few frames of it.
        let k = Intrinsics::new(60.0, 60.0, 39.5, 29.5, 80, 60).unwrap();
        let mut map = VoxelMap::new(MapConfig::default()).unwrap();
        let pose = Isometry3::identity();
        let depth: Vec<f32> = (0..80 * 60).map(|i| 1.0 + 0.002 * (i % 80) as f32).collect();
        let colour: Vec<u8> = (0..80 * 60 * 3).map(|i| (i % 251) as u8).collect();
        for _ in 0..3 {
            map.integrate(&depth, Some(&colour), &k, &pose).unwrap();
        }
        let mut qpos = IncrementalQpos::new(QposConfig { expected_size: 30.0, ..Default::default() }, 9.0).unwrap();
        let blocks = map.changed_blocks(0);
        let s = map.surface_in(1.0, &blocks);
        let pos: Vec<[f64; 3]> = s.centers.iter().map(|c| c.map(|x| x as f64)).collect();
        let nrm: Vec<[f64; 3]> = s.normals.iter().map(|n| n.map(|x| x as f64)).collect();
        qpos.update(&blocks, &s.voxels, &s.centers, &s.normals).unwrap();
        let (ids, live) = qpos.table(&map, 4).unwrap();
        assert_eq!(ids.len(), qpos.segment_count());

        // The same table from the surface voxels and their segments.
        let rank: std::collections::HashMap<u32, u32> = ids.iter().enumerate().map(|(r, &id)| (id, r as u32)).collect();
        let labels: Vec<u32> = s.voxels.iter().map(|v| rank[&qpos.segment_of(v).unwrap()]).collect();
        let g = Graph::from_voxels(&s.voxels, &pos, &nrm, 26).unwrap();
        let cols: Vec<[f64; 3]> = s.colors.iter().map(|c| c.map(|x| x as f64)).collect();
        let full = table::build(&g, &labels, &cols, &s.probs, map.config().num_classes, 4).unwrap();
        assert_eq!(live.counts, full.counts);
        for (a, b) in live.centroids.iter().zip(&full.centroids) {
            assert!((0..3).all(|i| (a[i] - b[i]).abs() < 1e-6), "{a:?} vs {b:?}");
        }
        for (a, b) in live.colors.iter().zip(&full.colors) {
            assert!((0..3).all(|i| (a[i] - b[i]).abs() < 0.51), "{a:?} vs {b:?}");
        }
        assert!(live.probs.iter().zip(&full.probs).all(|(a, b)| (a - b).abs() < 1e-6));
        assert_eq!(live.knn, full.knn);
        assert!(qpos.table(&map, ids.len() + 1).is_err());
    }

    #[test]
    fn cached_tables_equal_fresh_ones() {
        use crate::map::ProbabilityImage;
        use crate::segment::live::TableCache;
        // A long wall walked along: blocks leave the view, their segments come from the cache.
        let k = Intrinsics::new(60.0, 60.0, 39.5, 29.5, 80, 60).unwrap();
        let mut map = VoxelMap::new(MapConfig::default()).unwrap();
        let mut qpos = IncrementalQpos::new(QposConfig { expected_size: 30.0, ..Default::default() }, 9.0).unwrap();
        let mut cache = TableCache::default();
        let depth: Vec<f32> = (0..80 * 60).map(|i| 1.0 + 0.002 * (i % 80) as f32).collect();
        let colour: Vec<u8> = (0..80 * 60 * 3).map(|i| (i % 251) as u8).collect();
        let (mut reused, mut nearest_reused) = (0, 0);
        for step in 0..12 {
            let pose = Isometry3::translation(0.1 * step as f64, 0.0, 0.0);
            let before = map.revision();
            map.integrate(&depth, Some(&colour), &k, &pose).unwrap();
            let probs: Vec<f32> = (0..80 * 60 * 21).map(|i| ((i * 7 + step) % 13) as f32 + 0.5).collect();
            let img = ProbabilityImage { data: &probs, width: 80, height: 60, classes: 21 };
            map.fuse(&img, &depth, &k, &pose, 0.05).unwrap();
            qpos.update_from_map(&map, before, 1.0).unwrap();
            if qpos.segment_count() < 4 {
                continue;
            }
            let (ids, fresh) = qpos.table(&map, 4).unwrap();
            let (cached_ids, cached) = qpos.table_cached(&map, 4, &mut cache).unwrap();
            assert_eq!(ids, cached_ids);
            assert_eq!((&fresh.colors, &fresh.probs, &fresh.counts), (&cached.colors, &cached.probs, &cached.counts));
            assert_eq!(fresh.knn, cached.knn);
            reused += cache.reused();
            nearest_reused += cache.nearest_reused();
        }
        assert!(reused > 100, "the cache served {reused} rows");
        assert!(nearest_reused > 100, "the cache served {nearest_reused} rows of nearest segments");
        // Another map is never served from this cache.
        let other = VoxelMap::new(MapConfig::default()).unwrap();
        assert_ne!(other.id(), map.id());
    }
}
