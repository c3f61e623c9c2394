//! The segment table of a live map, straight from incremental QPOS: geometry from its
//! running sums (so a segment that did not change keeps bit-identical values), mean
//! colour and fused probabilities read from the map's voxels. No surface extraction and
//! no element graph, which makes it cheap enough for every key-frame.

use rayon::prelude::*;

use super::incremental::IncrementalQpos;
use super::table::{nearest_segments_bounded, SegmentTable};
use crate::map::VoxelMap;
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
    /// Per segment id: its nearest segments (ids) in the last table, which bound the
    /// search for its nearest segments in the next.
    nearest: Vec<Option<Vec<u32>>>,
}

impl TableCache {
    /// Rows the last table took from the cache.
    pub fn reused(&self) -> usize {
        self.reused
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
        let cached = |id: u32| -> Option<MapMeans> {
            let since = since?;
            let (generation, means) = cache.rows.get(id as usize)?.as_ref()?;
            let fresh = *generation == self.generation(id)
                && self.members(id).all(|(key, _)| map.block(&key).is_some_and(|b| b.updated <= since));
            fresh.then(|| means.clone())
        };
        let rows: Vec<(bool, MapMeans)> = ids
            .par_iter()
            .map(|&id| {
                if let Some(row) = cached(id) {
                    return (true, row);
                }
                let mut colour = [0.0f64; 3];
                let mut probs = vec![0.0f64; c];
                let mut n = 0usize;
                for (key, voxels) in self.members(id) {
                    let b = map.block(&key);
                    for i in voxels {
                        n += 1;
                        let Some(b) = b else { continue };
                        for (acc, x) in colour.iter_mut().zip(b.color[i]) {
                            *acc += x as f64;
                        }
                        match b.labels.as_ref().and_then(|l| l.get(i, c)) {
                            Some((p, _)) => probs.iter_mut().zip(p).for_each(|(acc, &x)| *acc += x as f64),
                            None => probs.iter_mut().for_each(|acc| *acc += 1.0 / c as f64),
                        }
                    }
                }
                let n = n.max(1) as f64;
                (false, (colour.map(|x| x / n), probs.into_iter().map(|x| x / n).collect::<Vec<f64>>()))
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
        // Where all of a segment's last nearest segments still exist, the farthest of them
        // bounds where its k nearest are now.
        let mut row_of = vec![u32::MAX; cache.nearest.len().max(cache.rows.len())];
        for (r, &id) in ids.iter().enumerate() {
            if let Some(slot) = row_of.get_mut(id as usize) {
                *slot = r as u32;
            }
        }
        let bound = |r: usize| {
            let last = cache.nearest.get(ids[r] as usize)?.as_ref().filter(|last| last.len() == k)?;
            let c = &t.centroids[r];
            last.iter().try_fold(0f64, |far, &id| {
                let q = &t.centroids[*row_of.get(id as usize).filter(|&&q| q != u32::MAX)? as usize];
                Some(far.max((0..3).map(|a| (c[a] - q[a]).powi(2)).sum::<f64>()))
            })
        };
        t.knn = nearest_segments_bounded(&t.centroids, k, bound);
        cache.nearest.clear();
        cache.nearest.resize(cache.rows.len(), None);
        for (r, &id) in ids.iter().enumerate() {
            cache.nearest[id as usize] = Some(t.knn[r * k..(r + 1) * k].iter().map(|&j| ids[j as usize]).collect());
        }
        Ok((ids, t))
    }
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
        qpos.update(&blocks, &s.voxels, &pos, &nrm).unwrap();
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
        let mut reused = 0;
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
        }
        assert!(reused > 100, "the cache served {reused} rows");
        // Another map is never served from this cache.
        let other = VoxelMap::new(MapConfig::default()).unwrap();
        assert_ne!(other.id(), map.id());
    }
}
