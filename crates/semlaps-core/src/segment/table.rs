//! Segments as data for the segment network: per-segment statistics, the K nearest
//! segments by centroid (self first) and which segments touch in the element graph.

use rayon::prelude::*;
use rustc_hash::FxHashSet;

use super::stats::SegmentStats;
use super::Graph;
use crate::spatial::{distance2, PointGrid};
use crate::{Error, Result};

#[derive(Clone, Debug, Default)]
pub struct SegmentTable {
    pub counts: Vec<u32>,
    pub centroids: Vec<[f64; 3]>,
    /// Row-major 3x3 covariance per segment.
    pub covariances: Vec<[f64; 9]>,
    pub normals: Vec<[f64; 3]>,
    /// Mean colour, 0..255.
    pub colors: Vec<[f64; 3]>,
    /// Mean class probabilities, `classes` per segment (empty when none were given).
    pub probs: Vec<f64>,
    pub classes: usize,
    /// `k` neighbour ids per segment, nearest first, the segment itself in column 0.
    pub knn: Vec<u32>,
    pub k: usize,
    /// Pairs (a, b), a < b, of segments joined by at least one graph edge.
    pub adjacency: Vec<(u32, u32)>,
}

/// The table of segments `labels` (ids 0..S-1 over the elements of `graph`), with element
/// colours and optional class probabilities (`classes` per element). `k` larger than the
/// number of segments is an error.
pub fn build(
    graph: &Graph,
    labels: &[u32],
    colors: &[[f64; 3]],
    probs: &[f32],
    classes: usize,
    k: usize,
) -> Result<SegmentTable> {
    let n = graph.len();
    if labels.len() != n || colors.len() != n {
        return Err(Error::invalid("labels and colours need one entry per element"));
    }
    if classes > 0 && probs.len() != n * classes {
        return Err(Error::invalid(format!("probabilities hold {} values, expected {n} x {classes}", probs.len())));
    }
    let segments = labels.iter().max().map_or(0, |&m| m as usize + 1);
    if segments == 0 {
        return Err(Error::invalid("no segments (empty input)"));
    }
    if k == 0 || k > segments {
        return Err(Error::invalid(format!("k = {k} neighbours asked for, but there are {segments} segments")));
    }
    let mut stats = vec![SegmentStats::default(); segments];
    let mut colour_sum = vec![[0.0f64; 3]; segments];
    let mut prob_sum = vec![0.0f64; segments * classes];
    for (i, &l) in labels.iter().enumerate() {
        let l = l as usize;
        stats[l].add(&graph.positions[i], &graph.normals[i]);
        for c in 0..3 {
            colour_sum[l][c] += colors[i][c];
        }
        for c in 0..classes {
            prob_sum[l * classes + c] += probs[i * classes + c] as f64;
        }
    }
    if let Some(empty) = stats.iter().position(|s| s.count == 0) {
        return Err(Error::invalid(format!("segment ids must be 0..S-1 without gaps; {empty} has no element")));
    }
    let mut t = SegmentTable { classes, k, ..Default::default() };
    for (l, s) in stats.iter().enumerate() {
        let count = s.count as f64;
        t.counts.push(s.count);
        t.centroids.push(s.mean().into());
        let cov = s.covariance();
        t.covariances.push(std::array::from_fn(|i| cov[(i / 3, i % 3)]));
        t.normals.push(s.normal().into());
        t.colors.push(colour_sum[l].map(|c| c / count));
        t.probs.extend(prob_sum[l * classes..(l + 1) * classes].iter().map(|p| p / count));
    }
    t.knn = nearest_segments(&t.centroids, k);
    let mut adjacent: FxHashSet<(u32, u32)> = FxHashSet::default();
    for &(i, j, _) in &graph.edges {
        let (a, b) = (labels[i as usize], labels[j as usize]);
        if a != b {
            adjacent.insert((a.min(b), a.max(b)));
        }
    }
    t.adjacency = adjacent.into_iter().collect();
    t.adjacency.sort_unstable();
    Ok(t)
}

/// The `k` nearest centroids of each centroid (itself first), flattened: (S, k).
/// Equal distances are ordered by index, so a row depends only on the points.
pub fn nearest_segments(centroids: &[[f64; 3]], k: usize) -> Vec<u32> {
    nearest_segments_bounded(centroids, k, |_| None)
}

/// `nearest_segments`, given for some rows `l` a squared distance `bound(l)` within
/// which at least `k` centroids lie (itself included), e.g. the farthest of the row's
/// members in an earlier table when all of them are still there: a search within a
/// known radius is cheaper than a k-nearest search.
pub(crate) fn nearest_segments_bounded(
    centroids: &[[f64; 3]],
    k: usize,
    bound: impl Fn(usize) -> Option<f64> + Sync,
) -> Vec<u32> {
    let search = NearestSearch::new(centroids, k, None);
    let mut rows = vec![0u32; centroids.len() * k];
    rows.par_chunks_mut(k).enumerate().for_each_init(Vec::new, |found, (l, row)| search.row(l, bound(l), found, row));
    rows
}

/// The k-nearest search of `nearest_segments`, one row at a time.
pub(crate) struct NearestSearch<'a> {
    grid: PointGrid<'a>,
    k: usize,
}

