//! Furniture from primitives, in the object's local frame: origin at the centre of
//! the footprint on the floor, x across the object, +y towards its front (the room
//! side for objects against a wall), z up. `m` is the main material, `t` the trim.

use rand::RngExt;
use rand_pcg::Pcg64Mcg;

use super::geometry::ObjectBuilder;

pub fn table(b: &mut ObjectBuilder, w: f64, d: f64, h: f64, m: u32, t: u32) {
    b.block(0.0, 0.0, h - 0.04, w, d, 0.04, m);
    let (lx, ly) = (w / 2.0 - 0.06, d / 2.0 - 0.06);
    for (sx, sy) in [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)] {
        b.block(sx * lx, sy * ly, 0.0, 0.05, 0.05, h - 0.04, t);
    }
}

pub fn round_table(b: &mut ObjectBuilder, r: f64, h: f64, m: u32, t: u32) {
    b.cylinder(0.0, 0.0, h - 0.04, r, 0.04, 16, m);
    b.cylinder(0.0, 0.0, 0.03, 0.04, h - 0.07, 8, t);
    b.cylinder(0.0, 0.0, 0.0, 0.25, 0.03, 12, t);
}

/// A chair facing +y: seat, four legs, a backrest at -y.
pub fn chair(b: &mut ObjectBuilder, m: u32, t: u32) {
    let (w, d, seat) = (0.46, 0.46, 0.45);
    b.block(0.0, 0.0, seat - 0.05, w, d, 0.05, m);
    let (lx, ly) = (w / 2.0 - 0.03, d / 2.0 - 0.03);
    for (sx, sy) in [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)] {
        b.block(sx * lx, sy * ly, 0.0, 0.035, 0.035, seat - 0.05, t);
    }
    // Back posts and the backrest panel.
    for sx in [-1.0, 1.0] {
        b.block(sx * lx, -ly, seat, 0.035, 0.035, 0.45, t);
    }
    b.block(0.0, -ly, seat + 0.18, w - 0.02, 0.03, 0.25, m);
}

pub fn desk(b: &mut ObjectBuilder, w: f64, d: f64, m: u32, t: u32) {
    let h = 0.75;
    b.block(0.0, 0.0, h - 0.03, w, d, 0.03, m);
    for sx in [-1.0, 1.0] {
        b.block(sx * (w / 2.0 - 0.015), 0.0, 0.0, 0.03, d - 0.02, h - 0.03, m);
    }
    b.block(0.0, -d / 2.0 + 0.03, 0.3, w - 0.06, 0.02, h - 0.33, m); // modesty panel
                                                                     // A drawer unit under the right side, with a handle.
    b.block(w / 2.0 - 0.23, 0.02, h - 0.2, 0.4, d - 0.08, 0.17, m);
    b.block(w / 2.0 - 0.23, d / 2.0 - 0.01, h - 0.12, 0.12, 0.02, 0.02, t);
}

pub fn sofa(b: &mut ObjectBuilder, w: f64, m: u32, t: u32) {
    let d = 0.9;
    for (sx, sy) in [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)] {
        b.block(sx * (w / 2.0 - 0.06), sy * (d / 2.0 - 0.06), 0.0, 0.05, 0.05, 0.08, t);
    }
    b.block(0.0, 0.0, 0.08, w, d, 0.32, m); // base
    b.block(0.0, -d / 2.0 + 0.1, 0.4, w, 0.2, 0.45, m); // back
    for sx in [-1.0, 1.0] {
        b.block(sx * (w / 2.0 - 0.1), 0.05, 0.4, 0.2, d - 0.1, 0.22, m); // arms
    }
    let seats = if w > 1.7 { 3 } else { 2 };
    let inner = w - 0.4;
    for k in 0..seats {
        let cx = -inner / 2.0 + inner * (k as f64 + 0.5) / seats as f64;
        b.block(cx, 0.1, 0.4, inner / seats as f64 - 0.02, d - 0.25, 0.12, m); // cushions
    }
}

