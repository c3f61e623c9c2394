//! Per-class appearance: each class draws its materials from colour families that
//! overlap with other classes' (wood for tables, desks, doors, cabinets and floors;
//! white for walls, fridges and bathroom ceramics), so colour helps but never decides.

use rand::RngExt;
use rand_pcg::Pcg64Mcg;

use super::classes::*;
use super::texture::{Material, Pattern};

const WOODS: [([f32; 3], [f32; 3]); 4] = [
    ([0.62, 0.45, 0.28], [0.48, 0.32, 0.18]), // oak
    ([0.32, 0.20, 0.12], [0.22, 0.13, 0.08]), // walnut
    ([0.52, 0.27, 0.16], [0.40, 0.19, 0.11]), // cherry
    ([0.78, 0.68, 0.52], [0.66, 0.56, 0.40]), // birch
];
const WHITES: [[f32; 3]; 4] = [[0.86, 0.86, 0.84], [0.83, 0.80, 0.72], [0.74, 0.75, 0.76], [0.90, 0.89, 0.86]];
const PAINTS: [[f32; 3]; 6] = [
    [0.85, 0.84, 0.80],
    [0.80, 0.76, 0.64],
    [0.66, 0.74, 0.80],
    [0.70, 0.78, 0.68],
    [0.70, 0.70, 0.70],
    [0.80, 0.70, 0.64],
];
const FABRICS: [[f32; 3]; 7] = [
    [0.20, 0.30, 0.55],
    [0.45, 0.45, 0.48],
    [0.70, 0.62, 0.50],
    [0.55, 0.15, 0.15],
    [0.25, 0.45, 0.30],
    [0.15, 0.15, 0.17],
    [0.75, 0.72, 0.68],
];
const METALS: [[f32; 3]; 3] = [[0.60, 0.62, 0.65], [0.10, 0.10, 0.11], [0.80, 0.80, 0.80]];

fn pick<T: Copy>(rng: &mut Pcg64Mcg, xs: &[T]) -> T {
    xs[rng.random_range(0..xs.len())]
}

/// Slight per-instance variation of a colour.
fn jitter(rng: &mut Pcg64Mcg, c: [f32; 3]) -> [f32; 3] {
    let k = rng.random_range(0.9f32..1.1);
    let mut out = [0.0; 3];
    for (o, v) in out.iter_mut().zip(c) {
        *o = (v * k + rng.random_range(-0.03f32..0.03)).clamp(0.02, 0.98);
    }
    out
}

fn darker(c: [f32; 3], k: f32) -> [f32; 3] {
    [c[0] * k, c[1] * k, c[2] * k]
}

pub fn wood(rng: &mut Pcg64Mcg) -> Material {
    let (a, b) = pick(rng, &WOODS);
    Material {
        pattern: Pattern::Wood,
        base: jitter(rng, a),
        alt: b,
        scale: rng.random_range(0.08..0.2),
        seed: rng.random(),
    }
}

pub fn plain(rng: &mut Pcg64Mcg, colours: &[[f32; 3]]) -> Material {
    let c = {
        let c = pick(rng, colours);
        jitter(rng, c)
    };
    Material { pattern: Pattern::Plain, base: c, alt: c, scale: rng.random_range(0.3..1.0), seed: rng.random() }
}

pub fn fabric(rng: &mut Pcg64Mcg) -> Material {
    let c = {
        let c = pick(rng, &FABRICS);
        jitter(rng, c)
    };
    Material {
        pattern: Pattern::Fabric,
        base: c,
        alt: darker(c, 0.7),
        scale: rng.random_range(0.1..0.3),
        seed: rng.random(),
    }
}

pub fn metal(rng: &mut Pcg64Mcg) -> Material {
    let c = pick(rng, &METALS);
    Material { pattern: Pattern::Metal, base: c, alt: c, scale: 0.5, seed: rng.random() }
}

pub fn ceramic(rng: &mut Pcg64Mcg) -> Material {
    let c = {
        let c = pick(rng, &WHITES);
        jitter(rng, c)
    };
    Material { pattern: Pattern::Ceramic, base: c, alt: c, scale: 0.2, seed: rng.random() }
}

pub fn tile(rng: &mut Pcg64Mcg) -> Material {
    let c = {
        let c = pick(rng, &[[0.70, 0.70, 0.68], [0.72, 0.64, 0.52], [0.45, 0.45, 0.47], [0.85, 0.85, 0.85]]);
        jitter(rng, c)
    };
    Material {
        pattern: Pattern::Tile,
        base: c,
        alt: darker(c, 0.6),
        scale: rng.random_range(0.2..0.5),
        seed: rng.random(),
    }
}

pub fn art(rng: &mut Pcg64Mcg) -> Material {
    let mut c = || [rng.random_range(0.05f32..0.9), rng.random_range(0.05f32..0.9), rng.random_range(0.05f32..0.9)];
    let (base, alt) = (c(), c());
    Material { pattern: Pattern::Art, base, alt, scale: rng.random_range(0.1..0.3), seed: rng.random() }
}

/// The main material of an object of class `nyu40`.
pub fn primary(rng: &mut Pcg64Mcg, nyu40: u16) -> Material {
    let coin = |rng: &mut Pcg64Mcg, p: f64| rng.random_bool(p);
    match nyu40 {
        WALL => {
            if coin(rng, 0.15) {
                tile(rng)
            } else {
                plain(rng, &PAINTS)
            }
        }
        FLOOR => match rng.random_range(0..3) {
            0 => wood(rng),
            1 => tile(rng),
            _ => fabric(rng), // carpet
        },
        CEILING => plain(rng, &WHITES),
        CABINET | DESK | TABLE | BOOKSHELF | DOOR | OTHER_FURNITURE => {
            if coin(rng, 0.65) {
                wood(rng)
            } else {
                plain(rng, &WHITES)
            }
        }
        BED | SOFA | CURTAIN | SHOWER_CURTAIN => fabric(rng),
        CHAIR => {
            if coin(rng, 0.5) {
                wood(rng)
            } else {
                fabric(rng)
            }
        }
        COUNTER => {
            if coin(rng, 0.5) {
                plain(rng, &[[0.18, 0.18, 0.20], [0.35, 0.33, 0.30]])
            } else {
                ceramic(rng)
            }
        }
        REFRIGERATOR => {
            if coin(rng, 0.5) {
                metal(rng)
            } else {
                plain(rng, &WHITES)
            }
        }
        TOILET | SINK | BATHTUB => ceramic(rng),
        WINDOW => Material {
            pattern: Pattern::Plain,
            base: jitter(rng, [0.62, 0.76, 0.90]),
            alt: [0.62, 0.76, 0.90],
            scale: 2.0,
            seed: rng.random(),
        },
        PICTURE => art(rng),
        _ => plain(rng, &WHITES),
    }
}

/// A secondary material for frames, legs, handles and the like.
pub fn trim(rng: &mut Pcg64Mcg) -> Material {
    if rng.random_bool(0.5) {
        metal(rng)
    } else {
        plain(rng, &[[0.9, 0.9, 0.9], [0.12, 0.12, 0.12], [0.4, 0.3, 0.2]])
    }
}
