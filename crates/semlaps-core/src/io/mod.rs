//! File formats.

pub mod mcap;
pub mod ply;
pub mod sens;
