//! Label transfer: each query point (a vertex of a ground-truth mesh, say) takes the
//! fused label and probabilities of the nearest labelled voxel within a radius. This is
//! how 3D mIoU is computed against ScanNet-style labelled meshes.

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;

use super::mesh::argmax;
use super::{voxel_index, VoxelMap, BLOCK_SIDE};
use crate::{Error, Result};

#[derive(Clone, Debug, Default)]
pub struct Transfer {
    /// Most probable class per point; 0 where no labelled voxel is within the radius.
    pub labels: Vec<u16>,
    /// `num_classes` probabilities per point (uniform where nothing is within the radius).
    pub probs: Vec<f32>,
    /// Distance to the voxel the label came from (infinite where none).
    pub distance: Vec<f32>,
}

impl VoxelMap {
    /// Labels of `points` from the nearest labelled voxel centre within `radius` metres.
    pub fn transfer_labels(&self, points: &[[f32; 3]], radius: f32) -> Result<Transfer> {
        if !(radius.is_finite() && radius > 0.0) {
            return Err(Error::invalid(format!("radius must be positive, got {radius}")));
        }
        if points.iter().flatten().any(|v| !v.is_finite()) {
            return Err(Error::invalid("query points must be finite"));
        }
        let c = self.config.num_classes;
        // Every labelled voxel: its centre and where its probabilities are.
        let mut centres = Vec::new();
        let mut sources: Vec<(u32, u16)> = Vec::new();
        let s = BLOCK_SIDE as i64;
        for (bi, block) in self.blocks.iter().enumerate() {
            let Some(store) = &block.labels else { continue };
            let key = self.keys[bi];
            for z in 0..s {
                for y in 0..s {
                    for x in 0..s {
                        let i = voxel_index(x as usize, y as usize, z as usize);
                        if store.slot[i] != super::LabelStore::NONE {
                            let v = [key[0] as i64 * s + x, key[1] as i64 * s + y, key[2] as i64 * s + z];
                            centres.push(self.voxel_center(v));
                            sources.push((bi as u32, store.slot[i]));
                        }
                    }
                }
            }
        }
        let mut out = Transfer {
            labels: vec![0; points.len()],
            probs: vec![1.0 / c as f32; points.len() * c],
            distance: vec![f32::INFINITY; points.len()],
        };
        if centres.is_empty() {
            return Ok(out);
        }
        let tree: ImmutableKdTree<f32, 3> = ImmutableKdTree::new_from_slice(&centres);
        let r2 = radius * radius;
        out.labels
            .par_iter_mut()
            .zip(out.probs.par_chunks_mut(c))
            .zip(out.distance.par_iter_mut())
            .zip(points.par_iter())
            .for_each(|(((label, probs), dist), q)| {
                let nn = tree.nearest_one::<SquaredEuclidean>(q);
                if nn.distance <= r2 {
                    let (bi, slot) = sources[nn.item as usize];
                    let store = self.blocks[bi as usize].labels.as_ref().expect("labelled block");
                    let p = &store.probs[slot as usize * c..(slot as usize + 1) * c];
                    probs.copy_from_slice(p);
                    *label = argmax(p);
                    *dist = nn.distance.sqrt();
                }
            });
        Ok(out)
    }
}
