//! Furnishing a room: a planner places wall-standing furniture in free wall slots,
//! free-standing groups (a table with its chairs) on free floor, and wall-mounted
//! items (doors, windows with curtains, pictures) where the wall is clear.
//! Nothing intersects: every object reserves a floor rectangle and, against a wall,
//! a wall span. Tall things stay within 0.75 m of a wall and everything else is below
//! 1.1 m, so the camera path of [`super::trajectory`] never runs through furniture.

use std::f64::consts::{FRAC_PI_2, PI};

use nalgebra::{Point3, Vector2, Vector3};
use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64Mcg;

use super::classes::*;
use super::furniture as fu;
use super::geometry::{Face, Frame, ObjectBuilder};
use super::palette;
use super::texture::{Light, Material};
use super::{Object, RoomKind, Scene, SceneConfig};

/// Distance from the walls inside which tall furniture must stay.
pub const TALL_ZONE: f64 = 0.75;
/// Anything outside the tall zone is lower than this.
pub const LOW_HEIGHT: f64 = 1.1;

#[derive(Clone, Copy, Debug)]
struct Rect {
    min: Vector2<f64>,
    max: Vector2<f64>,
}

impl Rect {
    fn overlaps(&self, o: &Rect, margin: f64) -> bool {
        self.min.x < o.max.x + margin
            && o.min.x < self.max.x + margin
            && self.min.y < o.max.y + margin
            && o.min.y < self.max.y + margin
    }
}

/// A stretch of wall taken by something: along-wall range and height range.
#[derive(Clone, Copy, Debug)]
struct Span {
    s0: f64,
    s1: f64,
    z0: f64,
    z1: f64,
}

#[derive(Clone, Copy, Debug)]
struct Wall {
    origin: Vector2<f64>,
    /// Unit tangent; the walls run counter-clockwise, so the inward normal is the tangent turned left.
    tangent: Vector2<f64>,
    len: f64,
}

impl Wall {
    fn normal(&self) -> Vector2<f64> {
        Vector2::new(-self.tangent.y, self.tangent.x)
    }
    fn yaw(&self) -> f64 {
        self.tangent.y.atan2(self.tangent.x)
    }
}

/// A slot found against a wall.
#[derive(Clone, Copy, Debug)]
struct WallSlot {
    wall: usize,
    s: f64,
}

struct Planner {
    rng: Pcg64Mcg,
    size: Vector3<f64>,
    walls: [Wall; 4],
    floor: Vec<Rect>,
    spans: [Vec<Span>; 4],
    objects: Vec<Object>,
    materials: Vec<Material>,
    faces: Vec<Face>,
}

impl Planner {
    fn new(seed: u64, size: Vector3<f64>, rng: Pcg64Mcg) -> Self {
        let _ = seed;
        let (lx, ly) = (size.x, size.y);
        let wall = |ox: f64, oy: f64, tx: f64, ty: f64, len: f64| Wall {
            origin: Vector2::new(ox, oy),
            tangent: Vector2::new(tx, ty),
            len,
        };
        Planner {
            rng,
            size,
            walls: [
                wall(0.0, 0.0, 1.0, 0.0, lx),
                wall(lx, 0.0, 0.0, 1.0, ly),
                wall(lx, ly, -1.0, 0.0, lx),
                wall(0.0, ly, 0.0, -1.0, ly),
            ],
            floor: Vec::new(),
            spans: Default::default(),
            objects: Vec::new(),
            materials: Vec::new(),
            faces: Vec::new(),
        }
    }

    fn object(&mut self, nyu40: u16) -> u32 {
        let instance = (self.objects.len() + 1) as u16;
        self.objects.push(Object { nyu40, instance });
        (self.objects.len() - 1) as u32
    }

    fn material(&mut self, m: Material) -> u32 {
        self.materials.push(m);
        (self.materials.len() - 1) as u32
    }

    fn primary(&mut self, nyu40: u16) -> u32 {
        let m = palette::primary(&mut self.rng, nyu40);
        self.material(m)
    }

