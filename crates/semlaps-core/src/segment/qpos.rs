//! Quasi-planar over-segmentation (QPOS, batch form).
//!
//! 1. Every element starts as its own segment; edges are visited by ascending weight and
//!    their two segments merge when the merge rule says the segment sizes get closer to
//!    the expected size `s` (the paper's global rule: the mean over segments of
//!    |size - s| decreases; or a local rule on the two sizes alone).
//! 2. Boundary clean-up: each element of a segment of at least `s` elements moves to the
//!    segment minimising C(i, l) = (p_i - mu_l)^T (Sigma_l + eps I)^-1 (p_i - mu_l) plus
//!    nu (1 - |n_i . n_l|), among its own and the segments it borders (one of its graph
//!    neighbours is in them). The paper takes the candidates from a KD-tree of segment
//!    centres (k nearest); letting any nearby segment compete made elements jump to
//!    segments of other objects they do not touch (on synthetic rooms OSE rose from 0 to
//!    8 %), and once only bordering segments may win, the graph lists them exactly and
//!    the KD-tree query, which took two thirds of the time, adds nothing.
//!    The paper describes one pass; here passes repeat (at most `cleanup_passes`) until
//!    no element moves, each against the segments the last one left: the first pass
//!    moves elements, which shifts the segments' statistics, which makes other elements
//!    worth moving. On ten synthetic rooms ten passes lowered the mean USE by 1.4-2.9
//!    and the mean OSE by 0.2-1.0 percentage points against one.
//!    When the graph has colours, the cost adds `color_weight` |c_i - c_l|^2 / 0.1^2 (RGB
//!    in [0, 1], c_l the segment's mean colour; not in the paper): a picture or a door
//!    nearly flush with a wall differs from it more in colour than in shape. Over twelve
//!    element orders of ten synthetic rooms the mean OSE fell from 2.56 % to 2.34 % at
//!    about the same USE.
//! 3. Segments smaller than `min_size` merge into a neighbour across their cheapest edge.
//!
//! Deterministic for a given graph and configuration.

use rayon::prelude::*;

use super::stats::SegmentStats;
use super::union_find::UnionFind;
use super::Graph;
use crate::{Error, Result};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MergeRule {
    /// Merge when the mean over all segments of |size - s| decreases (the paper's rule).
    Global,
    /// Merge A and B when |n_A + n_B - s| < (|n_A - s| + |n_B - s|) / 2.
    Local,
}

#[derive(Clone, Debug)]
pub struct QposConfig {
    /// Expected segment size in elements (paper: 60).
    pub expected_size: f64,
    pub merge_rule: MergeRule,
    /// Run the boundary clean-up.
    pub cleanup: bool,
    /// At most this many clean-up passes; they stop early once no element moves. Each
    /// pass moves elements against the segments as the last one left them. Batch QPOS
    /// only: the incremental form runs one pass per update on the segments it touched,
    /// so a region is cleaned again at every later update that reaches it.
    pub cleanup_passes: u32,
    /// Weight of the normal term in the clean-up cost.
    pub nu: f64,
    /// Regularisation (m^2) added to segment covariances before inverting.
    pub eps: f64,
    /// Weight of the colour term of the clean-up cost, used when the graph has colours:
    /// `color_weight` |c_i - c_l|^2 / COLOR_SCALE^2 (RGB in [0, 1], c_l the segment's mean).
    pub color_weight: f64,
    /// Segments smaller than this are merged away; `None` means expected_size / 2.
    pub min_size: Option<u32>,
}

impl Default for QposConfig {
    fn default() -> Self {
        QposConfig {
            expected_size: 60.0,
            merge_rule: MergeRule::Global,
            cleanup: true,
            cleanup_passes: 10,
            nu: 10.0,
            eps: 1e-4,
            color_weight: 0.5,
            min_size: None,
        }
    }
}

impl QposConfig {
    pub fn validate(&self) -> Result<()> {
        if !(self.expected_size.is_finite() && self.expected_size >= 1.0) {
            return Err(Error::invalid(format!(
                "expected segment size must be at least 1, got {}",
                self.expected_size
            )));
        }
        if !(self.nu.is_finite() && self.nu >= 0.0 && self.eps.is_finite() && self.eps > 0.0) {
            return Err(Error::invalid("clean-up needs nu >= 0 and eps > 0"));
        }
        if !(self.color_weight.is_finite() && self.color_weight >= 0.0) {
            return Err(Error::invalid(format!("color_weight must be 0 or more, got {}", self.color_weight)));
        }
        Ok(())
    }

