//! Nearest-neighbour queries between point sets: how labels move between a map's
//! voxels, its meshes and ground-truth meshes (a KD-tree over the reference points), and
//! the k nearest segments of every segment (a grid of cells, see [`PointGrid`]).

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;

use crate::{Error, Result};

/// For every query point, the index of the nearest reference point within `radius`
/// metres and its distance; `None` and infinity where no reference point is that close.
pub fn nearest_within(reference: &[[f32; 3]], queries: &[[f32; 3]], radius: f32) -> Result<Vec<(Option<u32>, f32)>> {
    if !(radius.is_finite() && radius > 0.0) {
        return Err(Error::invalid(format!("radius must be positive, got {radius}")));
    }
    if reference.iter().chain(queries).flatten().any(|v| !v.is_finite()) {
        return Err(Error::invalid("points must be finite"));
    }
    if reference.len() > u32::MAX as usize {
        return Err(Error::invalid("too many reference points"));
    }
    if reference.is_empty() {
        return Ok(vec![(None, f32::INFINITY); queries.len()]);
    }
    let tree: ImmutableKdTree<f32, 3> = ImmutableKdTree::new_from_slice(reference);
    let r2 = radius * radius;
    Ok(queries
        .par_iter()
        .map(|q| {
            let nn = tree.nearest_one::<SquaredEuclidean>(q);
            if nn.distance <= r2 {
                (Some(nn.item as u32), nn.distance.sqrt())
            } else {
                (None, f32::INFINITY)
            }
        })
        .collect())
}

/// Points bucketed in a dense grid of cubic cells, for exact searches among the points
/// themselves: the k nearest of a point, or all within a radius. Each cell's points lie
/// together, and so do those of a row of cells along x, so a search reads a few short
/// runs of memory, with no tree to descend and nothing allocated: for the few thousand
/// segment centroids searched hundreds of times per key-frame, it beat the KD-tree.
pub struct PointGrid<'a> {
    points: &'a [[f64; 3]],
    side: f64,
    origin: [f64; 3],
    dims: [usize; 3],
    /// `first[c]..first[c + 1]` index `sorted` for cell `c` (x fastest, then y, then z).
    first: Vec<u32>,
    /// The points, cell by cell, with their index.
    sorted: Vec<([f64; 3], u32)>,
}