    fn trim(&mut self) -> u32 {
        let m = palette::trim(&mut self.rng);
        self.material(m)
    }

    /// Runs `build` for a new object of class `nyu40` in `frame`.
    fn build(&mut self, nyu40: u16, frame: Frame, build: impl FnOnce(&mut ObjectBuilder, &mut Pcg64Mcg)) {
        let object = self.object(nyu40);
        let mut b = ObjectBuilder { faces: &mut self.faces, frame, object };
        build(&mut b, &mut self.rng);
    }

    /// The frame of something standing against wall `slot.wall` at `slot.s`, its back
    /// `offset` metres in front of the wall (local +y into the room).
    fn wall_frame(&self, slot: WallSlot, offset: f64) -> Frame {
        let w = &self.walls[slot.wall];
        let p = w.origin + w.tangent * slot.s + w.normal() * offset;
        Frame::new(Point3::new(p.x, p.y, 0.0), w.yaw())
    }

    fn wall_rect(&self, slot: WallSlot, width: f64, depth: f64) -> Rect {
        let w = &self.walls[slot.wall];
        let a = w.origin + w.tangent * (slot.s - width / 2.0);
        let b = w.origin + w.tangent * (slot.s + width / 2.0) + w.normal() * depth;
        Rect { min: a.inf(&b), max: a.sup(&b) }
    }

    fn span_free(&self, wall: usize, span: &Span) -> bool {
        self.spans[wall].iter().all(|o| span.s1 <= o.s0 || o.s1 <= span.s0 || span.z1 <= o.z0 || o.z1 <= span.z0)
    }

    fn floor_free(&self, r: &Rect, margin: f64) -> bool {
        self.floor.iter().all(|o| !r.overlaps(o, margin))
    }

    /// Finds a free place against a wall for something `width` wide that takes
    /// `reserve` metres of floor in front of the wall (0 for wall-mounted things) and
    /// the wall from `z0` to `z1`. Reserves it and returns the slot.
    fn wall_slot(&mut self, walls: &[usize], width: f64, reserve: f64, z0: f64, z1: f64) -> Option<WallSlot> {
        for _ in 0..80 {
            let wall = walls[self.rng.random_range(0..walls.len())];
            let len = self.walls[wall].len;
            if width + 0.1 > len {
                continue;
            }
            let s = self.rng.random_range(width / 2.0 + 0.05..len - width / 2.0 - 0.05);
            let slot = WallSlot { wall, s };
            let span = Span { s0: s - width / 2.0, s1: s + width / 2.0, z0, z1 };
            if !self.span_free(wall, &span) {
                continue;
            }
            let rect = (reserve > 0.0).then(|| self.wall_rect(slot, width, reserve));
            if let Some(r) = &rect {
                if !self.floor_free(r, 0.04) {
                    continue;
                }
            }
            self.spans[wall].push(span);
            self.floor.extend(rect);
            return Some(slot);
        }
        None
    }

    /// Finds a free floor place away from the walls for a `w` x `d` footprint
    /// (rotated by a yaw near 0 or 90 degrees). Reserves it and returns the frame.
    fn free_slot(&mut self, w: f64, d: f64) -> Option<Frame> {
        let (lx, ly) = (self.size.x, self.size.y);
        for _ in 0..80 {
            let yaw = if self.rng.random_bool(0.5) { 0.0 } else { FRAC_PI_2 } + self.rng.random_range(-0.2..0.2);
            let (s, c) = yaw.sin_cos();
            let hx = (c.abs() * w + s.abs() * d) / 2.0;
            let hy = (s.abs() * w + c.abs() * d) / 2.0;
            if 2.0 * (hx + 0.3) > lx || 2.0 * (hy + 0.3) > ly {
                continue;
            }
            let x = self.rng.random_range(hx + 0.3..lx - hx - 0.3);
            let y = self.rng.random_range(hy + 0.3..ly - hy - 0.3);
            let r = Rect { min: Vector2::new(x - hx, y - hy), max: Vector2::new(x + hx, y + hy) };
            if self.floor_free(&r, 0.1) {
                self.floor.push(r);
                return Some(Frame::new(Point3::new(x, y, 0.0), yaw));
            }
        }
        None
    }

