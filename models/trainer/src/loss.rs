//! L_eva = L_r + L_t + L_cloud (docs/method.md §6) on a batch, differentiable in the network's output.

use candle_core::{Device, Result, Tensor, D};
use dstcalib::dataset::PairRecord;
use nalgebra::{Matrix3, Vector3};

/// What the loss needs of a batch, on the device: R_gt = R_cam R_lidar^T (B, 3, 3), t_cam and
/// t_lidar (B, 3), and the L_cloud points under T_lidar and T_cam (B, M, 3).
pub struct Targets {
    pub r_gt: Tensor,
    pub t_cam: Tensor,
    pub t_lidar: Tensor,
    pub p_lidar: Tensor,
    pub p_cam: Tensor,
}

impl Targets {
    /// `points` L_cloud points per pair (a record's points repeat when it has fewer; a record
    /// without points contributes a zero L_cloud).
    pub fn of(records: &[&PairRecord], points: usize, dev: &Device) -> Result<Self> {
        let b = records.len();
        let (mut r_gt, mut tc, mut tl) =
            (Vec::with_capacity(9 * b), Vec::with_capacity(3 * b), Vec::with_capacity(3 * b));
        let (mut pl, mut pc) = (Vec::with_capacity(3 * b * points), Vec::with_capacity(3 * b * points));
        for r in records {
            let rg: Matrix3<f64> = r.t_cam.rotation_matrix() * r.t_lidar.rotation_matrix().transpose();
            for i in 0..3 {
                for j in 0..3 {
                    r_gt.push(rg[(i, j)] as f32);
                }
            }
            let (a, c) = (r.t_cam.translation(), r.t_lidar.translation());
            tc.extend([a.x as f32, a.y as f32, a.z as f32]);
            tl.extend([c.x as f32, c.y as f32, c.z as f32]);
            for k in 0..points {
                if r.points.is_empty() {
                    pl.extend([0.0; 3]);
                    pc.extend([0.0; 3]);
                    continue;
                }
                let p = r.points[k % r.points.len()];
                let p = Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
                let l = r.t_lidar.transform_point(&p);
                let c = r.t_cam.transform_point(&p);
                pl.extend([l.x as f32, l.y as f32, l.z as f32]);
                pc.extend([c.x as f32, c.y as f32, c.z as f32]);
            }
        }
        Ok(Self {
            r_gt: Tensor::from_vec(r_gt, (b, 3, 3), dev)?,
            t_cam: Tensor::from_vec(tc, (b, 3), dev)?,
            t_lidar: Tensor::from_vec(tl, (b, 3), dev)?,
            p_lidar: Tensor::from_vec(pl, (b, points, 3), dev)?,
            p_cam: Tensor::from_vec(pc, (b, points, 3), dev)?,
        })
    }
}

/// Rotation matrices (B, 3, 3) of rotation vectors (B, 3): R = I + a S + b S², S = [r]x,
/// a = sin θ / θ, b = (1 - cos θ) / θ², θ = |r| (kept above 1e-4 so the gradient is finite at 0).
pub fn rodrigues(r: &Tensor) -> Result<Tensor> {
    let b = r.dim(0)?;
    let theta = (r.sqr()?.sum_keepdim(1)? + 1e-8)?.sqrt()?; // (B, 1)
    let a = (theta.sin()? / &theta)?.reshape((b, 1, 1))?;
    let c = ((1.0 - theta.cos()?)? / theta.sqr()?)?.reshape((b, 1, 1))?;
    let x = r.narrow(1, 0, 1)?;
    let y = r.narrow(1, 1, 1)?;
    let z = r.narrow(1, 2, 1)?;
    let zero = x.zeros_like()?;
    let s = Tensor::cat(&[&zero, &z.neg()?, &y, &z, &zero, &x.neg()?, &y.neg()?, &x, &zero], 1)?.reshape((b, 3, 3))?;
    let eye = Tensor::eye(3, r.dtype(), r.device())?.unsqueeze(0)?.broadcast_as((b, 3, 3))?;
    let s2 = s.matmul(&s)?;
    eye.add(&s.broadcast_mul(&a)?)?.add(&s2.broadcast_mul(&c)?)
}

/// The three terms, each the batch mean.
pub struct LossTerms {
    pub total: Tensor,
    pub rotation: f32,
    pub translation: f32,
    pub cloud: f32,
}

