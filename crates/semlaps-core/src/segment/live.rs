//! The segment table of a live map, straight from incremental QPOS: geometry from its
//! running sums (so a segment that did not change keeps bit-identical values), mean
//! colour and fused probabilities read from the map's voxels. No surface extraction and
//! no element graph, which makes it cheap enough for every key-frame.

use rayon::prelude::*;

use super::incremental::IncrementalQpos;
use super::table::{nearest_segments, SegmentTable};
use crate::map::VoxelMap;
use crate::{Error, Result};

impl IncrementalQpos {
    /// The segment ids (ascending) and their table, rows in that order; `knn` holds row
    /// indices and `adjacency` is left empty. Fewer than `k` segments is an error.
    pub fn table(&self, map: &VoxelMap, k: usize) -> Result<(Vec<u32>, SegmentTable)> {
        let ids = self.segment_ids();
        if k == 0 || k > ids.len() {
            return Err(Error::invalid(format!("k = {k} neighbours asked for, but there are {} segments", ids.len())));
        }
        let c = map.config().num_classes;
        let rows: Vec<_> = ids
            .par_iter()
            .map(|id| {
                let mut colour = [0.0f64; 3];
                let mut probs = vec![0.0f64; c];
                let mut n = 0usize;
                for (key, voxels) in self.members(*id) {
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
                (colour.map(|x| x / n), probs.into_iter().map(|x| x / n).collect::<Vec<f64>>())
            })
            .collect();
        let mut t = SegmentTable { classes: c, k, ..Default::default() };
        for (id, (colour, probs)) in ids.iter().zip(rows) {
            let s = self.stats(*id).expect("listed segment");
            t.counts.push(s.count);
            t.centroids.push(s.mean().into());
            let cov = s.covariance();
            t.covariances.push(std::array::from_fn(|i| cov[(i / 3, i % 3)]));
            t.normals.push(s.normal().into());
            t.colors.push(colour);
            t.probs.extend(probs);
        }
        t.knn = nearest_segments(&t.centroids, k);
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
}
