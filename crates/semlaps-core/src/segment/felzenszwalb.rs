//! Felzenszwalb-Huttenlocher graph segmentation (the rule ScanNet's segmentator uses) on
//! the same graph and weights as QPOS: visiting edges by ascending weight, merge A and B
//! when w <= min(Int(A) + k/|A|, Int(B) + k/|B|), Int being the largest weight inside a
//! segment; then merge segments smaller than `min_size` across their cheapest edges.

use super::union_find::UnionFind;
use super::Graph;
use crate::{Error, Result};

pub fn segment(graph: &Graph, k: f64, min_size: u32) -> Result<Vec<u32>> {
    if !(k.is_finite() && k >= 0.0) {
        return Err(Error::invalid(format!("k must be non-negative, got {k}")));
    }
    let order = graph.sorted_edges();
    let mut uf = UnionFind::new(graph.len());
    let mut internal = vec![0.0f64; graph.len()];
    for &(i, j, w) in &order {
        let (a, b) = (uf.find(i), uf.find(j));
        if a == b {
            continue;
        }
        let ta = internal[a as usize] + k / uf.size(a) as f64;
        let tb = internal[b as usize] + k / uf.size(b) as f64;
        if w <= ta.min(tb) {
            let r = uf.union(a, b);
            internal[r as usize] = w; // edges come in ascending order
        }
    }
    for &(i, j, _) in &order {
        let (a, b) = (uf.find(i), uf.find(j));
        if a != b && (uf.size(a) < min_size || uf.size(b) < min_size) {
            uf.union(a, b);
        }
    }
    Ok(uf.labels())
}