/// L_r = |R_cam (ΔR R_lidar)^T - I|_{1,1}, L_t = |t_cam - (ΔR t_lidar + Δt)|,
/// L_cloud = mean_p |ΔR T_lidar p + Δt - T_cam p|, for the predicted ΔT = (r, t); the total is
/// L_r + `translation_weight` L_t + L_cloud (docs/method.md §6 has weight 1).
pub fn loss(r: &Tensor, t: &Tensor, y: &Targets, translation_weight: f64) -> Result<LossTerms> {
    let b = r.dim(0)?;
    let dr = rodrigues(r)?;
    let drt = dr.transpose(1, 2)?;
    let eye = Tensor::eye(3, r.dtype(), r.device())?.unsqueeze(0)?.broadcast_as((b, 3, 3))?;
    let l_r = y.r_gt.matmul(&drt)?.sub(&eye)?.abs()?.sum(D::Minus1)?.sum(D::Minus1)?.mean_all()?;
    let moved = y.t_lidar.unsqueeze(1)?.matmul(&drt)?.squeeze(1)?.add(t)?; // ΔR t_lidar + Δt
    let norm = |v: &Tensor| -> Result<Tensor> { (v.sqr()?.sum(D::Minus1)? + 1e-10)?.sqrt() };
    let l_t = norm(&y.t_cam.sub(&moved)?)?.mean_all()?;
    let pred = y.p_lidar.matmul(&drt)?.broadcast_add(&t.unsqueeze(1)?)?;
    let l_c = norm(&pred.sub(&y.p_cam)?)?.mean_all()?;
    let total = l_r.add(&(&l_t * translation_weight)?)?.add(&l_c)?;
    Ok(LossTerms { rotation: l_r.to_scalar()?, translation: l_t.to_scalar()?, cloud: l_c.to_scalar()?, total })
}

#[cfg(test)]
mod tests {
    use super::*;
    use dstcalib::geometry::Se3;

    /// The batched Rodrigues formula equals nalgebra's rotation of the same vector (catches a
    /// transposed skew matrix), also at zero.
    #[test]
    fn rodrigues_matches_nalgebra() {
        let vs = [[0.0, 0.0, 0.0], [0.1, -0.2, 0.05], [1.0, 0.5, -0.3], [1e-6, 0.0, 0.0]];
        let flat: Vec<f32> = vs.iter().flatten().map(|v| *v as f32).collect();
        let r = Tensor::from_vec(flat, (4, 3), &Device::Cpu).unwrap();
        let m: Vec<Vec<Vec<f32>>> = rodrigues(&r).unwrap().to_vec3().unwrap();
        for (k, v) in vs.iter().enumerate() {
            let want = Se3::from_rotation_vector(Vector3::new(v[0], v[1], v[2]), Vector3::zeros()).rotation_matrix();
            for i in 0..3 {
                for j in 0..3 {
                    assert!((f64::from(m[k][i][j]) - want[(i, j)]).abs() < 1e-6, "{k} {i} {j}");
                }
            }
        }
    }

    /// The loss is ~0 at the true correction and positive away from it (catches ΔT inverted:
    /// T_lidar T_cam^-1 instead of T_cam T_lidar^-1).
    #[test]
    fn loss_vanishes_at_the_target() {
        let rec = PairRecord {
            frame: 0,
            pair: 0,
            t_cam: Se3::from_rotation_vector(Vector3::new(0.03, -0.02, 0.01), Vector3::new(0.2, -0.1, 0.3)),
            t_lidar: Se3::from_rotation_vector(Vector3::new(-0.05, 0.04, 0.02), Vector3::new(-0.3, 0.2, 0.1)),
            pixels: vec![],
            ldp_m: vec![],
            cdp_m: vec![],
            points: vec![[1.0, 2.0, 10.0], [-3.0, 0.5, 20.0]],
        };
        let y = Targets::of(&[&rec], 4, &Device::Cpu).unwrap();
        let xi = rec.target();
        let r = Tensor::from_vec(xi[..3].to_vec(), (1, 3), &Device::Cpu).unwrap();
        let t = Tensor::from_vec(xi[3..].to_vec(), (1, 3), &Device::Cpu).unwrap();
        let at = loss(&r, &t, &y, 1.0).unwrap();
        assert!(at.total.to_scalar::<f32>().unwrap() < 1e-4, "{}", at.total);
        let inv = dstcalib::dataset::se3_to_xi(&(rec.t_lidar * rec.t_cam.inverse()));
        let r = Tensor::from_vec(inv[..3].to_vec(), (1, 3), &Device::Cpu).unwrap();
        let t = Tensor::from_vec(inv[3..].to_vec(), (1, 3), &Device::Cpu).unwrap();
        assert!(loss(&r, &t, &y, 1.0).unwrap().total.to_scalar::<f32>().unwrap() > 0.1);
        // --translation-weight scales L_t alone (bug caught: the weight applied to the total,
        // or to L_cloud, which moves with the translation too).
        let (one, three) = (loss(&r, &t, &y, 1.0).unwrap(), loss(&r, &t, &y, 3.0).unwrap());
        let (a, b) = (one.total.to_scalar::<f32>().unwrap(), three.total.to_scalar::<f32>().unwrap());
        assert!(one.translation > 0.01 && (one.translation - three.translation).abs() < 1e-6);
        assert!((b - a - 2.0 * one.translation).abs() < 1e-4, "{a} {b} {}", one.translation);
    }
}
