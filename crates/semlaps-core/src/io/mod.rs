//! File formats.

pub mod mcap;
pub mod ply;