    fn all_walls(&self) -> [usize; 4] {
        [0, 1, 2, 3]
    }

    // --- the room shell -------------------------------------------------------------

    fn shell(&mut self, ceiling: bool) {
        let (lx, ly, h) = (self.size.x, self.size.y, self.size.z);
        let floor_m = self.primary(FLOOR);
        let origin = Frame::new(Point3::origin(), 0.0);
        self.build(FLOOR, origin, |b, _| {
            b.rect(Vector3::zeros(), Vector3::new(lx, 0.0, 0.0), Vector3::new(0.0, ly, 0.0), floor_m)
        });
        let wall_m = self.primary(WALL);
        for w in self.walls {
            let frame = Frame::new(Point3::new(w.origin.x, w.origin.y, 0.0), w.yaw());
            // Inward normal: up x tangent.
            self.build(WALL, frame, |b, _| {
                b.rect(Vector3::zeros(), Vector3::new(0.0, 0.0, h), Vector3::new(w.len, 0.0, 0.0), wall_m)
            });
        }
        if ceiling {
            let m = self.primary(CEILING);
            self.build(CEILING, origin, |b, _| {
                b.rect(Vector3::new(0.0, 0.0, h), Vector3::new(0.0, ly, 0.0), Vector3::new(lx, 0.0, 0.0), m)
            });
        }
    }

    // --- things on the walls --------------------------------------------------------

    fn door(&mut self) {
        let w = self.rng.random_range(0.8..0.95);
        let h = 2.05f64.min(self.size.z - 0.2);
        // The door keeps a metre of floor clear in front of it.
        if let Some(slot) = self.wall_slot(&self.all_walls(), w + 0.2, 1.0, 0.0, h + 0.1) {
            let (m, t) = (self.primary(DOOR), self.trim());
            let frame = self.wall_frame(slot, 0.0);
            self.build(DOOR, frame, |b, _| fu::door(b, w, h, m, t));
        }
    }

    fn window(&mut self, curtains: bool) {
        let w = self.rng.random_range(0.8..1.6);
        let z0 = self.rng.random_range(0.85..1.0);
        let z1 = (self.size.z - self.rng.random_range(0.3..0.5)).min(2.2);
        let long = curtains && self.rng.random_bool(0.5);
        let cw = if curtains { 0.38 } else { 0.0 };
        let zb = if long { 0.05 } else { z0 - 0.25 };
        let reserve = if long { 0.15 } else { 0.0 };
        let Some(slot) = self.wall_slot(&self.all_walls(), w + 2.0 * cw + 0.1, reserve, zb - 0.05, z1 + 0.2) else {
            return;
        };
        let (glass, frame_m) = (self.primary(WINDOW), self.trim());
        let frame = self.wall_frame(slot, 0.0);
        self.build(WINDOW, frame, |b, _| fu::window(b, w, z0, z1, glass, frame_m));
        if curtains {
            let m = self.primary(CURTAIN);
            for side in [-1.0, 1.0] {
                let x0 = side * (w / 2.0 - 0.05);
                let x1 = side * (w / 2.0 + cw);
                let (a, b_) = if side < 0.0 { (x1, x0) } else { (x0, x1) };
                self.build(CURTAIN, frame, |b, _| b.pleats(a, b_, 0.07, 0.05, zb, z1 + 0.12, 4, m));
            }
        }
    }

    fn picture(&mut self) {
        let w = self.rng.random_range(0.35..1.0);
        let h = self.rng.random_range(0.3..0.75);
        let zc = self.rng.random_range(1.35..1.7);
        if let Some(slot) = self.wall_slot(&self.all_walls(), w + 0.1, 0.0, zc - h / 2.0 - 0.05, zc + h / 2.0 + 0.05) {
            let (art, frame_m) = (self.primary(PICTURE), self.trim());
            let frame = self.wall_frame(slot, 0.0);
            self.build(PICTURE, frame, |b, _| fu::picture(b, w, h, zc, art, frame_m));
        }
    }

