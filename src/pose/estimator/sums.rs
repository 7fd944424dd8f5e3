//! The pose estimator's Gauss-Newton sums per correspondence: point-to-point in closed form,
//! point-to-plane by its Jacobian.

use super::skew;
use nalgebra::{Matrix3, Matrix6, Vector3, Vector6};

/// Sums of one side's correspondences (p, q) with weights w, e = p - q, from which the
/// Gauss-Newton system of `Σ w |exp(ξ) p - q|²` follows in closed form: with
/// J = [I | -[p]x], JᵀJ = [[I, -[p]x], [[p]x, |p|²I - ppᵀ]] and Jᵀe = [e; p x e]. Thirty
/// multiply-adds per correspondence instead of the 3x6 matrix products.
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct NormalSums {
    w: f64,
    p: Vector3<f64>,
    ppt: Matrix3<f64>,
    pp: f64,
    e: Vector3<f64>,
    pxe: Vector3<f64>,
}

impl NormalSums {
    #[inline]
    pub(super) fn add(&mut self, p: &[f32; 3], q: &[f32; 3], w: f64) {
        let p = Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
        let e = p - Vector3::new(f64::from(q[0]), f64::from(q[1]), f64::from(q[2]));
        self.w += w;
        self.p += w * p;
        self.ppt += w * p * p.transpose();
        self.pp += w * p.norm_squared();
        self.e += w * e;
        self.pxe += w * p.cross(&e);
    }

    /// Adds this side's system, scaled by `s`, to (h, g).
    pub(super) fn add_to(&self, s: f64, h: &mut Matrix6<f64>, g: &mut Vector6<f64>) {
        let px = skew(&self.p);
        let mut blk = Matrix6::<f64>::zeros();
        blk.fixed_view_mut::<3, 3>(0, 0).copy_from(&(Matrix3::identity() * self.w));
        blk.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-px));
        blk.fixed_view_mut::<3, 3>(3, 0).copy_from(&px);
        blk.fixed_view_mut::<3, 3>(3, 3).copy_from(&(Matrix3::identity() * self.pp - self.ppt));
        *h += s * blk;
        g.fixed_rows_mut::<3>(0).axpy(s, &self.e, 1.0);
        g.fixed_rows_mut::<3>(3).axpy(s, &self.pxe, 1.0);
    }
}

/// The Gauss-Newton system of point-to-plane residuals `r = n · (exp(ξ) p - q)`:
/// J = [n; p x n].
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct PlaneSums {
    pub(super) h: Matrix6<f64>,
    pub(super) g: Vector6<f64>,
}

impl PlaneSums {
    /// Adds one correspondence with weight `w`; returns its squared residual r².
    #[inline]
    pub(super) fn add(&mut self, p: &[f32; 3], q: &[f32; 3], n: &[f32; 3], w: f64) -> f64 {
        let v = |a: &[f32; 3]| Vector3::new(f64::from(a[0]), f64::from(a[1]), f64::from(a[2]));
        let (p, n) = (v(p), v(n));
        let r = n.dot(&(p - v(q)));
        let c = p.cross(&n);
        let j = Vector6::new(n.x, n.y, n.z, c.x, c.y, c.z);
        self.h.ger(w, &j, &j, 1.0);
        self.g.axpy(w * r, &j, 1.0);
        r * r
    }
}
