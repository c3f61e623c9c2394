//! Procedural indoor RGB-D scenes with exact ground truth.
//!
//! A [`Scene`] is a furnished room built from primitives ([`layout`]), rendered by a
//! z-buffer rasteriser ([`render`]) into colour, depth, NYU40 labels and instance ids,
//! optionally through a depth-sensor model ([`sensor`]), along a walking camera path
//! ([`trajectory`]); [`gt_mesh`] subdivides the same faces into a ScanNet-style labelled mesh.
//! Everything is a pure function of the seed.

pub mod classes;
mod furniture;
pub mod geometry;
pub mod gt_mesh;
pub mod layout;
mod palette;
pub mod render;
pub mod sensor;
pub mod texture;
pub mod trajectory;

use nalgebra::Vector3;

use geometry::Face;
use texture::{Light, Material};

/// The kinds of room the generator furnishes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RoomKind {
    Living,
    Bedroom,
    Kitchen,
    Bathroom,
    Office,
}

impl RoomKind {
    pub const ALL: [RoomKind; 5] =
        [RoomKind::Living, RoomKind::Bedroom, RoomKind::Kitchen, RoomKind::Bathroom, RoomKind::Office];

    pub fn name(self) -> &'static str {
        match self {
            RoomKind::Living => "living",
            RoomKind::Bedroom => "bedroom",
            RoomKind::Kitchen => "kitchen",
            RoomKind::Bathroom => "bathroom",
            RoomKind::Office => "office",
        }
    }

    pub fn parse(s: &str) -> Option<RoomKind> {
        RoomKind::ALL.into_iter().find(|k| k.name() == s)
    }
}

#[derive(Clone, Debug)]
pub struct SceneConfig {
    /// Room kind; `None` picks one from the seed.
    pub kind: Option<RoomKind>,
    pub ceiling: bool,
}

impl Default for SceneConfig {
    fn default() -> Self {
        SceneConfig { kind: None, ceiling: true }
    }
}

/// One labelled thing in the scene (a wall, the floor, a chair...).
#[derive(Clone, Debug)]
pub struct Object {
    /// NYU40 class id.
    pub nyu40: u16,
    /// Instance id, unique in the scene, starting at 1 (0 means "no object").
    pub instance: u16,
}

#[derive(Clone, Debug)]
pub struct Scene {
    pub seed: u64,
    pub kind: RoomKind,
    /// Room extent: the room spans [0, size.x] x [0, size.y] x [0, size.z], z up.
    pub size: Vector3<f64>,
    pub objects: Vec<Object>,
    pub materials: Vec<Material>,
    pub faces: Vec<Face>,
    pub light: Light,
}

impl Scene {
    pub fn generate(seed: u64, config: &SceneConfig) -> Scene {
        layout::generate(seed, config)
    }

    /// Number of rendering triangles.
    pub fn triangle_count(&self) -> usize {
        self.faces.iter().map(|f| f.triangles().count()).sum()
    }
}