    // --- furniture against walls ----------------------------------------------------

    /// Places something `w` wide and `d` deep (plus `clear` metres kept free in front)
    /// against a wall and builds it; returns the slot.
    fn against_wall(
        &mut self,
        nyu40: u16,
        w: f64,
        d: f64,
        h: f64,
        clear: f64,
        build: impl FnOnce(&mut ObjectBuilder, &mut Pcg64Mcg),
    ) -> Option<WallSlot> {
        debug_assert!(h <= LOW_HEIGHT || d <= TALL_ZONE);
        let slot = self.wall_slot(&self.all_walls(), w, d + clear, 0.0, h)?;
        let frame = self.wall_frame(slot, d / 2.0 + 0.005);
        self.build(nyu40, frame, build);
        Some(slot)
    }

    fn sofa(&mut self) {
        let w = self.rng.random_range(1.5..2.2);
        let (m, t) = (self.primary(SOFA), self.trim());
        self.against_wall(SOFA, w, 0.9, 0.85, 0.3, |b, _| fu::sofa(b, w, m, t));
    }

    fn bed(&mut self) {
        let w = [0.95, 1.4, 1.6, 1.8][self.rng.random_range(0..4)];
        let (frame_m, bedding) = (self.primary(CABINET), self.primary(BED));
        self.against_wall(BED, w, 2.05, 1.05, 0.3, |b, _| fu::bed(b, w, frame_m, bedding));
    }

    fn cabinet(&mut self, tall: bool) {
        let w = self.rng.random_range(0.6..1.4);
        let d = if tall { 0.6 } else { self.rng.random_range(0.4..0.55) };
        let h = if tall { self.rng.random_range(1.8..2.1) } else { self.rng.random_range(0.6..0.95) };
        let (m, t) = (self.primary(CABINET), self.trim());
        self.against_wall(CABINET, w, d, h, 0.3, |b, _| fu::cabinet(b, w, d, h, 0.0, m, t));
    }

    fn bookshelf(&mut self) {
        let w = self.rng.random_range(0.7..1.2);
        let h = self.rng.random_range(1.5..2.0);
        let m = self.primary(BOOKSHELF);
        let mut books = Vec::new();
        for _ in 0..4 {
            let art = palette::art(&mut self.rng);
            books.push(self.material(art));
        }
        self.against_wall(BOOKSHELF, w, 0.34, h, 0.3, |b, rng| fu::bookshelf(b, rng, w, h, m, &books));
    }

    fn refrigerator(&mut self) {
        let w = self.rng.random_range(0.6..0.8);
        let h = self.rng.random_range(1.7..1.9);
        let (m, t) = (self.primary(REFRIGERATOR), self.trim());
        self.against_wall(REFRIGERATOR, w, 0.7, h, 0.4, |b, _| fu::refrigerator(b, w, h, m, t));
    }

    fn desk_with_chair(&mut self) {
        let w = self.rng.random_range(1.0..1.6);
        let d = self.rng.random_range(0.6..0.75);
        let (m, t) = (self.primary(DESK), self.trim());
        let Some(slot) = self.against_wall(DESK, w, d, 0.75, 0.7, |b, _| fu::desk(b, w, d, m, t)) else {
            return;
        };
        // The chair stands in the reserved strip, facing the desk.
        let mut frame = self.wall_frame(slot, d + 0.1);
        frame.yaw += PI + self.rng.random_range(-0.3..0.3);
        let (cm, ct) = (self.primary(CHAIR), self.trim());
        self.build(CHAIR, frame, |b, _| fu::chair(b, cm, ct));
    }