    fn min_size(&self) -> u32 {
        self.min_size.unwrap_or((self.expected_size / 2.0).floor() as u32)
    }
}

/// Segment ids (0..S-1) of every element of `graph`.
pub fn segment(graph: &Graph, cfg: &QposConfig) -> Result<Vec<u32>> {
    cfg.validate()?;
    if graph.is_empty() {
        return Ok(Vec::new());
    }
    let order = graph.sorted_edges();
    let labels = merge_by_size(graph.len(), &order, cfg);
    let labels = if cfg.cleanup { cleanup(graph, &labels, cfg) } else { labels };
    Ok(merge_small(graph.len(), &order, &labels, cfg.min_size()))
}

pub(super) fn merge_by_size(elements: usize, sorted_edges: &[(u32, u32, f64)], cfg: &QposConfig) -> Vec<u32> {
    let s = cfg.expected_size;
    let mut uf = UnionFind::new(elements);
    let mut total: f64 = elements as f64 * (1.0 - s).abs();
    let mut segments = elements as f64;
    for &(i, j, _) in sorted_edges {
        let (a, b) = (uf.find(i), uf.find(j));
        if a == b {
            continue;
        }
        let (na, nb) = (uf.size(a) as f64, uf.size(b) as f64);
        let before = (na - s).abs() + (nb - s).abs();
        let after = (na + nb - s).abs();
        let merge = match cfg.merge_rule {
            MergeRule::Global => (total - before + after) / (segments - 1.0) < total / segments,
            MergeRule::Local => after < before / 2.0,
        };
        if merge {
            uf.union(a, b);
            total += after - before;
            segments -= 1.0;
        }
    }
    uf.labels()
}

fn stats_of(graph: &Graph, labels: &[u32]) -> Vec<SegmentStats> {
    let count = labels.iter().max().map_or(0, |&m| m as usize + 1);
    let mut stats = vec![SegmentStats::default(); count];
    for (i, &l) in labels.iter().enumerate() {
        stats[l as usize].add(&graph.positions[i], &graph.normals[i]);
    }
    stats
}

/// Colour differences of this size (RGB in [0, 1]) cost as much, at `color_weight` 1, as
/// a position one standard deviation off the segment's spread.
const COLOR_SCALE: f64 = 0.1;

/// Sums of the element colours of each segment (empty when the graph has none), so that
/// the clean-up can weigh how well an element's colour fits a segment's mean colour.
struct Colors<'a> {
    of: &'a [[f64; 3]],
    sums: Vec<[f64; 3]>,
    weight: f64,
}

impl<'a> Colors<'a> {
    fn new(graph: &'a Graph, labels: &[u32], stats: &[SegmentStats], cfg: &QposConfig) -> Self {
        let mut sums = vec![[0.0; 3]; if graph.colors.is_empty() { 0 } else { stats.len() }];
        for (c, &l) in graph.colors.iter().zip(labels) {
            for (acc, v) in sums[l as usize].iter_mut().zip(c) {
                *acc += v;
            }
        }
        Colors { of: &graph.colors, sums, weight: cfg.color_weight / (COLOR_SCALE * COLOR_SCALE) }
    }

    /// The colour term of element `i` joining segment `l` of `count` elements.
    #[inline]
    fn cost(&self, i: usize, l: u32, count: u32) -> f64 {
        if self.sums.is_empty() {
            return 0.0;
        }
        let (c, s, n) = (&self.of[i], &self.sums[l as usize], count.max(1) as f64);
        self.weight * (0..3).map(|k| (c[k] - s[k] / n).powi(2)).sum::<f64>()
    }

    fn shift(&mut self, i: usize, from: u32, to: u32) {
        if let Some(c) = self.of.get(i) {
            for (k, v) in c.iter().enumerate() {
                self.sums[from as usize][k] -= v;
                self.sums[to as usize][k] += v;
            }
        }
    }
}