pub fn bed(b: &mut ObjectBuilder, w: f64, m_frame: u32, m_bedding: u32) {
    let d = 2.05;
    b.block(0.0, 0.0, 0.1, w, d, 0.28, m_frame);
    for (sx, sy) in [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)] {
        b.block(sx * (w / 2.0 - 0.05), sy * (d / 2.0 - 0.05), 0.0, 0.06, 0.06, 0.1, m_frame);
    }
    b.block(0.0, 0.03, 0.38, w - 0.04, d - 0.1, 0.22, m_bedding); // mattress
    b.block(0.0, -d / 2.0 + 0.03, 0.0, w, 0.06, 1.05, m_frame); // headboard
    let pillows = if w > 1.2 { 2 } else { 1 };
    for k in 0..pillows {
        let cx = -w / 2.0 + w * (k as f64 + 0.5) / pillows as f64;
        b.block(cx, -d / 2.0 + 0.3, 0.6, w / pillows as f64 - 0.15, 0.35, 0.12, m_bedding);
    }
}

/// A closed cabinet with doors and handles on its front.
pub fn cabinet(b: &mut ObjectBuilder, w: f64, d: f64, h: f64, z0: f64, m: u32, t: u32) {
    b.block(0.0, 0.0, z0, w, d - 0.02, h, m);
    let doors = ((w / 0.5).round() as usize).max(1);
    let dw = w / doors as f64;
    for k in 0..doors {
        let cx = -w / 2.0 + dw * (k as f64 + 0.5);
        b.block(cx, d / 2.0 - 0.015, z0 + 0.02, dw - 0.01, 0.01, h - 0.04, m);
        let hx = if k % 2 == 0 { cx + dw / 2.0 - 0.06 } else { cx - dw / 2.0 + 0.06 };
        b.block(hx, d / 2.0 - 0.0, z0 + h * 0.5, 0.02, 0.02, 0.12, t);
    }
}

/// An open shelf unit filled with books (the books count as bookshelf, as in ScanNet).
pub fn bookshelf(b: &mut ObjectBuilder, rng: &mut Pcg64Mcg, w: f64, h: f64, m: u32, books: &[u32]) {
    let d = 0.34;
    let th = 0.02;
    for sx in [-1.0, 1.0] {
        b.block(sx * (w / 2.0 - th / 2.0), 0.0, 0.0, th, d, h, m);
    }
    b.block(0.0, -d / 2.0 + 0.005, 0.0, w - 2.0 * th, 0.01, h, m); // back
    let shelves = ((h / 0.36).floor() as usize).max(2);
    let gap = (h - th) / shelves as f64;
    for k in 0..=shelves {
        b.block(0.0, 0.0, k as f64 * gap, w - 2.0 * th, d - 0.01, th, m);
    }
    for k in 0..shelves {
        let z = k as f64 * gap + th;
        let mut x = -w / 2.0 + th + 0.01;
        while x < w / 2.0 - th - 0.05 {
            let bw = rng.random_range(0.02..0.05);
            if rng.random_bool(0.8) && x + bw < w / 2.0 - th {
                let bh = rng.random_range(0.16..(gap - th - 0.03).max(0.17));
                let bd = rng.random_range(0.15..0.26);
                b.block(
                    x + bw / 2.0,
                    -d / 2.0 + 0.01 + bd / 2.0,
                    z,
                    bw - 0.002,
                    bd,
                    bh,
                    books[rng.random_range(0..books.len())],
                );
            }
            x += bw;
        }
    }
}

pub fn refrigerator(b: &mut ObjectBuilder, w: f64, h: f64, m: u32, t: u32) {
    let d = 0.7;
    b.block(0.0, 0.0, 0.0, w, d - 0.03, h, m);
    let split = h * 0.62;
    b.block(0.0, d / 2.0 - 0.02, 0.02, w - 0.01, 0.03, split - 0.03, m); // freezer door
    b.block(0.0, d / 2.0 - 0.02, split + 0.01, w - 0.01, 0.03, h - split - 0.02, m);
    b.block(w / 2.0 - 0.06, d / 2.0 + 0.01, split - 0.45, 0.03, 0.03, 0.35, t);
    b.block(w / 2.0 - 0.06, d / 2.0 + 0.01, split + 0.08, 0.03, 0.03, 0.35, t);
}

pub fn toilet(b: &mut ObjectBuilder, m: u32) {
    b.block(0.0, 0.05, 0.0, 0.24, 0.36, 0.3, m); // pedestal
    b.cylinder(0.0, 0.12, 0.3, 0.19, 0.1, 14, m); // bowl and seat
    b.block(0.0, -0.2, 0.3, 0.42, 0.18, 0.45, m); // tank
}

