//! Over-segmentation of surfaces into segments likely to share a class.
//!
//! - [`graph`]: the element graph (surface voxels sharing a face, or mesh vertices
//!   sharing an edge) with the edge weights of Karpathy et al. 2013;
//! - [`stats`]: per-segment running sums that merge and un-merge in O(1);
//! - [`qpos`]: quasi-planar over-segmentation (SeMLaPS): size-driven union-find merges
//!   in edge-weight order, then a Mahalanobis + normal boundary clean-up;
//! - [`felzenszwalb`]: the Felzenszwalb-Huttenlocher baseline on the same graph;
//! - [`supervoxel`]: the supervoxel baseline of Lin et al. 2018 on the same graph;
//! - [`metrics`]: under- and over-segmentation errors against ground truth;
//! - [`table`]: per-segment statistics and neighbours, the segment network's input
//!   (`IncrementalQpos::table` builds it for a live map);
//! - [`pair_features`]: the segment network's kernel inputs per segment and neighbour;
//! - [`rerun`]: which segments an incremental run of the segment network recomputes.

pub mod felzenszwalb;
pub mod graph;
pub mod incremental;
mod live;
pub mod metrics;
pub mod pair_features;
pub mod qpos;
pub mod rerun;
pub mod stats;
pub mod supervoxel;
pub mod table;
mod union_find;

pub use graph::Graph;
pub use live::TableCache;
pub use qpos::{MergeRule, QposConfig};