    fn other_furniture(&mut self) {
        let (m, t) = (self.primary(OTHER_FURNITURE), self.trim());
        match self.rng.random_range(0..3) {
            0 => {
                self.against_wall(OTHER_FURNITURE, 0.45, 0.4, 0.55, 0.2, |b, _| fu::nightstand(b, m, t));
            }
            1 => {
                if let Some(f) = self.free_slot(0.4, 0.4) {
                    self.build(OTHER_FURNITURE, f, |b, _| fu::stool(b, m, t));
                }
            }
            _ => {
                let fm = palette::fabric(&mut self.rng);
                let fm = self.material(fm);
                if let Some(f) = self.free_slot(0.6, 0.6) {
                    self.build(OTHER_FURNITURE, f, |b, _| fu::ottoman(b, fm));
                }
            }
        }
    }

    fn kitchen_counter(&mut self) {
        let w = self.rng.random_range(1.6f64..2.8).min(self.size.x.max(self.size.y) - 0.6);
        let d = 0.6;
        let top_z = 0.88;
        let Some(slot) = self.wall_slot(&self.all_walls(), w, d + 0.4, 0.0, 2.2) else {
            return;
        };
        let frame = self.wall_frame(slot, d / 2.0 + 0.005);
        let (cm, ct) = (self.primary(CABINET), self.trim());
        self.build(CABINET, frame, |b, _| fu::cabinet(b, w, d, top_z - 0.1, 0.1, cm, ct));
        // Plinth under the base cabinets.
        self.build(CABINET, frame, |b, _| b.block(0.0, -0.04, 0.0, w, d - 0.1, 0.1, cm));
        let top = self.primary(COUNTER);
        self.build(COUNTER, frame, |b, _| fu::counter_top(b, w, d, top_z - 0.02, top));
        let sx = self.rng.random_range(-w / 2.0 + 0.4..w / 2.0 - 0.4);
        let (sm, st) = (self.primary(SINK), self.trim());
        let sink_frame = Frame::new(frame.point(Vector3::new(sx, 0.0, 0.0)), frame.yaw);
        self.build(SINK, sink_frame, |b, _| fu::counter_sink(b, top_z + 0.02, sm, st));
        // Wall cabinets above the counter.
        let upper = self.wall_frame(slot, 0.175 + 0.005);
        let (um, ut) = (self.primary(CABINET), self.trim());
        let uw = w.min(1.8);
        self.build(CABINET, upper, |b, _| fu::cabinet(b, uw, 0.35, 0.65, 1.5, um, ut));
    }

    fn bathtub_with_curtain(&mut self) {
        let w = self.rng.random_range(1.4..1.7);
        let m = self.primary(BATHTUB);
        let Some(slot) = self.against_wall(BATHTUB, w, 0.75, 0.56, 0.2, |b, _| fu::bathtub(b, w, m)) else {
            return;
        };
        if self.rng.random_bool(0.7) {
            let frame = self.wall_frame(slot, 0.75 + 0.005);
            let cm = self.primary(SHOWER_CURTAIN);
            let z1 = (self.size.z - 0.3).min(2.0);
            self.build(SHOWER_CURTAIN, frame, |b, _| b.pleats(-w / 2.0, w / 2.0 - 0.3, -0.06, 0.05, 0.62, z1, 6, cm));
        }
    }

    fn toilet(&mut self) {
        let m = self.primary(TOILET);
        self.against_wall(TOILET, 0.45, 0.7, 0.75, 0.4, |b, _| {
            // The toilet's local origin is the footprint centre; its tank sits at the back.
            b.frame.origin -= b.frame.dir(Vector3::new(0.0, 0.05, 0.0));
            fu::toilet(b, m)
        });
    }

    fn sink(&mut self) {
        let (m, t) = (self.primary(SINK), self.trim());
        if self.rng.random_bool(0.5) {
            self.against_wall(SINK, 0.55, 0.45, 0.98, 0.4, |b, _| fu::pedestal_sink(b, m, t));
        } else {
            // A vanity: a low cabinet, a counter top and the basin on it.
            let (cm, ct) = (self.primary(CABINET), self.trim());
            let Some(slot) =
                self.against_wall(CABINET, 0.8, 0.5, 1.0, 0.4, |b, _| fu::cabinet(b, 0.8, 0.5, 0.8, 0.0, cm, ct))
            else {
                return;
            };
            let frame = self.wall_frame(slot, 0.25 + 0.005);
            let top = self.primary(COUNTER);
            self.build(COUNTER, frame, |b, _| fu::counter_top(b, 0.8, 0.5, 0.8, top));
            self.build(SINK, frame, |b, _| fu::counter_sink(b, 0.84, m, t));
        }
    }