fn cleanup(graph: &Graph, labels: &[u32], cfg: &QposConfig) -> Vec<u32> {
    let mut labels = labels.to_vec();
    let mut stats = stats_of(graph, &labels);
    let mut colors = Colors::new(graph, &labels, &stats, cfg);
    let mut models: Vec<_> = stats.iter().map(|s| s.cost_model(cfg.eps, cfg.nu)).collect();
    let neighbours = adjacency(graph);
    let around = |i: usize| &neighbours.1[neighbours.0[i] as usize..neighbours.0[i + 1] as usize];
    let s = cfg.expected_size;
    // The first pass judges every element; a later one only those whose inputs changed:
    // an element in, or bordering, a segment that gained or lost one. The rest would
    // decide as before, so the result equals judging every element every pass.
    let mut candidates: Vec<u32> = (0..graph.len() as u32).collect();
    let mut touched = vec![false; stats.len()];
    for _ in 0..cfg.cleanup_passes {
        // All moves of a pass are judged against the segments as they were before it.
        let moves: Vec<(u32, u32)> = candidates
            .par_iter()
            .filter_map(|&i| {
                let l = labels[i as usize];
                if (stats[l as usize].count as f64) < s {
                    return None;
                }
                let nbr = around(i as usize);
                if nbr.iter().all(|&j| labels[j as usize] == l) {
                    return None; // interior element
                }
                let cost = |c: u32| {
                    models[c as usize].cost(&graph.positions[i as usize], &graph.normals[i as usize])
                        + colors.cost(i as usize, c, stats[c as usize].count)
                };
                let mut best = (cost(l), l);
                for &j in nbr {
                    let c = labels[j as usize];
                    if c == l {
                        continue;
                    }
                    let v = cost(c);
                    if v < best.0 || (v == best.0 && c < best.1) {
                        best = (v, c);
                    }
                }
                (best.1 != l).then_some((i, best.1))
            })
            .collect();
        if moves.is_empty() {
            break;
        }
        touched.fill(false);
        for &(i, to) in &moves {
            let (p, n) = (&graph.positions[i as usize], &graph.normals[i as usize]);
            let from = std::mem::replace(&mut labels[i as usize], to);
            stats[from as usize].remove(p, n);
            stats[to as usize].add(p, n);
            colors.shift(i as usize, from, to);
            touched[from as usize] = true;
            touched[to as usize] = true;
        }
        for (c, _) in touched.iter().enumerate().filter(|t| *t.1) {
            models[c] = stats[c].cost_model(cfg.eps, cfg.nu);
        }
        // The elements of the touched segments and their neighbours: one lookup per
        // element, and the neighbour lists read only where a segment was touched.
        let mut candidate = vec![false; graph.len()];
        for (i, &l) in labels.iter().enumerate() {
            if touched[l as usize] {
                candidate[i] = true;
                for &j in around(i) {
                    candidate[j as usize] = true;
                }
            }
        }
        candidates = (0..graph.len() as u32).filter(|&i| candidate[i as usize]).collect();
    }
    labels
}

/// Neighbour lists in CSR form: element i's neighbours are `.1[.0[i]...0[i + 1]]`.
fn adjacency(graph: &Graph) -> (Vec<u32>, Vec<u32>) {
    let mut degree = vec![0u32; graph.len() + 1];
    for &(i, j, _) in &graph.edges {
        degree[i as usize + 1] += 1;
        degree[j as usize + 1] += 1;
    }
    for k in 1..degree.len() {
        degree[k] += degree[k - 1];
    }
    let mut fill = degree.clone();
    let mut list = vec![0u32; graph.edges.len() * 2];
    for &(i, j, _) in &graph.edges {
        list[fill[i as usize] as usize] = j;
        fill[i as usize] += 1;
        list[fill[j as usize] as usize] = i;
        fill[j as usize] += 1;
    }
    (degree, list)
}

