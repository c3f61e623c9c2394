//! Scene geometry as flat faces (rectangles and triangles) tagged with the object
//! and material they belong to, and a builder that places primitives in an object frame.

use nalgebra::{Point3, Vector3};

/// A planar face: either the rectangle `origin + s*u + t*v` (s, t in [0, 1]) or a triangle.
/// The outward normal is `u x v` (rectangles) or `(b - a) x (c - a)` (triangles).
#[derive(Clone, Copy, Debug)]
pub enum Shape {
    Rect { origin: Point3<f64>, u: Vector3<f64>, v: Vector3<f64> },
    Tri { a: Point3<f64>, b: Point3<f64>, c: Point3<f64> },
}

#[derive(Clone, Copy, Debug)]
pub struct Face {
    pub shape: Shape,
    /// Index into `Scene::objects`.
    pub object: u32,
    /// Index into `Scene::materials`.
    pub material: u32,
}

impl Face {
    pub fn normal(&self) -> Vector3<f64> {
        match self.shape {
            Shape::Rect { u, v, .. } => u.cross(&v).normalize(),
            Shape::Tri { a, b, c } => (b - a).cross(&(c - a)).normalize(),
        }
    }

    /// The face as one or two triangles.
    pub fn triangles(&self) -> impl Iterator<Item = [Point3<f64>; 3]> {
        let (first, second) = match self.shape {
            Shape::Rect { origin, u, v } => {
                let (p1, p2, p3) = (origin + u, origin + u + v, origin + v);
                ([origin, p1, p2], Some([origin, p2, p3]))
            }
            Shape::Tri { a, b, c } => ([a, b, c], None),
        };
        std::iter::once(first).chain(second)
    }
}

/// A local frame: origin on the floor, x and y horizontal axes rotated by `yaw`, z up.
#[derive(Clone, Copy, Debug)]
pub struct Frame {
    pub origin: Point3<f64>,
    pub yaw: f64,
}

impl Frame {
    pub fn new(origin: Point3<f64>, yaw: f64) -> Self {
        Frame { origin, yaw }
    }

    #[inline]
    pub fn dir(&self, local: Vector3<f64>) -> Vector3<f64> {
        let (s, c) = self.yaw.sin_cos();
        Vector3::new(c * local.x - s * local.y, s * local.x + c * local.y, local.z)
    }

    #[inline]
    pub fn point(&self, local: Vector3<f64>) -> Point3<f64> {
        self.origin + self.dir(local)
    }
}

/// Collects the faces of one object in its local frame.
pub struct ObjectBuilder<'a> {
    pub faces: &'a mut Vec<Face>,
    pub frame: Frame,
    pub object: u32,
}

impl ObjectBuilder<'_> {
    pub fn rect(&mut self, origin: Vector3<f64>, u: Vector3<f64>, v: Vector3<f64>, material: u32) {
        self.faces.push(Face {
            shape: Shape::Rect { origin: self.frame.point(origin), u: self.frame.dir(u), v: self.frame.dir(v) },
            object: self.object,
            material,
        });
    }

    pub fn tri(&mut self, a: Vector3<f64>, b: Vector3<f64>, c: Vector3<f64>, material: u32) {
        let f = &self.frame;
        self.faces.push(Face {
            shape: Shape::Tri { a: f.point(a), b: f.point(b), c: f.point(c) },
            object: self.object,
            material,
        });
    }

    /// An axis-aligned box (in the local frame) from `min` to `max`, all six faces outward.
    pub fn cuboid(&mut self, min: Vector3<f64>, max: Vector3<f64>, material: u32) {
        let d = max - min;
        let (x, y, z) = (Vector3::new(d.x, 0.0, 0.0), Vector3::new(0.0, d.y, 0.0), Vector3::new(0.0, 0.0, d.z));
        self.rect(min, y, x, material); // bottom (-z)
        self.rect(min + z, x, y, material); // top (+z)
        self.rect(min, x, z, material); // front (-y)
        self.rect(min + y, z, x, material); // back (+y)
        self.rect(min, z, y, material); // left (-x)
        self.rect(min + x, y, z, material); // right (+x)
    }

    /// A box given by its centre and size, standing on `z0`.
    #[allow(clippy::too_many_arguments)] // position and size are six plain numbers
    pub fn block(&mut self, cx: f64, cy: f64, z0: f64, sx: f64, sy: f64, sz: f64, material: u32) {
        let min = Vector3::new(cx - sx / 2.0, cy - sy / 2.0, z0);
        self.cuboid(min, min + Vector3::new(sx, sy, sz), material);
    }

    #[allow(clippy::too_many_arguments)]
    /// A vertical prism with a regular `sides`-gon section approximating a cylinder.
    pub fn cylinder(&mut self, cx: f64, cy: f64, z0: f64, radius: f64, height: f64, sides: usize, material: u32) {
        let ring = |k: usize| {
            let a = std::f64::consts::TAU * (k % sides) as f64 / sides as f64;
            Vector3::new(cx + radius * a.cos(), cy + radius * a.sin(), z0)
        };
        let up = Vector3::new(0.0, 0.0, height);
        let (bottom, top) = (Vector3::new(cx, cy, z0), Vector3::new(cx, cy, z0 + height));
        for k in 0..sides {
            let (p, q) = (ring(k), ring(k + 1));
            self.rect(p, q - p, up, material);
            self.tri(top, p + up, q + up, material);
            self.tri(bottom, q, p, material);
        }
    }

    /// A pleated hanging sheet (curtain): a zig-zag of vertical strips along local x
    /// from `x0` to `x1`, at depth `y` with fold depth `depth`, from `z0` to `z1`.
    #[allow(clippy::too_many_arguments)]
    pub fn pleats(&mut self, x0: f64, x1: f64, y: f64, depth: f64, z0: f64, z1: f64, folds: usize, material: u32) {
        let n = 2 * folds.max(1);
        let step = (x1 - x0) / n as f64;
        let up = Vector3::new(0.0, 0.0, z1 - z0);
        for k in 0..n {
            let ya = if k % 2 == 0 { y } else { y + depth };
            let yb = if k % 2 == 0 { y + depth } else { y };
            let a = Vector3::new(x0 + k as f64 * step, ya, z0);
            let b = Vector3::new(x0 + (k + 1) as f64 * step, yb, z0);
            // One-sided is enough: the renderer shades both sides.
            self.rect(b, a - b, up, material);
        }
    }
}