    // --- free-standing groups -------------------------------------------------------

    fn table_with_chairs(&mut self, chairs: usize, coffee: bool) {
        let round = !coffee && self.rng.random_bool(0.25);
        let (w, d, h) = if coffee {
            (self.rng.random_range(0.8..1.2), self.rng.random_range(0.5..0.7), 0.45)
        } else if round {
            let r = self.rng.random_range(0.4..0.6);
            (2.0 * r, 2.0 * r, 0.74)
        } else {
            (self.rng.random_range(1.0..1.8), self.rng.random_range(0.7..1.0), 0.74)
        };
        let reserve = if chairs > 0 { 1.0 } else { 0.0 };
        let Some(frame) = self.free_slot(w + reserve, d + reserve) else {
            return;
        };
        let (m, t) = (self.primary(TABLE), self.trim());
        self.build(TABLE, frame, |b, _| {
            if round {
                fu::round_table(b, w / 2.0, h, m, t)
            } else {
                fu::table(b, w, d, h, m, t)
            }
        });
        // Chair places around the table: both long sides, then the ends. Each chair faces the table.
        let mut places = vec![(0.0, -(d / 2.0 + 0.22), 0.0), (0.0, d / 2.0 + 0.22, PI)];
        if w > 1.3 {
            places = vec![
                (-w / 4.0, -(d / 2.0 + 0.22), 0.0),
                (w / 4.0, d / 2.0 + 0.22, PI),
                (w / 4.0, -(d / 2.0 + 0.22), 0.0),
                (-w / 4.0, d / 2.0 + 0.22, PI),
            ];
        }
        places.push((-(w / 2.0 + 0.22), 0.0, -FRAC_PI_2));
        places.push((w / 2.0 + 0.22, 0.0, FRAC_PI_2));
        let (cm, ct) = (self.primary(CHAIR), self.trim());
        for &(x, y, yaw) in places.iter().take(chairs) {
            let jitter = self.rng.random_range(-0.25..0.25);
            let f = Frame::new(frame.point(Vector3::new(x, y, 0.0)), frame.yaw + yaw + jitter);
            self.build(CHAIR, f, |b, _| fu::chair(b, cm, ct));
        }
    }

    fn armchair(&mut self) {
        if let Some(mut f) = self.free_slot(0.6, 0.6) {
            f.yaw += self.rng.random_range(-PI..PI);
            let (m, t) = (self.primary(CHAIR), self.trim());
            self.build(CHAIR, f, |b, _| fu::chair(b, m, t));
        }
    }
}

fn room_size(rng: &mut Pcg64Mcg, kind: RoomKind) -> Vector3<f64> {
    let (x, y) = match kind {
        RoomKind::Bathroom => (rng.random_range(2.8..3.8), rng.random_range(2.6..3.4)),
        RoomKind::Kitchen => (rng.random_range(3.6..5.5), rng.random_range(3.2..4.8)),
        _ => (rng.random_range(4.0..6.5), rng.random_range(3.5..5.5)),
    };
    Vector3::new(x, y, rng.random_range(2.5..2.9))
}

