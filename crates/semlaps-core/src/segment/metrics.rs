//! Over-segmentation quality against ground truth.
//!
//! - USE (Papon et al. 2013): for each ground-truth segment g, the summed size of all
//!   segments overlapping g, minus |g|, over |g|; averaged over ground-truth segments.
//! - OSE (SeMLaPS): give each segment the majority ground-truth class of its elements,
//!   propagate it back to the elements, OSE = 1 - the class-mean accuracy.
//! - mismatch: the share of elements whose segment's class differs from their own.
//!
//! Class 0 counts as unlabelled: its elements are left out of OSE and mismatch.

use rustc_hash::FxHashMap;

use super::union_find::UnionFind;

use crate::{Error, Result};

#[derive(Clone, Debug, Default)]
pub struct SegmentationMetrics {
    pub segments: usize,
    pub mean_size: f64,
    pub std_size: f64,
    pub under_segmentation_error: f64,
    pub over_segmentation_error: f64,
    pub mismatch: f64,
}

/// Metrics of `segments` (an id per element) against ground-truth segments `truth`
/// (instance ids, or connected components of equal class) and classes `classes`.
pub fn evaluate(segments: &[u32], truth: &[u32], classes: &[u32]) -> Result<SegmentationMetrics> {
    let n = segments.len();
    if truth.len() != n || classes.len() != n {
        return Err(Error::invalid("segments, ground-truth segments and classes need one entry per element"));
    }
    if n == 0 {
        return Err(Error::invalid("no elements to evaluate"));
    }
    let mut size: FxHashMap<u32, u64> = FxHashMap::default();
    let mut gt_size: FxHashMap<u32, u64> = FxHashMap::default();
    let mut overlaps: FxHashMap<u32, Vec<u32>> = FxHashMap::default();
    let mut votes: FxHashMap<u32, FxHashMap<u32, u64>> = FxHashMap::default();
    for i in 0..n {
        *size.entry(segments[i]).or_default() += 1;
        *gt_size.entry(truth[i]).or_default() += 1;
        overlaps.entry(truth[i]).or_default().push(segments[i]);
        if classes[i] != 0 {
            *votes.entry(segments[i]).or_default().entry(classes[i]).or_default() += 1;
        }
    }
    let mut use_sum = 0.0;
    for (g, segs) in overlaps.iter_mut() {
        segs.sort_unstable();
        segs.dedup();
        let covered: u64 = segs.iter().map(|s| size[s]).sum();
        let gs = gt_size[g] as f64;
        use_sum += (covered as f64 - gs) / gs;
    }
    // Majority class per segment (ties to the smaller class id: deterministic).
    let majority: FxHashMap<u32, u32> = votes
        .iter()
        .map(|(s, v)| (*s, v.iter().max_by(|a, b| a.1.cmp(b.1).then(b.0.cmp(a.0))).map(|(c, _)| *c).unwrap_or(0)))
        .collect();
    let mut per_class: FxHashMap<u32, (u64, u64)> = FxHashMap::default();
    let (mut wrong, mut labelled) = (0u64, 0u64);
    for i in 0..n {
        if classes[i] == 0 {
            continue;
        }
        let ok = majority.get(&segments[i]) == Some(&classes[i]);
        let e = per_class.entry(classes[i]).or_default();
        e.0 += ok as u64;
        e.1 += 1;
        labelled += 1;
        wrong += (!ok) as u64;
    }
    let class_acc = if per_class.is_empty() {
        1.0
    } else {
        per_class.values().map(|(c, t)| *c as f64 / *t as f64).sum::<f64>() / per_class.len() as f64
    };
    let sizes: Vec<f64> = size.values().map(|&s| s as f64).collect();
    let mean = sizes.iter().sum::<f64>() / sizes.len() as f64;
    let var = sizes.iter().map(|s| (s - mean).powi(2)).sum::<f64>() / sizes.len() as f64;
    Ok(SegmentationMetrics {
        segments: sizes.len(),
        mean_size: mean,
        std_size: var.sqrt(),
        under_segmentation_error: use_sum / overlaps.len() as f64,
        over_segmentation_error: 1.0 - class_acc,
        mismatch: if labelled == 0 { 0.0 } else { wrong as f64 / labelled as f64 },
    })
}

/// Ground-truth segments where no instances are known: connected components (over the
/// given edges) of elements with equal class.
pub fn label_components(count: usize, edges: impl Iterator<Item = (u32, u32)>, classes: &[u32]) -> Result<Vec<u32>> {
    if classes.len() != count {
        return Err(Error::invalid("classes need one entry per element"));
    }
    let mut uf = UnionFind::new(count);
    for (i, j) in edges {
        if i as usize >= count || j as usize >= count {
            return Err(Error::invalid(format!("edge ({i}, {j}) refers to an element beyond {count}")));
        }
        if classes[i as usize] == classes[j as usize] {
            let (a, b) = (uf.find(i), uf.find(j));
            if a != b {
                uf.union(a, b);
            }
        }
    }
    Ok(uf.labels())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_computed_example() {
        // Truth: two objects of 4 elements (classes 1 and 2). Segments: {0,1}, {2,3,4}, {5,6,7}.
        let segments = [0, 0, 1, 1, 1, 2, 2, 2];
        let truth = [0, 0, 0, 0, 1, 1, 1, 1];
        let classes = [1, 1, 1, 1, 2, 2, 2, 2];
        let m = evaluate(&segments, &truth, &classes).unwrap();
        // Object 0 is overlapped by segments of 2 + 3 elements: (5 - 4)/4; object 1 by 3 + 3: (6 - 4)/4.
        assert!((m.under_segmentation_error - (0.25 + 0.5) / 2.0).abs() < 1e-12);
        // Segment 1 takes class 1 (2 votes against 1): element 4 (class 2) is wrong.
        assert!((m.over_segmentation_error - (1.0 - (1.0 + 0.75) / 2.0)).abs() < 1e-12);
        assert!((m.mismatch - 1.0 / 8.0).abs() < 1e-12);
        assert_eq!(m.segments, 3);
        assert!(evaluate(&segments, &truth, &classes[..3]).is_err());
    }

    #[test]
    fn components_split_equal_classes_that_do_not_touch() {
        // A path 0-1-2-3 with classes 5 5 6 5: element 3 is its own component.
        let c = label_components(4, [(0, 1), (1, 2), (2, 3)].into_iter(), &[5, 5, 6, 5]).unwrap();
        assert_eq!(c, vec![0, 0, 1, 2]);
    }
}