/// Squared distance, summed over the axes in order (the order the callers compare with).
#[inline]
pub fn distance2(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    let d = [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
}

/// Orders (squared distance, index) pairs: nearest first, ties by index.
#[inline]
fn nearer(a: &(f64, u32), b: &(f64, u32)) -> std::cmp::Ordering {
    a.0.total_cmp(&b.0).then(a.1.cmp(&b.1))
}

impl<'a> PointGrid<'a> {
    /// The grid of finite `points` with cells of about `side` (made larger where the
    /// bounding box would need more than a few cells per point).
    pub fn new(points: &'a [[f64; 3]], side: f64) -> Self {
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for p in points {
            for a in 0..3 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
        if points.is_empty() {
            (lo, hi) = ([0.0; 3], [0.0; 3]);
        }
        let extent = [hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]];
        let mut side = if side.is_finite() && side > 0.0 { side } else { extent.iter().fold(1.0f64, |m, &e| m.max(e)) };
        let cells_for = |side: f64| extent.map(|e| (e / side).floor() as usize + 1);
        let budget = 4 * points.len() + 64;
        while cells_for(side).iter().product::<usize>() > budget {
            side *= 1.5;
        }
        let dims = cells_for(side);
        let mut grid = PointGrid {
            points,
            side,
            origin: lo,
            dims,
            first: vec![0; dims.iter().product::<usize>() + 1],
            sorted: Vec::new(),
        };
        let cells: Vec<usize> = points.iter().map(|p| grid.cell_index(grid.cell(p))).collect();
        for &c in &cells {
            grid.first[c + 1] += 1;
        }
        for c in 0..grid.first.len() - 1 {
            grid.first[c + 1] += grid.first[c];
        }
        let mut next = grid.first.clone();
        grid.sorted = vec![([0.0; 3], 0); points.len()];
        for (i, &c) in cells.iter().enumerate() {
            grid.sorted[next[c] as usize] = (points[i], i as u32);
            next[c] += 1;
        }
        grid
    }

    fn cell(&self, p: &[f64; 3]) -> [usize; 3] {
        std::array::from_fn(|a| (((p[a] - self.origin[a]) / self.side).floor().max(0.0) as usize).min(self.dims[a] - 1))
    }

    fn cell_index(&self, c: [usize; 3]) -> usize {
        (c[2] * self.dims[1] + c[1]) * self.dims[0] + c[0]
    }

    /// The box of cells (lowest, highest) that holds the ball of squared radius `r2`
    /// around `c`: a hair wider, so that rounding in the square root loses no point at
    /// the edge.
    fn cells_around(&self, c: &[f64; 3], r2: f64) -> ([usize; 3], [usize; 3]) {
        let r = r2.max(0.0).sqrt() * (1.0 + 1e-12) + 1e-300;
        (self.cell(&c.map(|x| x - r)), self.cell(&c.map(|x| x + r)))
    }

    /// Calls `visit` with every point (position, index) in the cells `lo..=hi`.
    #[inline]
    fn each_in_cells(&self, lo: [usize; 3], hi: [usize; 3], mut visit: impl FnMut(&[f64; 3], u32)) {
        for z in lo[2]..=hi[2] {
            for y in lo[1]..=hi[1] {
                let (a, b) = (self.cell_index([lo[0], y, z]), self.cell_index([hi[0], y, z]));
                for (p, i) in &self.sorted[self.first[a] as usize..self.first[b + 1] as usize] {
                    visit(p, *i);
                }
            }
        }
    }

    /// The points other than `l` within squared distance `r2` of point `l`, as
    /// (squared distance, index), into `found` (cleared first), in no order.
    pub fn within(&self, l: usize, r2: f64, found: &mut Vec<(f64, u32)>) {
        found.clear();
        let c = &self.points[l];
        let (lo, hi) = self.cells_around(c, r2);
        self.each_in_cells(lo, hi, |p, i| {
            let d = distance2(c, p);
            if d <= r2 && i != l as u32 {
                found.push((d, i));
            }
        });
    }

    /// Whether some point lies within squared distance `r2` of `c` (any position).
    pub fn any_within(&self, c: &[f64; 3], r2: f64) -> bool {
        if self.points.is_empty() {
            return false;
        }
        let (lo, hi) = self.cells_around(c, r2);
        for z in lo[2]..=hi[2] {
            for y in lo[1]..=hi[1] {
                let (a, b) = (self.cell_index([lo[0], y, z]), self.cell_index([hi[0], y, z]));
                if self.sorted[self.first[a] as usize..self.first[b + 1] as usize]
                    .iter()
                    .any(|(p, _)| distance2(c, p) <= r2)
                {
                    return true;
                }
            }
        }
        false
    }

    /// The `n` points other than `l` nearest to point `l` (fewer when there are not that
    /// many), nearest first, ties by index, as (squared distance, index) into `found`.
    /// Exact: the cube of cells searched grows until no point outside it can be nearer
    /// than (or as near as) the n-th found.
    pub fn nearest(&self, l: usize, n: usize, found: &mut Vec<(f64, u32)>) {
        let c = &self.points[l];
        let home = self.cell(c);
        let n = n.min(self.points.len().saturating_sub(1));
        for ring in 1usize.. {
            let lo = home.map(|h| h.saturating_sub(ring));
            let hi: [usize; 3] = std::array::from_fn(|a| (home[a] + ring).min(self.dims[a] - 1));
            found.clear();
            self.each_in_cells(lo, hi, |p, i| {
                if i != l as u32 {
                    found.push((distance2(c, p), i));
                }
            });
            // Distance from c to the nearest face of the searched cube that has cells
            // beyond it (the grid holds no points past its outer faces).
            let mut clear = f64::INFINITY;
            for a in 0..3 {
                if lo[a] > 0 {
                    clear = clear.min(c[a] - (self.origin[a] + lo[a] as f64 * self.side));
                }
                if hi[a] + 1 < self.dims[a] {
                    clear = clear.min(self.origin[a] + (hi[a] + 1) as f64 * self.side - c[a]);
                }
            }
            if found.len() >= n && n > 0 {
                found.select_nth_unstable_by(n - 1, nearer);
                found.truncate(n);
                let last = found[n - 1].0;
                if clear.is_infinite() || last < clear * clear * (1.0 - 1e-12) {
                    found.sort_unstable_by(nearer);
                    return;
                }
            } else if clear.is_infinite() || n == 0 {
                found.sort_unstable_by(nearer);
                found.truncate(n);
                return;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_reference_point_within_the_radius() {
        let reference = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 2.0, 0.0]];
        let queries = [[0.9, 0.1, 0.0], [0.0, 1.2, 0.0], [0.1, 0.0, 0.0], [5.0, 5.0, 5.0]];
        let out = nearest_within(&reference, &queries, 0.5).unwrap();
        assert_eq!(out.iter().map(|o| o.0).collect::<Vec<_>>(), vec![Some(1), None, Some(0), None]);
        assert!((out[0].1 - 0.02f32.sqrt()).abs() < 1e-6 && out[1].1.is_infinite());
        assert!(nearest_within(&[], &queries, 0.5).unwrap().iter().all(|o| o.0.is_none()));
        assert!(nearest_within(&reference, &queries, 0.0).is_err());
        assert!(nearest_within(&reference, &[[f32::NAN, 0.0, 0.0]], 1.0).is_err());
    }

    /// Brute force: the others of point l, nearest first, ties by index.
    fn by_distance(points: &[[f64; 3]], l: usize) -> Vec<(f64, u32)> {
        let mut all: Vec<(f64, u32)> = points
            .iter()
            .enumerate()
            .filter(|&(j, _)| j != l)
            .map(|(j, p)| (distance2(&points[l], p), j as u32))
            .collect();
        all.sort_by(nearer);
        all
    }

    #[test]
    fn grid_searches_equal_brute_force() {
        use rand::{RngExt, SeedableRng};
        let mut rng = rand_pcg::Pcg64::seed_from_u64(5);
        // Clustered points on planes, a lattice (points on cell faces, many equal
        // distances), coincident points, and one far outlier that stretches the grid.
        let mut points: Vec<[f64; 3]> = (0..300)
            .map(|i| {
                let (u, v) = (rng.random_range(0.0..3.0), rng.random_range(0.0..2.0));
                if i % 2 == 0 {
                    [u, v, 0.0]
                } else {
                    [0.0, v, u]
                }
            })
            .collect();
        points.extend((0..64).map(|i| [(i % 4) as f64 * 0.25, ((i / 4) % 4) as f64 * 0.25, (i / 16) as f64 * 0.25]));
        points.extend([[1.0, 1.0, 0.0]; 6]);
        points.push([40.0, -3.0, 7.0]);
        for side in [0.01, 0.25, 0.3, 1.0, 100.0, f64::NAN] {
            let grid = PointGrid::new(&points, side);
            let mut found = Vec::new();
            for l in (0..points.len()).step_by(7).chain([points.len() - 1]) {
                let truth = by_distance(&points, l);
                for n in [0, 1, 5, 32, points.len()] {
                    grid.nearest(l, n, &mut found);
                    assert_eq!(found, truth[..n.min(truth.len())], "side {side}, point {l}, n {n}");
                }
                for r2 in [0.0, 0.0625, 0.3, 2.0] {
                    grid.within(l, r2, &mut found);
                    found.sort_by(nearer);
                    let inside: Vec<_> = truth.iter().copied().filter(|t| t.0 <= r2).collect();
                    assert_eq!(found, inside, "side {side}, point {l}, r2 {r2}");
                }
            }
            // Any point within a radius of any position: off the points, on them, on a
            // lattice point at exactly the radius (inclusive), and outside the grid.
            let lattice = [0.25, 0.25, 0.25];
            let queries = [[0.1, 0.7, 0.0], [1.0, 1.0, 0.0], [0.25, 0.25, 0.5], [-5.0, 0.0, 0.0], lattice];
            for q in queries {
                for r2 in [0.0, 0.0625, 0.0624, 0.3, 30.0] {
                    let truth = points.iter().any(|p| distance2(&q, p) <= r2);
                    assert_eq!(grid.any_within(&q, r2), truth, "side {side}, query {q:?}, r2 {r2}");
                }
            }
        }
        assert!(!PointGrid::new(&[], 0.5).any_within(&[0.0; 3], 1.0));
        // No points, or one: nothing to find.
        let mut found = vec![(0.0, 0)];
        PointGrid::new(&points[..1], 0.5).nearest(0, 3, &mut found);
        assert!(found.is_empty());
        assert!(PointGrid::new(&[], 0.5).sorted.is_empty());
    }
}
