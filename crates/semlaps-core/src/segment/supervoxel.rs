//! The supervoxel baseline of Lin et al. 2018 ("Toward better boundary preserved
//! supervoxel segmentation for 3D point clouds"), implemented from its description, on
//! the same element graph as QPOS.
//!
//! Supervoxels are chosen as a subset-selection problem: pick representatives R that
//! minimise sum_i D(p_i, r(p_i)) + lambda |R|, with the dissimilarity
//! D(p, q) = 1 - |n_p . n_q| + 0.4 |p - q| / resolution. The heuristic solver starts with
//! every element as its own representative and a small lambda; each pass lets a cluster
//! absorb an adjacent cluster j when lambda > |j| D(r_i, r_j) (absorbing j saves lambda
//! and costs at most |j| D), and doubles lambda, until the wanted number of clusters is
//! reached. An exchange step then gives every element to the cheapest representative
//! among its own cluster and its neighbours' clusters (the boundary refinement).

use rustc_hash::FxHashSet;

use super::Graph;
use crate::{Error, Result};

/// Weight of the spatial term, per unit of `resolution` (the paper's value).
const SPATIAL_WEIGHT: f64 = 0.4;
/// Passes of the exchange step.
const EXCHANGE_PASSES: usize = 3;

fn dissimilarity(g: &Graph, a: usize, b: usize, resolution: f64) -> f64 {
    let (p, q) = (&g.positions[a], &g.positions[b]);
    let (n, m) = (&g.normals[a], &g.normals[b]);
    let dist = ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt();
    let dot = (n[0] * m[0] + n[1] * m[1] + n[2] * m[2]).abs();
    1.0 - dot.min(1.0) + SPATIAL_WEIGHT * dist / resolution
}

/// Mean edge length: the graph's resolution.
fn resolution(g: &Graph) -> f64 {
    let total: f64 = g
        .edges
        .iter()
        .map(|&(i, j, _)| {
            let (p, q) = (&g.positions[i as usize], &g.positions[j as usize]);
            ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt()
        })
        .sum();
    if g.edges.is_empty() || total <= 0.0 {
        1.0
    } else {
        total / g.edges.len() as f64
    }
}

