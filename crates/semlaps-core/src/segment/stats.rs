//! Running sums of a segment's elements: adding or removing an element, or merging two
//! segments, is O(1), and the mean, covariance and normal follow from the sums.

use nalgebra::{Matrix3, Vector3};

#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SegmentStats {
    pub count: u32,
    pub sum_pos: [f64; 3],
    /// Sums of x x^T: xx, xy, xz, yy, yz, zz.
    pub sum_outer: [f64; 6],
    pub sum_normal: [f64; 3],
}

impl SegmentStats {
    pub fn of(p: &[f64; 3], n: &[f64; 3]) -> Self {
        let mut s = SegmentStats::default();
        s.add(p, n);
        s
    }

    fn apply(&mut self, p: &[f64; 3], n: &[f64; 3], sign: f64) {
        for k in 0..3 {
            self.sum_pos[k] += sign * p[k];
            self.sum_normal[k] += sign * n[k];
        }
        let o = [p[0] * p[0], p[0] * p[1], p[0] * p[2], p[1] * p[1], p[1] * p[2], p[2] * p[2]];
        for (acc, v) in self.sum_outer.iter_mut().zip(o) {
            *acc += sign * v;
        }
    }

    pub fn add(&mut self, p: &[f64; 3], n: &[f64; 3]) {
        self.count += 1;
        self.apply(p, n, 1.0);
    }

    /// Removes an element that was added before.
    pub fn remove(&mut self, p: &[f64; 3], n: &[f64; 3]) {
        debug_assert!(self.count > 0);
        self.count -= 1;
        self.apply(p, n, -1.0);
    }

    /// An element's normal turned from `from` to `to` (its position stayed): only the
    /// normal sum moves, so the position sums stay exactly as they were.
    pub fn turn(&mut self, from: &[f64; 3], to: &[f64; 3]) {
        self.shift_normal_sum(&[to[0] - from[0], to[1] - from[1], to[2] - from[2]]);
    }

    /// Normals that turned in place, `by` the sum of their changes.
    pub fn shift_normal_sum(&mut self, by: &[f64; 3]) {
        for (acc, d) in self.sum_normal.iter_mut().zip(by) {
            *acc += d;
        }
    }

    pub fn merge(&mut self, o: &SegmentStats) {
        self.count += o.count;
        for k in 0..3 {
            self.sum_pos[k] += o.sum_pos[k];
            self.sum_normal[k] += o.sum_normal[k];
        }
        for (acc, v) in self.sum_outer.iter_mut().zip(o.sum_outer) {
            *acc += v;
        }
    }

    /// Takes out elements summed in `o`, all of which were added before.
    pub fn subtract(&mut self, o: &SegmentStats) {
        debug_assert!(self.count >= o.count);
        self.count -= o.count;
        for k in 0..3 {
            self.sum_pos[k] -= o.sum_pos[k];
            self.sum_normal[k] -= o.sum_normal[k];
        }
        for (acc, v) in self.sum_outer.iter_mut().zip(o.sum_outer) {
            *acc -= v;
        }
    }

    pub fn mean(&self) -> Vector3<f64> {
        Vector3::from(self.sum_pos) / self.count.max(1) as f64
    }

    /// Population covariance of the positions.
    pub fn covariance(&self) -> Matrix3<f64> {
        let n = self.count.max(1) as f64;
        let m = self.mean();
        let o = self.sum_outer.map(|v| v / n);
        Matrix3::new(o[0], o[1], o[2], o[1], o[3], o[4], o[2], o[4], o[5]) - m * m.transpose()
    }

    /// Unit mean normal (zero if the normals cancel out).
    pub fn normal(&self) -> Vector3<f64> {
        let n = Vector3::from(self.sum_normal);
        let len = n.norm();
        if len > 1e-12 {
            n / len
        } else {
            Vector3::zeros()
        }
    }

    /// The clean-up cost of this segment, ready to evaluate for many elements.
    pub fn cost_model(&self, eps: f64, nu: f64) -> CostModel {
        CostModel {
            mean: self.mean(),
            inverse: (self.covariance() + Matrix3::identity() * eps).try_inverse().unwrap_or_else(Matrix3::zeros),
            normal: self.normal(),
            nu,
        }
    }

    /// Equality up to floating-point rounding (sums recomputed in another order differ slightly).
    pub fn approx_eq(&self, o: &SegmentStats, tol: f64) -> bool {
        let close = |a: &[f64], b: &[f64]| a.iter().zip(b).all(|(x, y)| (x - y).abs() <= tol * (1.0 + x.abs()));
        self.count == o.count
            && close(&self.sum_pos, &o.sum_pos)
            && close(&self.sum_outer, &o.sum_outer)
            && close(&self.sum_normal, &o.sum_normal)
    }
}

/// QPOS's clean-up cost of moving an element to one segment:
/// C(i, l) = (p_i - mu_l)^T (Sigma_l + eps I)^-1 (p_i - mu_l) + nu (1 - |n_i . n_l|).
#[derive(Clone, Copy, Debug)]
pub struct CostModel {
    mean: Vector3<f64>,
    inverse: Matrix3<f64>,
    normal: Vector3<f64>,
    nu: f64,
}

impl CostModel {
    #[inline]
    pub fn cost(&self, p: &[f64; 3], n: &[f64; 3]) -> f64 {
        let d = Vector3::from(*p) - self.mean;
        (d.transpose() * self.inverse * d)[0] + self.nu * (1.0 - Vector3::from(*n).dot(&self.normal).abs())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn merge_and_unmerge_equal_recomputation() {
        let pts: Vec<[f64; 3]> = (0..50).map(|i| [i as f64 * 0.1, (i * 7 % 13) as f64 * 0.05, 1.0]).collect();
        let up = [0.0, 0.0, 1.0];
        let (mut a, mut b) = (SegmentStats::default(), SegmentStats::default());
        for (i, p) in pts.iter().enumerate() {
            if i % 3 == 0 {
                a.add(p, &up)
            } else {
                b.add(p, &up)
            }
        }
        let mut all = a;
        all.merge(&b);
        let mut direct = SegmentStats::default();
        pts.iter().for_each(|p| direct.add(p, &up));
        assert!(all.approx_eq(&direct, 1e-12));
        // Un-merge b element by element: back to a.
        for (i, p) in pts.iter().enumerate() {
            if i % 3 != 0 {
                all.remove(p, &up);
            }
        }
        assert!(all.approx_eq(&a, 1e-9));
        // Subtracting b's sums at once does the same.
        let mut whole = direct;
        whole.subtract(&b);
        assert!(whole.approx_eq(&a, 1e-9));
        // Turning a normal moves the normal sum only: the position sums stay bit for bit.
        let mut turned = direct;
        let tilted = [0.6, 0.0, 0.8];
        turned.turn(&up, &tilted);
        assert_eq!((turned.count, turned.sum_pos, turned.sum_outer), (direct.count, direct.sum_pos, direct.sum_outer));
        let mut again = SegmentStats::default();
        pts.iter().enumerate().for_each(|(i, p)| again.add(p, if i == 0 { &tilted } else { &up }));
        assert!(turned.approx_eq(&again, 1e-12));
        // A plane z = 1 has zero variance along z and normal +z.
        assert!(direct.covariance()[(2, 2)].abs() < 1e-12);
        assert!((direct.normal() - Vector3::z()).norm() < 1e-12);
    }
}
