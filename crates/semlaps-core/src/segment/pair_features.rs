//! The kernel inputs of SegConvNet's weight-net, per segment and neighbour: the offset
//! r = s_y - s_x and the view-invariant pair features phi_xy (the paper's "Segment-
//! Convolutional Network"; the definition and its conventions are those of
//! `semlaps.models.segconv.pair_features`, which trains the network). Computed here
//! rather than inside the ONNX graph: as dozens of small tensor operations it was most
//! of the graph's run time.

use rayon::prelude::*;

use crate::{Error, Result};

/// Below this length r counts as zero (the segment itself, or a coincident one).
const ZERO_OFFSET: f32 = 1e-9;
/// Below this length n_x counts as parallel to r^.
const PARALLEL: f32 = 1e-6;

/// Which kernel inputs the network takes (its ablation switches).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct KernelLayout {
    /// phi_xy after r (else r alone).
    pub view_invariant: bool,
    /// phi_xy keeps its two directional variances sigma_x, sigma_y.
    pub directional_variances: bool,
}

impl KernelLayout {
    /// Values per (segment, neighbour) pair.
    pub fn width(&self) -> usize {
        match (self.view_invariant, self.directional_variances) {
            (false, _) => 3,
            (true, true) => FULL_WIDTH,
            (true, false) => FULL_WIDTH - 2,
        }
    }
}

/// Segments as the network sees them.
pub struct Segments<'a> {
    pub centres: &'a [[f32; 3]],
    /// Unit normals.
    pub normals: &'a [[f32; 3]],
    /// Row-major 3x3 covariances.
    pub covariances: &'a [[f32; 9]],
    /// `k` neighbour indices per segment, row-major.
    pub neighbours: &'a [u32],
    pub k: usize,
}

