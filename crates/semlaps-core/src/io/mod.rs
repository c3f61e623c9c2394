//! File formats.

pub mod ply;
