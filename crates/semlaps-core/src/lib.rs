//! semlaps-core: the native half of semlaps.
//!
//! Everything here is plain Rust with no Python in sight; `semlaps-py` wraps it.
//! Modules follow the stages of the system:
//! - [`camera`]: pinhole intrinsics and rigid camera poses, with validation;
//! - [`depth`]: depth images as the segmentation network takes them;
//! - [`synthetic`]: procedural indoor RGB-D scenes with exact ground truth;
//! - [`map`]: the dense semantic voxel map (TSDF, label fusion, surface, meshes, persistence);
//! - [`mesh`]: labelled triangle meshes;
//! - [`io`]: file formats (binary PLY meshes);
//! - [`spatial`]: nearest-neighbour queries between point sets;
//! - [`threads`]: the thread pool the parallel stages run on;
//! - [`view_labels`]: the map's labels seen from a camera (a label image for any frame).

pub mod camera;
pub mod depth;
pub mod error;
pub mod io;
pub mod map;
pub mod mesh;
pub mod segment;
pub mod spatial;
pub mod synthetic;
pub mod threads;
pub mod view_labels;

pub use error::{Error, Result};