fn sub(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn scale(a: [f32; 3], s: f32) -> [f32; 3] {
    [a[0] * s, a[1] * s, a[2] * s]
}

fn cross(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

fn norm(a: [f32; 3]) -> f32 {
    dot(a, a).sqrt()
}

/// sqrt(u^T cov u), the spread of a segment along the unit direction u.
fn spread(cov: &[f32; 9], u: [f32; 3]) -> f32 {
    let q: f32 = (0..3).flat_map(|i| (0..3).map(move |j| u[i] * cov[3 * i + j] * u[j])).sum();
    q.max(0.0).sqrt()
}

/// A unit vector perpendicular to the unit vector `u`: the coordinate axis least aligned
/// with it (the first on ties), without its `u` component.
fn perpendicular(u: [f32; 3]) -> [f32; 3] {
    let a = u.map(f32::abs);
    let i = if a[0] <= a[1] && a[0] <= a[2] {
        0
    } else if a[1] <= a[2] {
        1
    } else {
        2
    };
    let mut axis = [0.0; 3];
    axis[i] = 1.0;
    let p = sub(axis, scale(u, dot(axis, u)));
    scale(p, 1.0 / norm(p).max(ZERO_OFFSET))
}

/// The full kernel inputs of segment x and neighbour y: r, then [n_x.n_y, r^.n_x,
/// r^.n_y, n_y.v, n_y.w, r.n_x, r.(n_y x n_x), |r|, sigma_x, sigma_y] with (r^, v, w)
/// the frame Gram-Schmidt builds from r^ and n_x. (A layout takes a prefix of them.)
#[inline(always)]
fn pair(s: &Segments, x: usize, y: usize) -> [f32; FULL_WIDTH] {
    let r = sub(s.centres[y], s.centres[x]);
    let (nx, ny) = (s.normals[x], s.normals[y]);
    let dist = norm(r);
    let r_hat = scale(r, 1.0 / dist.max(ZERO_OFFSET));
    let v = if dist > ZERO_OFFSET {
        let v = sub(nx, scale(r_hat, dot(nx, r_hat)));
        let v_norm = norm(v);
        if v_norm > PARALLEL {
            scale(v, 1.0 / v_norm)
        } else {
            perpendicular(r_hat)
        }
    } else {
        nx
    };
    let w = cross(r_hat, v);
    [
        r[0],
        r[1],
        r[2],
        dot(nx, ny),
        dot(r_hat, nx),
        dot(r_hat, ny),
        dot(ny, v),
        dot(ny, w),
        dot(r, nx),
        dot(r, cross(ny, nx)),
        dist,
        spread(&s.covariances[x], r_hat),
        spread(&s.covariances[y], r_hat),
    ]
}

/// Values per pair with every input (`KernelLayout::width` of the full layout).
const FULL_WIDTH: usize = 13;

/// Neighbours computed side by side: the pair features of a row's neighbours are
/// computed term by term across this many lanes, which the compiler turns into vector
/// instructions (the scalar `pair`, one neighbour at a time, is bound by its square roots
/// and divisions). Same operations in the same order, so the same bits.
const LANES: usize = 8;

/// Writes the inputs of row `x` (its k neighbours) into `out`, `W` values per pair: a
/// length known when compiling makes each pair's copy a few moves, not a memcpy call.
#[inline]
fn row_into<const W: usize>(s: &Segments, x: usize, out: &mut [f32]) {
    let neighbours = &s.neighbours[x * s.k..(x + 1) * s.k];
    if W == 3 {
        for (slot, &y) in out.chunks_exact_mut(W).zip(neighbours) {
            slot.copy_from_slice(&sub(s.centres[y as usize], s.centres[x])[..W]);
        }
        return;
    }
    let mut lanes = neighbours.chunks_exact(LANES);
    let mut slots = out.chunks_exact_mut(W * LANES);
    for (ys, slot) in (&mut lanes).zip(&mut slots) {
        let values = pairs_in_lanes(s, x, ys.try_into().expect("chunks of LANES"));
        for (l, pair) in slot.chunks_exact_mut(W).enumerate() {
            pair.copy_from_slice(&values[l][..W]);
        }
    }
    let done = neighbours.len() - lanes.remainder().len();
    for (slot, &y) in out[done * W..].chunks_exact_mut(W).zip(lanes.remainder()) {
        slot.copy_from_slice(&pair(s, x, y as usize)[..W]);
    }
}

/// `row_into` of the full layout, built for AVX2: eight lanes in one register.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn full_row_avx2(s: &Segments, x: usize, out: &mut [f32]) {
    row_into::<FULL_WIDTH>(s, x, out)
}

#[cfg(not(target_arch = "x86_64"))]
unsafe fn full_row_avx2(s: &Segments, x: usize, out: &mut [f32]) {
    row_into::<FULL_WIDTH>(s, x, out)
}

/// `pair(s, x, y)` for the `LANES` neighbours `ys`, term by term across them. Lanes
/// where r is zero or n_x lies along r^ (the segment itself; rare otherwise) take the
/// scalar `pair`, which handles them.
#[inline(always)]
fn pairs_in_lanes(s: &Segments, x: usize, ys: &[u32; LANES]) -> [[f32; FULL_WIDTH]; LANES] {
    type L = [f32; LANES];
    #[inline(always)]
    fn lane(f: impl Fn(usize) -> f32) -> L {
        std::array::from_fn(f)
    }
    let (cx, nx, cov_x) = (s.centres[x], s.normals[x], &s.covariances[x]);
    let y = ys.map(|y| y as usize);
    let r: [L; 3] = std::array::from_fn(|a| lane(|l| s.centres[y[l]][a] - cx[a]));
    let ny: [L; 3] = std::array::from_fn(|a| lane(|l| s.normals[y[l]][a]));
    let cov_y: [L; 9] = std::array::from_fn(|e| lane(|l| s.covariances[y[l]][e]));
    let dot3 = |a: [&L; 3], b: [&L; 3]| lane(|l| a[0][l] * b[0][l] + a[1][l] * b[1][l] + a[2][l] * b[2][l]);
    let dot_fixed = |a: [&L; 3], b: [f32; 3]| lane(|l| a[0][l] * b[0] + a[1][l] * b[1] + a[2][l] * b[2]);
    let dist = lane(|l| (r[0][l] * r[0][l] + r[1][l] * r[1][l] + r[2][l] * r[2][l]).sqrt());
    let inv = lane(|l| 1.0 / dist[l].max(ZERO_OFFSET));
    let r_hat: [L; 3] = std::array::from_fn(|a| lane(|l| r[a][l] * inv[l]));
    let r_hat_ref = [&r_hat[0], &r_hat[1], &r_hat[2]];
    // v: n_x without its r^ component, normalised.
    let along = dot_fixed(r_hat_ref, nx);
    let v_raw: [L; 3] = std::array::from_fn(|a| lane(|l| nx[a] - r_hat[a][l] * along[l]));
    let v_norm = lane(|l| (v_raw[0][l] * v_raw[0][l] + v_raw[1][l] * v_raw[1][l] + v_raw[2][l] * v_raw[2][l]).sqrt());
    let v_inv = lane(|l| 1.0 / v_norm[l]);
    let v: [L; 3] = std::array::from_fn(|a| lane(|l| v_raw[a][l] * v_inv[l]));
    let w: [L; 3] = [
        lane(|l| r_hat[1][l] * v[2][l] - r_hat[2][l] * v[1][l]),
        lane(|l| r_hat[2][l] * v[0][l] - r_hat[0][l] * v[2][l]),
        lane(|l| r_hat[0][l] * v[1][l] - r_hat[1][l] * v[0][l]),
    ];
    let ny_x_nx: [L; 3] = [
        lane(|l| ny[1][l] * nx[2] - ny[2][l] * nx[1]),
        lane(|l| ny[2][l] * nx[0] - ny[0][l] * nx[2]),
        lane(|l| ny[0][l] * nx[1] - ny[1][l] * nx[0]),
    ];
    let (r_ref, ny_ref) = ([&r[0], &r[1], &r[2]], [&ny[0], &ny[1], &ny[2]]);
    let (v_ref, w_ref) = ([&v[0], &v[1], &v[2]], [&w[0], &w[1], &w[2]]);
    // sqrt(u^T cov u), summed in `spread`'s order.
    #[inline(always)]
    fn spread_of(r_hat: &[L; 3], cov: impl Fn(usize, usize) -> f32) -> L {
        lane(|l| {
            let u = [r_hat[0][l], r_hat[1][l], r_hat[2][l]];
            let mut q = u[0] * cov(0, l) * u[0];
            for e in 1..9 {
                q += u[e / 3] * cov(e, l) * u[e % 3];
            }
            q.max(0.0).sqrt()
        })
    }
    let terms: [L; FULL_WIDTH] = [
        r[0],
        r[1],
        r[2],
        dot_fixed(ny_ref, nx),
        along,
        dot3(r_hat_ref, ny_ref),
        dot3(ny_ref, v_ref),
        dot3(ny_ref, w_ref),
        dot_fixed(r_ref, nx),
        dot3(r_ref, [&ny_x_nx[0], &ny_x_nx[1], &ny_x_nx[2]]),
        dist,
        spread_of(&r_hat, |e, _| cov_x[e]),
        spread_of(&r_hat, |e, l| cov_y[e][l]),
    ];
    let mut out: [[f32; FULL_WIDTH]; LANES] = std::array::from_fn(|l| std::array::from_fn(|t| terms[t][l]));
    for l in 0..LANES {
        if !(dist[l] > ZERO_OFFSET && v_norm[l] > PARALLEL) {
            out[l] = pair(s, x, y[l]);
        }
    }
    out
}

/// Kernel inputs (rows.len() x k x layout.width(), row-major) of the segments `rows`.
pub fn kernel_inputs(s: &Segments, rows: &[usize], layout: KernelLayout) -> Result<Vec<f32>> {
    let n = s.centres.len();
    if s.normals.len() != n || s.covariances.len() != n || s.k == 0 || s.neighbours.len() != n * s.k {
        return Err(Error::invalid(format!(
            "{n} centres need as many normals and covariances and k > 0 neighbours each \
             (got {} normals, {} covariances, {} neighbour indices for k = {})",
            s.normals.len(),
            s.covariances.len(),
            s.neighbours.len(),
            s.k
        )));
    }
    if let Some(bad) = s.neighbours.iter().find(|&&j| j as usize >= n) {
        return Err(Error::invalid(format!("neighbour index {bad} is out of range for {n} segments")));
    }
    if let Some(bad) = rows.iter().find(|&&x| x >= n) {
        return Err(Error::invalid(format!("row {bad} is out of range for {n} segments")));
    }
    let d = layout.width();
    let mut out = vec![0.0f32; rows.len() * s.k * d];
    let avx2 = crate::map::has_avx2_fma();
    out.par_chunks_mut(s.k * d).zip(rows.par_iter()).for_each(|(block, &x)| match d {
        3 => row_into::<3>(s, x, block),
        11 => row_into::<11>(s, x, block),
        _ if avx2 => {
            // SAFETY: the CPU has AVX2 and FMA (`has_avx2_fma`).
            unsafe { full_row_avx2(s, x, block) }
        }
        _ => row_into::<FULL_WIDTH>(s, x, block),
    });
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    const FULL: KernelLayout = KernelLayout { view_invariant: true, directional_variances: true };

    type Two = ([[f32; 3]; 2], [[f32; 3]; 2], [[f32; 9]; 2]);

    fn two_segments() -> Two {
        let centres = [[0.0, 0.0, 0.0], [1.0, 0.0, 1.0]];
        let normals = [[0.0, 0.0, 1.0], [0.0, 1.0, 0.0]];
        let covariances =
            [[4.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0], [0.25, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 9.0]];
        (centres, normals, covariances)
    }

    #[test]
    fn pair_features_match_hand_computed_values() {
        let (centres, normals, covariances) = two_segments();
        let s = Segments {
            centres: &centres,
            normals: &normals,
            covariances: &covariances,
            neighbours: &[0, 1, 1, 0],
            k: 2,
        };
        let out = kernel_inputs(&s, &[0, 1], FULL).unwrap();
        let s2 = 2f32.sqrt();
        // x = 0, y = 1: r = (1, 0, 1), r^ = r/sqrt2, v = (-1, 0, 1)/sqrt2, w = r^ x v = (0, -1, 0).
        let expected = [1.0, 0.0, 1.0, 0.0, 1.0 / s2, 0.0, 0.0, -1.0, 1.0, 1.0, s2, 2.5f32.sqrt(), 4.625f32.sqrt()];
        for (a, b) in out[13..26].iter().zip(expected) {
            assert!((a - b).abs() < 1e-6, "{:?}", &out[13..26]);
        }
        // The segment itself: r = 0, so only n_x.n_y and n_y.v (v = n_x) are non-zero.
        assert_eq!(&out[..13], &[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        // Row 1 sees row 0 at -r.
        assert_eq!(&out[39..42], &[-1.0, 0.0, -1.0]);
        // The ablations keep a prefix.
        let short = KernelLayout { view_invariant: true, directional_variances: false };
        let out_short = kernel_inputs(&s, &[0], short).unwrap();
        assert_eq!(&out_short[11..22], &out[13..24]);
        let rel = kernel_inputs(&s, &[0], KernelLayout { view_invariant: false, directional_variances: true }).unwrap();
        assert_eq!(rel, vec![0.0, 0.0, 0.0, 1.0, 0.0, 1.0]);
    }

    #[test]
    fn a_normal_along_the_offset_gets_a_perpendicular_frame() {
        let centres = [[0.0, 0.0, 0.0], [0.0, 0.0, 2.0]];
        let normals = [[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]];
        let cov = [[0.0; 9]; 2];
        let s = Segments { centres: &centres, normals: &normals, covariances: &cov, neighbours: &[0, 1, 1, 0], k: 2 };
        let out = kernel_inputs(&s, &[0], FULL).unwrap();
        // r^ = z = n_x: v falls back to the x axis, w = z x x = y.
        let phi = &out[16..26];
        assert!(phi.iter().all(|v| v.is_finite()));
        assert_eq!(phi[3], 1.0, "n_y.v with v = x"); // n_y = x
        assert_eq!(phi[4], 0.0, "n_y.w with w = y");
    }

    #[test]
    fn bad_inputs_are_refused() {
        let (centres, normals, covariances) = two_segments();
        let s = Segments {
            centres: &centres,
            normals: &normals,
            covariances: &covariances,
            neighbours: &[0, 2, 1, 0],
            k: 2,
        };
        assert!(kernel_inputs(&s, &[0], FULL).unwrap_err().to_string().contains("neighbour index 2"));
        let s = Segments { neighbours: &[0, 1, 1, 0], ..s };
        assert!(kernel_inputs(&s, &[5], FULL).unwrap_err().to_string().contains("row 5"));
        let s = Segments { neighbours: &[0, 1, 1], ..s };
        assert!(kernel_inputs(&s, &[0], FULL).is_err());
    }
}