impl<'a> NearestSearch<'a> {
    /// `reach`: about the distance within which a centroid has its k nearest, if known
    /// (the grid's cells are made that size); else it is guessed from the points.
    pub(crate) fn new(centroids: &'a [[f64; 3]], k: usize, reach: Option<f64>) -> Self {
        let side = reach.filter(|r| r.is_finite() && *r > 0.0).unwrap_or_else(|| typical_reach(centroids, k));
        NearestSearch { grid: PointGrid::new(centroids, side), k }
    }

    /// Row `l` into `row` (k long): itself, then its k - 1 nearest others, nearest first,
    /// ties by index. `bound` as in `nearest_segments_bounded`; `found` is scratch.
    pub(crate) fn row(&self, l: usize, bound: Option<f64>, found: &mut Vec<(f64, u32)>, row: &mut [u32]) {
        let k = self.k;
        row[0] = l as u32;
        if k == 1 {
            return;
        }
        // A little slack, so that rounding in a bound computed elsewhere loses no point.
        let widen = |d2: f64| d2 * (1.0 + 1e-9) + 1e-18;
        let bounded = bound.is_some_and(|b| {
            self.grid.within(l, widen(b), found);
            found.len() + 1 >= k
        });
        if bounded {
            let nth = k - 2;
            found.select_nth_unstable_by(nth, |a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            found.truncate(k - 1);
            found.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        } else {
            self.grid.nearest(l, k - 1, found);
        }
        for (slot, f) in row[1..].iter_mut().zip(found.iter()) {
            *slot = f.1;
        }
    }
}

/// About the distance within which a centroid finds its `k` nearest: the median over a
/// few sampled centroids, by brute force.
fn typical_reach(centroids: &[[f64; 3]], k: usize) -> f64 {
    let n = centroids.len();
    if n <= 1 {
        return 1.0;
    }
    let step = n.div_ceil(16);
    let mut reach: Vec<f64> = (0..n)
        .step_by(step)
        .map(|l| {
            let mut d: Vec<f64> = centroids.iter().map(|c| distance2(&centroids[l], c)).collect();
            let nth = k.min(n - 1);
            *d.select_nth_unstable_by(nth, f64::total_cmp).1
        })
        .collect();
    let mid = reach.len() / 2;
    reach.select_nth_unstable_by(mid, f64::total_cmp).1.sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_of_two_segments_on_a_line() {
        // Four voxels in a row: segments {0, 1} and {2, 3}.
        let voxels = [[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]];
        let centres = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0], [3.0, 0.0, 0.0]];
        let up = [[0.0, 0.0, 1.0]; 4];
        let g = Graph::from_voxels(&voxels, &centres, &up, 6).unwrap();
        let colours = [[0.0, 0.0, 0.0], [10.0, 20.0, 30.0], [100.0, 100.0, 100.0], [200.0, 200.0, 200.0]];
        let probs = [1.0f32, 0.0, 0.5, 0.5, 0.0, 1.0, 0.0, 1.0];
        let t = build(&g, &[0, 0, 1, 1], &colours, &probs, 2, 2).unwrap();
        assert_eq!(t.counts, vec![2, 2]);
        assert_eq!(t.centroids, vec![[0.5, 0.0, 0.0], [2.5, 0.0, 0.0]]);
        assert!((t.covariances[0][0] - 0.25).abs() < 1e-12 && t.covariances[0][4].abs() < 1e-12);
        assert_eq!(t.colors[0], [5.0, 10.0, 15.0]);
        assert_eq!(t.probs, vec![0.75, 0.25, 0.0, 1.0]);
        assert_eq!(t.knn, vec![0, 1, 1, 0]);
        assert_eq!(t.adjacency, vec![(0, 1)]);
        assert!(build(&g, &[0, 0, 1, 1], &colours, &probs, 2, 3).unwrap_err().to_string().contains("2 segments"));
        assert!(build(&g, &[0, 0, 2, 2], &colours, &probs, 2, 1).is_err(), "gap in ids");
    }

    #[test]
    fn nearest_rows_are_the_brute_force_order_with_ties_by_index() {
        // A grid with coincident points: most distances are tied.
        let mut c: Vec<[f64; 3]> = (0..72).map(|i| [(i % 6) as f64, ((i / 6) % 6) as f64, (i / 36) as f64]).collect();
        c.extend([[2.0, 2.0, 0.0]; 5]);
        for k in [1, 2, 5, 12, 40, c.len()] {
            let rows = nearest_segments(&c, k);
            // Bounds that are exact, loose, or too small (then ignored) give the same rows.
            let loose = nearest_segments_bounded(&c, k, |l| Some(if l % 3 == 0 { 1e9 } else { 0.0 }));
            assert_eq!(rows, loose, "k = {k}");
            for (l, p) in c.iter().enumerate() {
                let d = |q: &[f64; 3]| (0..3).map(|a| (p[a] - q[a]).powi(2)).sum::<f64>();
                let mut others: Vec<(f64, u32)> =
                    c.iter().enumerate().filter(|&(j, _)| j != l).map(|(j, q)| (d(q), j as u32)).collect();
                others.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                let expected: Vec<u32> = std::iter::once(l as u32).chain(others.iter().map(|o| o.1)).take(k).collect();
                assert_eq!(&rows[l * k..(l + 1) * k], &expected[..], "k = {k}, point {l}");
            }
        }
    }
}