/// An open basin (bottom and four walls).
fn basin(b: &mut ObjectBuilder, w: f64, d: f64, z0: f64, h: f64, wall: f64, m: u32) {
    b.block(0.0, 0.0, z0, w, d, wall, m);
    for sy in [-1.0, 1.0] {
        b.block(0.0, sy * (d / 2.0 - wall / 2.0), z0 + wall, w, wall, h - wall, m);
    }
    for sx in [-1.0, 1.0] {
        b.block(sx * (w / 2.0 - wall / 2.0), 0.0, z0 + wall, wall, d - 2.0 * wall, h - wall, m);
    }
}

pub fn pedestal_sink(b: &mut ObjectBuilder, m: u32, t: u32) {
    b.block(0.0, -0.05, 0.0, 0.18, 0.18, 0.7, m);
    basin(b, 0.55, 0.42, 0.7, 0.16, 0.04, m);
    b.block(0.0, -0.16, 0.86, 0.04, 0.08, 0.12, t); // tap
}

pub fn counter_sink(b: &mut ObjectBuilder, z0: f64, m: u32, t: u32) {
    basin(b, 0.6, 0.42, z0, 0.12, 0.03, m);
    b.block(0.0, -0.195, z0 + 0.12, 0.04, 0.03, 0.18, t); // tap, on the back rim
}

pub fn bathtub(b: &mut ObjectBuilder, w: f64, m: u32) {
    basin(b, w, 0.75, 0.0, 0.56, 0.07, m);
}

/// A counter top slab over a run of base cabinets (built separately, as cabinets).
pub fn counter_top(b: &mut ObjectBuilder, w: f64, d: f64, z: f64, m: u32) {
    b.block(0.0, 0.01, z, w, d + 0.02, 0.04, m);
}

pub fn nightstand(b: &mut ObjectBuilder, m: u32, t: u32) {
    b.block(0.0, 0.0, 0.0, 0.45, 0.4, 0.55, m);
    b.block(0.0, 0.2, 0.38, 0.4, 0.01, 0.14, m);
    b.block(0.0, 0.21, 0.44, 0.1, 0.02, 0.02, t);
}

pub fn stool(b: &mut ObjectBuilder, m: u32, t: u32) {
    b.cylinder(0.0, 0.0, 0.6, 0.18, 0.05, 14, m);
    for k in 0..3 {
        let a = std::f64::consts::TAU * k as f64 / 3.0;
        b.block(0.13 * a.cos(), 0.13 * a.sin(), 0.0, 0.03, 0.03, 0.6, t);
    }
}

pub fn ottoman(b: &mut ObjectBuilder, m: u32) {
    b.block(0.0, 0.0, 0.0, 0.6, 0.6, 0.42, m);
}

/// A door 4 cm proud of the wall (the wall is at local y = -0.0): panel, frame, handle.
pub fn door(b: &mut ObjectBuilder, w: f64, h: f64, m: u32, t: u32) {
    b.block(0.0, 0.02, 0.0, w, 0.04, h, m);
    for sx in [-1.0, 1.0] {
        b.block(sx * (w / 2.0 + 0.03), 0.025, 0.0, 0.06, 0.05, h + 0.06, m);
    }
    b.block(0.0, 0.025, h, w + 0.12, 0.05, 0.06, m);
    b.block(w / 2.0 - 0.1, 0.06, 1.0, 0.12, 0.03, 0.025, t);
}

/// A framed window pane set on the wall, from `z0` to `z1`.
pub fn window(b: &mut ObjectBuilder, w: f64, z0: f64, z1: f64, glass: u32, frame: u32) {
    let h = z1 - z0;
    b.block(0.0, 0.005, z0, w, 0.01, h, glass);
    let f = 0.05;
    b.block(0.0, 0.03, z0 - f, w + 2.0 * f, 0.06, f, frame); // sill
    b.block(0.0, 0.025, z1, w + 2.0 * f, 0.05, f, frame);
    for sx in [-1.0, 1.0] {
        b.block(sx * (w / 2.0 + f / 2.0), 0.025, z0, f, 0.05, h, frame);
    }
    b.block(0.0, 0.02, z0, 0.03, 0.04, h, frame); // mullion
}

pub fn picture(b: &mut ObjectBuilder, w: f64, h: f64, zc: f64, art: u32, frame: u32) {
    b.block(0.0, 0.015, zc - h / 2.0, w, 0.03, h, frame);
    b.block(0.0, 0.031, zc - h / 2.0 + 0.03, w - 0.06, 0.002, h - 0.06, art);
}