pub fn generate(seed: u64, config: &SceneConfig) -> Scene {
    let mut rng = Pcg64Mcg::seed_from_u64(seed ^ 0x5e31_a95e_5eed_0001);
    let kind = config.kind.unwrap_or_else(|| RoomKind::ALL[rng.random_range(0..RoomKind::ALL.len())]);
    let size = room_size(&mut rng, kind);
    let mut p = Planner::new(seed, size, rng);
    p.shell(config.ceiling);
    p.door();
    let r = |p: &mut Planner, lo: usize, hi: usize| p.rng.random_range(lo..=hi);
    match kind {
        RoomKind::Living => {
            for _ in 0..r(&mut p, 1, 2) {
                p.window(true);
            }
            p.sofa();
            p.table_with_chairs(0, true);
            for _ in 0..r(&mut p, 1, 2) {
                p.bookshelf();
            }
            p.cabinet(false);
            let n = r(&mut p, 2, 4);
            p.table_with_chairs(n, false);
            p.armchair();
            p.other_furniture();
            for _ in 0..r(&mut p, 1, 3) {
                p.picture();
            }
        }
        RoomKind::Bedroom => {
            p.window(true);
            p.bed();
            p.cabinet(true);
            p.desk_with_chair();
            p.other_furniture();
            p.other_furniture();
            if p.rng.random_bool(0.5) {
                p.bookshelf();
            }
            for _ in 0..r(&mut p, 1, 2) {
                p.picture();
            }
        }
        RoomKind::Kitchen => {
            let curtains = p.rng.random_bool(0.5);
            p.window(curtains);
            p.kitchen_counter();
            p.refrigerator();
            let n = r(&mut p, 2, 4);
            p.table_with_chairs(n, false);
            let tall = p.rng.random_bool(0.5);
            p.cabinet(tall);
            p.other_furniture();
            p.picture();
        }
        RoomKind::Bathroom => {
            if p.rng.random_bool(0.6) {
                p.window(false);
            }
            p.bathtub_with_curtain();
            p.toilet();
            p.sink();
            p.cabinet(false);
            p.picture();
        }
        RoomKind::Office => {
            p.window(true);
            for _ in 0..r(&mut p, 1, 3) {
                p.desk_with_chair();
            }
            p.bookshelf();
            let tall = p.rng.random_bool(0.5);
            p.cabinet(tall);
            let n = r(&mut p, 2, 4);
            p.table_with_chairs(n, false);
            p.other_furniture();
            p.picture();
        }
    }
    let light =
        Light { position: Point3::new(size.x / 2.0, size.y / 2.0, size.z - 0.3), ambient: 0.35, intensity: 0.9 };
    Scene { seed, kind, size, objects: p.objects, materials: p.materials, faces: p.faces, light }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_kind_gets_its_key_furniture() {
        let wanted = [
            (RoomKind::Living, vec![SOFA, TABLE, BOOKSHELF, WINDOW, DOOR]),
            (RoomKind::Bedroom, vec![BED, CABINET, DESK, CHAIR]),
            (RoomKind::Kitchen, vec![COUNTER, SINK, REFRIGERATOR, CABINET]),
            (RoomKind::Bathroom, vec![BATHTUB, TOILET, SINK]),
            (RoomKind::Office, vec![DESK, CHAIR, BOOKSHELF]),
        ];
        for (kind, classes) in wanted {
            for seed in 0..5 {
                let scene = generate(seed, &SceneConfig { kind: Some(kind), ceiling: true });
                let present: Vec<u16> = scene.objects.iter().map(|o| o.nyu40).collect();
                for c in &classes {
                    assert!(present.contains(c), "{kind:?} seed {seed} lacks {}", name(*c));
                }
            }
        }
    }

    #[test]
    fn furniture_stays_inside_the_room_and_tall_things_near_walls() {
        for seed in 0..30 {
            let scene = generate(seed, &SceneConfig::default());
            for face in &scene.faces {
                for tri in face.triangles() {
                    for p in tri {
                        assert!(p.x > -0.01 && p.y > -0.01 && p.z > -0.01, "seed {seed}: {p:?} outside");
                        assert!(p.x < scene.size.x + 0.01 && p.y < scene.size.y + 0.01 && p.z < scene.size.z + 0.01);
                        let wall_dist = p.x.min(p.y).min(scene.size.x - p.x).min(scene.size.y - p.y);
                        let nyu = scene.objects[face.object as usize].nyu40;
                        if p.z > LOW_HEIGHT && ![WALL, CEILING].contains(&nyu) {
                            assert!(wall_dist < TALL_ZONE + 0.01, "seed {seed}: tall {} at {p:?}", name(nyu));
                        }
                    }
                }
            }
        }
    }
}