/// Labels 0..S-1 with S the number of supervoxels: `segments` when the graph's
/// connected components allow it (never fewer than the components), else more.
pub fn segment(graph: &Graph, segments: usize) -> Result<Vec<u32>> {
    let n = graph.len();
    if segments == 0 {
        return Err(Error::invalid("the number of supervoxels must be at least 1"));
    }
    if n == 0 {
        return Ok(Vec::new());
    }
    let res = resolution(graph);
    let mut adjacency: Vec<FxHashSet<u32>> = vec![FxHashSet::default(); n];
    for &(i, j, _) in &graph.edges {
        adjacency[i as usize].insert(j);
        adjacency[j as usize].insert(i);
    }
    // Cluster c (alive while owner[c] == c) has representative element c.
    let mut owner: Vec<u32> = (0..n as u32).collect();
    let mut size = vec![1u32; n];
    let mut alive = n;
    let mut lambda = graph
        .edges
        .iter()
        .map(|&(i, j, _)| dissimilarity(graph, i as usize, j as usize, res))
        .fold(f64::INFINITY, f64::min)
        .max(1e-3);
    while alive > segments {
        let before = alive;
        for c in 0..n {
            if owner[c] != c as u32 || alive <= segments {
                continue;
            }
            let neighbours: Vec<u32> = adjacency[c].iter().copied().collect();
            for j in neighbours {
                let j = j as usize;
                if owner[j] != j as u32 || j == c || alive <= segments {
                    continue;
                }
                if lambda > size[j] as f64 * dissimilarity(graph, c, j, res) {
                    // c absorbs j: its members, size and adjacency.
                    owner[j] = c as u32;
                    size[c] += size[j];
                    alive -= 1;
                    let taken = std::mem::take(&mut adjacency[j]);
                    for &k in &taken {
                        let k = k as usize;
                        if k != c {
                            adjacency[k].remove(&(j as u32));
                            adjacency[k].insert(c as u32);
                            adjacency[c].insert(k as u32);
                        }
                    }
                    adjacency[c].remove(&(j as u32));
                    adjacency[c].remove(&(c as u32));
                }
            }
        }
        if alive == before && adjacency.iter().enumerate().all(|(c, a)| owner[c] != c as u32 || a.is_empty()) {
            break; // only isolated components are left
        }
        lambda *= 2.0;
    }
    // Element -> its cluster's representative.
    let mut label: Vec<u32> = (0..n as u32)
        .map(|mut c| {
            while owner[c as usize] != c {
                c = owner[c as usize];
            }
            c
        })
        .collect();
    let mut element_neighbours: Vec<Vec<u32>> = vec![Vec::new(); n];
    for &(i, j, _) in &graph.edges {
        element_neighbours[i as usize].push(j);
        element_neighbours[j as usize].push(i);
    }
    for _ in 0..EXCHANGE_PASSES {
        let mut moved = 0;
        for p in 0..n {
            let current = label[p];
            if current as usize == p {
                continue; // a representative keeps its own cluster
            }
            let mut best = (dissimilarity(graph, p, current as usize, res), current);
            for &q in &element_neighbours[p] {
                let r = label[q as usize];
                if r != best.1 {
                    let d = dissimilarity(graph, p, r as usize, res);
                    if d < best.0 {
                        best = (d, r);
                    }
                }
            }
            if best.1 != current {
                label[p] = best.1;
                moved += 1;
            }
        }
        if moved == 0 {
            break;
        }
    }
    // Compact ids in order of first appearance.
    let mut id = vec![u32::MAX; n];
    let mut next = 0u32;
    Ok(label
        .iter()
        .map(|&r| {
            if id[r as usize] == u32::MAX {
                id[r as usize] = next;
                next += 1;
            }
            id[r as usize]
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two perpendicular 20 x 20 grids meeting along an edge (a floor and a wall).
    fn corner() -> (Graph, Vec<bool>) {
        let (mut v, mut f, mut wall) = (Vec::new(), Vec::new(), Vec::new());
        for (plane, is_wall) in [(0usize, false), (1, true)] {
            let base = v.len() as u32;
            for a in 0..20 {
                for b in 0..20 {
                    let (x, y) = (a as f64 * 0.05, b as f64 * 0.05 + 0.05 * plane as f64);
                    v.push(if is_wall { [x, 0.0, y] } else { [x, y + 0.05, 0.0] });
                    wall.push(is_wall);
                }
            }
            for a in 0..19u32 {
                for b in 0..19u32 {
                    let i = base + a * 20 + b;
                    f.push([i, i + 20, i + 1]);
                    f.push([i + 1, i + 20, i + 21]);
                }
            }
        }
        // Stitch the wall's bottom row (z = 0.05) to the floor's first row (y = 0.05).
        for a in 0..19u32 {
            let (fl, wl) = (a * 20, 400 + a * 20);
            f.push([fl, wl, fl + 20]);
            f.push([fl + 20, wl, wl + 20]);
        }
        (Graph::from_mesh(&v, &f).unwrap(), wall)
    }

    #[test]
    fn reaches_the_wanted_count_without_crossing_the_crease() {
        let (g, wall) = corner();
        let labels = segment(&g, 16).unwrap();
        let count = *labels.iter().max().unwrap() as usize + 1;
        assert!((16..=18).contains(&count), "{count} supervoxels");
        // Away from the seam (where normals are blended), no supervoxel holds both floor
        // and wall elements.
        let mut kinds: Vec<(bool, bool)> = vec![(false, false); count];
        for (i, &l) in labels.iter().enumerate() {
            let p = g.positions[i];
            if p[1] > 0.3 || p[2] > 0.3 {
                let k = &mut kinds[l as usize];
                if wall[i] {
                    k.1 = true
                } else {
                    k.0 = true
                }
            }
        }
        assert!(kinds.iter().all(|&(a, b)| !(a && b)), "a supervoxel spans the crease");
    }

    #[test]
    fn is_deterministic_and_handles_edge_cases() {
        let (g, _) = corner();
        assert_eq!(segment(&g, 30).unwrap(), segment(&g, 30).unwrap());
        assert!(segment(&g, 0).is_err());
        assert!(segment(&Graph::default(), 5).unwrap().is_empty());
        // More segments than elements: every element alone.
        let labels = segment(&g, 10_000).unwrap();
        assert_eq!(*labels.iter().max().unwrap() as usize + 1, g.len());
    }
}