pub(super) fn merge_small(
    elements: usize,
    sorted_edges: &[(u32, u32, f64)],
    labels: &[u32],
    min_size: u32,
) -> Vec<u32> {
    // Start from the current segments as sets, then absorb the small ones across the cheapest edges.
    let mut uf = UnionFind::new(elements);
    let mut first = vec![u32::MAX; labels.iter().max().map_or(0, |&m| m as usize + 1)];
    for (i, &l) in labels.iter().enumerate() {
        let f = &mut first[l as usize];
        if *f == u32::MAX {
            *f = i as u32;
        } else {
            let (a, b) = (uf.find(*f), uf.find(i as u32));
            if a != b {
                uf.union(a, b);
            }
        }
    }
    for &(i, j, _) in sorted_edges {
        let (a, b) = (uf.find(i), uf.find(j));
        if a != b && (uf.size(a) < min_size || uf.size(b) < min_size) {
            uf.union(a, b);
        }
    }
    uf.labels()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two perpendicular 20x20 grids of points meeting at an edge (a floor and a wall).
    fn corner() -> (Graph, Vec<u32>) {
        let mut voxels = Vec::new();
        let mut centres = Vec::new();
        let mut normals = Vec::new();
        let mut truth = Vec::new();
        for x in 0..20i64 {
            for y in 0..20i64 {
                voxels.push([x, y, 0]);
                centres.push([x as f64 * 0.02, y as f64 * 0.02, 0.0]);
                normals.push([0.0, 0.0, 1.0]);
                truth.push(0);
            }
            for z in 1..20i64 {
                voxels.push([x, 0, z]);
                centres.push([x as f64 * 0.02, 0.0, z as f64 * 0.02]);
                normals.push([0.0, 1.0, 0.0]);
                truth.push(1);
            }
        }
        (Graph::from_voxels(&voxels, &centres, &normals, 6).unwrap(), truth)
    }

    #[test]
    fn segments_mostly_keep_to_one_plane_and_have_about_the_expected_size() {
        let (g, truth) = corner();
        for rule in [MergeRule::Global, MergeRule::Local] {
            let labels = segment(&g, &QposConfig { merge_rule: rule, ..Default::default() }).unwrap();
            let count = *labels.iter().max().unwrap() as usize + 1;
            let mean = labels.len() as f64 / count as f64;
            assert!((30.0..=120.0).contains(&mean), "{rule:?}: mean size {mean}");
            // Size alone drives the merges, so a segment may cross the crease, but few
            // elements end up in a segment whose majority lies on the other plane.
            let m = super::super::metrics::evaluate(&labels, &truth, &truth.iter().map(|t| t + 1).collect::<Vec<_>>())
                .unwrap();
            assert!(m.mismatch < 0.05, "{rule:?}: mismatch {}", m.mismatch);
            assert_eq!(labels, segment(&g, &QposConfig { merge_rule: rule, ..Default::default() }).unwrap());
        }
    }

    /// A bumpy floor meeting a bumpy wall: noise gives the clean-up something to move.
    fn noisy_corner() -> Graph {
        use rand::{RngExt, SeedableRng};
        let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
        let (mut voxels, mut centres, mut normals) = (Vec::new(), Vec::new(), Vec::new());
        for x in 0..30i64 {
            for y in 0..30i64 {
                for (v, n) in [([x, y, 0], [0.0, 0.0, 1.0]), ([x, 0, y + 1], [0.0, 1.0, 0.0])] {
                    voxels.push(v);
                    centres.push(v.map(|c| c as f64 * 0.02 + rng.random_range(-0.004..0.004)));
                    normals.push(n.map(|c: f64| c + rng.random_range(-0.3..0.3)));
                }
            }
        }
        Graph::from_voxels(&voxels, &centres, &normals, 26).unwrap()
    }

    /// The clean-up judged naively: every element, every pass, against the segments as
    /// the last pass left them; stops when nothing moves.
    fn naive_cleanup(graph: &Graph, labels: &[u32], cfg: &QposConfig) -> Vec<u32> {
        let (start, list) = adjacency(graph);
        let mut labels = labels.to_vec();
        for _ in 0..cfg.cleanup_passes {
            let stats = stats_of(graph, &labels);
            let next: Vec<u32> = (0..graph.len())
                .map(|i| {
                    let l = labels[i];
                    let nbr = &list[start[i] as usize..start[i + 1] as usize];
                    if (stats[l as usize].count as f64) < cfg.expected_size
                        || nbr.iter().all(|&j| labels[j as usize] == l)
                    {
                        return l;
                    }
                    let cost = |c: u32| {
                        stats[c as usize].cost_model(cfg.eps, cfg.nu).cost(&graph.positions[i], &graph.normals[i])
                    };
                    let mut best = (cost(l), l);
                    for c in nbr.iter().map(|&j| labels[j as usize]).filter(|&c| c != l) {
                        let v = cost(c);
                        if v < best.0 || (v == best.0 && c < best.1) {
                            best = (v, c);
                        }
                    }
                    best.1
                })
                .collect();
            if next == labels {
                break;
            }
            labels = next;
        }
        labels
    }

    #[test]
    fn later_clean_up_passes_judge_exactly_the_elements_whose_inputs_changed() {
        let g = noisy_corner();
        let cfg = QposConfig::default();
        let merged = merge_by_size(g.len(), &g.sorted_edges(), &cfg);
        let mut moved_in_later_passes = false;
        for passes in [1, 2, 3, 10, 50] {
            let cfg = QposConfig { cleanup_passes: passes, ..Default::default() };
            let ours = cleanup(&g, &merged, &cfg);
            // Statistics moved element by element may differ from recomputed ones in the
            // last bits; on this graph no decision is that close.
            assert_eq!(ours, naive_cleanup(&g, &merged, &cfg), "{passes} passes");
            let once = cleanup(&g, &merged, &QposConfig { cleanup_passes: 1, ..Default::default() });
            moved_in_later_passes |= ours != once;
        }
        assert!(moved_in_later_passes, "the graph should need more than one pass");
        // No pass at all leaves the merged segments as they are.
        assert_eq!(cleanup(&g, &merged, &QposConfig { cleanup_passes: 0, ..Default::default() }), merged);
    }

    #[test]
    fn empty_graphs_and_bad_settings() {
        assert!(segment(&Graph::default(), &QposConfig::default()).unwrap().is_empty());
        let (g, _) = corner();
        assert!(segment(&g, &QposConfig { expected_size: 0.0, ..Default::default() }).is_err());
        assert!(segment(&g, &QposConfig { eps: 0.0, ..Default::default() }).is_err());
        assert!(segment(&g, &QposConfig { color_weight: -1.0, ..Default::default() }).is_err());
    }

    #[test]
    fn colours_move_the_boundary_onto_the_colour_edge() {
        // A flat 20 x 8 wall, red for x < 10 and blue beyond, split by hand at x = 12 (96
        // and 64 voxels, both of the expected size). On geometry alone the two blue
        // columns in the first segment fit it better than the second (the nearer mean,
        // the wider spread): nothing moves. With the colours they cost more there than in
        // the blue segment: the first pass moves column 11, the second column 10 (only
        // then bordering the blue segment).
        let (mut voxels, mut centres, mut colors, mut split) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for x in 0..20i64 {
            for y in 0..8i64 {
                voxels.push([x, y, 0]);
                centres.push([x as f64 * 0.02, y as f64 * 0.02, 0.0]);
                colors.push(if x < 10 { [200u8, 30, 30] } else { [30, 30, 200] });
                split.push(u32::from(x >= 12));
            }
        }
        let g = Graph::from_voxels(&voxels, &centres, &vec![[0.0, 0.0, 1.0]; voxels.len()], 26).unwrap();
        let by_colour: Vec<u32> = colors.iter().map(|c| u32::from(c[2] > c[0])).collect();
        let cfg = QposConfig::default();
        assert_eq!(cleanup(&g, &split, &cfg), split, "geometry alone moves nothing");
        let colored = g.clone().with_colors(&colors).unwrap();
        assert_eq!(cleanup(&colored, &split, &cfg), by_colour);
        let one = cleanup(&colored, &split, &QposConfig { cleanup_passes: 1, ..Default::default() });
        let moved: Vec<i64> = (0..voxels.len()).filter(|&i| one[i] != split[i]).map(|i| voxels[i][0]).collect();
        assert!(moved.len() == 8 && moved.iter().all(|&x| x == 11), "first pass moved {moved:?}");
        assert_eq!(cleanup(&colored, &split, &QposConfig { color_weight: 0.0, ..Default::default() }), split);
        assert!(g.with_colors(&colors[1..]).is_err());
    }
}
