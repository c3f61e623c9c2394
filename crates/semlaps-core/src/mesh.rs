//! Labelled triangle meshes, as the generator's ground truth and the map's extraction produce them.

#[derive(Clone, Debug, Default)]
pub struct TriMesh {
    pub vertices: Vec<[f32; 3]>,
    pub faces: Vec<[u32; 3]>,
    pub colors: Vec<[u8; 3]>,
    /// A class id per vertex (NYU40 for ground truth, the map's classes for extracted meshes).
    pub labels: Vec<u16>,
    /// An instance id per vertex, or empty when there are none.
    pub instances: Vec<u16>,
}
