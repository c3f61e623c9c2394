//! Nearest-neighbour queries between point sets (a KD-tree over the reference points):
//! how labels move between a map's voxels, its meshes and ground-truth meshes.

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
}
