//! Analytic Hessians of the features with respect to the joint
//! configuration (all kinds but learned ones, for revolute arms), used by the
//! planner's model and by u*'s SQP.

use super::*;
use crate::kinematics::JointKind;
use nalgebra::{DMatrix, Matrix3, Matrix6xX, Vector3};

impl FeatureSet {
    /// True when every feature of `subset` has an analytic Hessian here
    /// (all but learned ones) and the arm is all revolute joints.
    pub fn has_hessian(&self, subset: &[usize]) -> bool {
        self.robot.joint_kinds().iter().all(|k| *k == JointKind::Revolute)
            && subset.iter().all(|&i| self.features[i].mlp().is_none())
    }

    /// Add `sum_k weights[k] * Hess_q phi_k(q)` over the per-waypoint features of
    /// `subset` to `hess` (dof x dof). Uses the second derivatives of forward
    /// kinematics from the geometric Jacobian: for revolute joints i <= j,
    /// d J_i / d q_j = w_i x J_j (linear part) and d a / d q_i d q_j =
    /// w_i x (w_j x a) for a vector a fixed in the end effector. Call only
    /// when `has_hessian(subset)`.
    pub fn add_waypoint_hessian(
        &self,
        q: &[f64],
        subset: &[usize],
        weights: &[f64],
        ws: &mut Workspace,
        hess: &mut DMatrix<f64>,
    ) {
        if subset.iter().all(|&i| self.features[i].is_segment()) {
            return;
        }
        self.robot.forward(q, &mut ws.frames);
        ws.frames.jacobian_into(&self.robot, &mut ws.jac);
        self.add_hessian_at_pose(subset, weights, &ws.ee_pose(), hess);
    }

    /// `add_waypoint_hessian` from a pose kept by [`Workspace::ee_pose_into`]
    /// when a waypoint was evaluated, so a solver that needs the gradient and
    /// the Hessian pays for forward kinematics once.
    ///
    /// Every analytic per-waypoint feature is a function of the end-effector
    /// position (gradient gp, Hessian A in p) or of its rotation (upright),
    /// and the Hessian in q is linear in those, so the features' weighted
    /// terms are summed first and pulled back to the joints in one pass.
    pub fn add_hessian_at_pose(
        &self,
        subset: &[usize],
        weights: &[f64],
        pose: &EePose,
        hess: &mut DMatrix<f64>,
    ) {
        let mut terms = PoseTerms::default();
        for (k, &f) in subset.iter().enumerate() {
            if weights[k] != 0.0 && !self.features[f].is_segment() {
                let kind = &self.features[f].kind;
                self.pose_terms(
                    kind,
                    &self.object_of[f],
                    &pose.position,
                    &pose.rotation,
                    weights[k],
                    &mut terms,
                );
            }
        }
        if terms.any {
            terms.pull_back(&pose.jacobian, hess);
        }
    }

    /// Add lam times one analytic feature's derivatives in the pose to `terms`.
    fn pose_terms(
        &self,
        kind: &FeatureKind,
        objs: &[usize],
        p: &Vector3<f64>,
        rot: &Matrix3<f64>,
        lam: f64,
        terms: &mut PoseTerms,
    ) {
        match kind {
            FeatureKind::Proximity { sigma, planar, .. } => {
                let mut d = p - self.objects[objs[0]];
                let mut projector = Matrix3::identity();
                if *planar {
                    d.z = 0.0;
                    projector[(2, 2)] = 0.0;
                }
                terms.add_position(
                    lam,
                    gaussian_gradient(&d, *sigma),
                    gaussian_hessian(&d, &projector, *sigma),
                );
            }
            FeatureKind::Between { sigma, .. } => {
                let (d, projector) = to_segment(p, &self.objects[objs[0]], &self.objects[objs[1]]);
                terms.add_position(
                    lam,
                    gaussian_gradient(&d, *sigma),
                    gaussian_hessian(&d, &projector, *sigma),
                );
            }
            FeatureKind::Height { table_z, range } => {
                let v = 1.0 / (1.0 + (-4.0 * ((p.z - table_z) / range - 0.5)).exp());
                let d1 = 4.0 * v * (1.0 - v) / range;
                let d2 = d1 * 4.0 * (1.0 - 2.0 * v) / range;
                let mut a = Matrix3::zeros();
                a[(2, 2)] = d2;
                terms.add_position(lam, Vector3::new(0.0, 0.0, d1), a);
            }
            FeatureKind::Upright { axis } => {
                terms.upright += (rot * axis.normalize()) * lam;
                terms.any = true;
            }
            FeatureKind::Shifted { inner, delta } => {
                self.pose_terms(&inner.kind, objs, &(p + delta), rot, lam, terms)
            }
            FeatureKind::Efficiency { .. } => {}
            FeatureKind::Learned(_) => unreachable!("has_hessian excludes learned features"),
        }
    }

    /// Add `sum_k weights[k] * Hess phi_k` over the pair (qa, qb) of the segment
    /// features, as the dof x dof block Hess_Delta (Delta = qb - qa): the full
    /// Hessian is [H, -H; -H, H].
    pub fn add_segment_hessian(
        &self,
        qa: &[f64],
        qb: &[f64],
        subset: &[usize],
        weights: &[f64],
        block: &mut DMatrix<f64>,
    ) {
        let dof = self.robot.dof();
        for (k, &f) in subset.iter().enumerate() {
            if let FeatureKind::Efficiency { scale } = self.features[f].kind {
                let sq: f64 = qa.iter().zip(qb).map(|(a, b)| (b - a) * (b - a)).sum();
                let e = (-sq / scale).exp();
                for i in 0..dof {
                    for j in 0..dof {
                        let (di, dj) = (qb[i] - qa[i], qb[j] - qa[j]);
                        let eye = if i == j { 1.0 } else { 0.0 };
                        block[(i, j)] += weights[k] * (2.0 * e / scale) * (eye - 2.0 * di * dj / scale);
                    }
                }
            }
        }
    }
}

/// The weighted sum of the features' derivatives in the end-effector pose at
/// one waypoint: sum lam gp and sum lam A for functions of the position, sum
/// lam a for upright ones ((1 - a . z) / 2 with a the cup axis in the world).
#[derive(Default)]
struct PoseTerms {
    gp: Vector3<f64>,
    a: Matrix3<f64>,
    upright: Vector3<f64>,
    any: bool,
}

impl PoseTerms {
    fn add_position(&mut self, lam: f64, gp: Vector3<f64>, a: Matrix3<f64>) {
        self.gp += gp * lam;
        self.a += a * lam;
        self.any = true;
    }

    /// Add the Hessian in q to `hess`. For revolute joints i <= j, with v_j
    /// and w_j the linear and angular columns of the geometric Jacobian,
    /// d^2 p / dq_i dq_j = w_i x v_j and d^2 a / dq_i dq_j = w_i x (w_j x a), so
    /// H_ij = (A v_i) . v_j + gp . (w_i x v_j) - (w_i x (w_j x a)).z / 2, and
    /// gp . (w_i x v_j) = w_i . (v_j x gp): the j-only factors are formed once.
    /// Each pair is written to (i, j) and (j, i) from one value, so the sum is
    /// exactly symmetric and the solvers need not symmetrise it.
    fn pull_back(&self, jac: &Matrix6xX<f64>, hess: &mut DMatrix<f64>) {
        const STACK: usize = 16;
        let dof = jac.ncols();
        let mut stack = [Vector3::zeros(); 4 * STACK];
        let mut heap = Vec::new();
        let cols: &mut [Vector3<f64>] = if dof <= STACK {
            &mut stack[..4 * dof]
        } else {
            heap.resize(4 * dof, Vector3::zeros());
            &mut heap
        };
        let (v, rest) = cols.split_at_mut(dof);
        let (w, rest) = rest.split_at_mut(dof);
        let (av, vxg) = rest.split_at_mut(dof);
        for j in 0..dof {
            v[j] = linear(jac, j);
            w[j] = angular(jac, j);
            av[j] = self.a * v[j];
            // v_j x gp, and w_j x a folded in: (w_i x e).z = w_i . (e x z).
            let e = w[j].cross(&self.upright);
            vxg[j] = v[j].cross(&self.gp) - 0.5 * Vector3::new(e.y, -e.x, 0.0);
        }
        for i in 0..dof {
            for j in i..dof {
                let h = av[i].dot(&v[j]) + w[i].dot(&vxg[j]);
                hess[(i, j)] += h;
                if i != j {
                    hess[(j, i)] += h;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::tests::*;
    use crate::test_support::panda;

    #[test]
    fn analytic_hessians_match_finite_differences_of_the_gradient() {
        let robot = panda();
        let fs = all_kinds(&robot);
        let subset: Vec<usize> = (0..fs.len())
            .filter(|&i| fs.has_hessian(&[i]) && !fs.features()[i].is_segment())
            .collect();
        assert_eq!(subset, vec![0, 1, 2, 3, 6, 7]);
        assert!(!fs.has_hessian(&[5]) && !fs.has_hessian(&[8]));
        let m = subset.len();
        let dof = robot.dof();
        let mut ws = fs.new_workspace();
        let mut seed = 5;
        for _ in 0..20 {
            let q = random_q(&robot, &mut seed);
            // Each feature alone, then all at once with mixed signs (their
            // terms are summed before the pull-back).
            for k in 0..=m {
                let mut weights = vec![0.0; m];
                if k < m {
                    weights[k] = 1.0;
                } else {
                    weights = (0..m).map(|i| if i % 2 == 0 { 0.7 } else { -1.3 }).collect();
                }
                let mut h = DMatrix::zeros(dof, dof);
                fs.add_waypoint_hessian(&q, &subset, &weights, &mut ws, &mut h);
                let eps = 1e-6;
                for j in 0..dof {
                    let (mut qp, mut qm) = (q.clone(), q.clone());
                    qp[j] += eps;
                    qm[j] -= eps;
                    let (mut gp, mut gm) = (vec![0.0; m * dof], vec![0.0; m * dof]);
                    let mut phi = vec![0.0; m];
                    fs.add_waypoint(&qp, &subset, &mut ws, &mut phi, Some(&mut gp));
                    fs.add_waypoint(&qm, &subset, &mut ws, &mut phi, Some(&mut gm));
                    for i in 0..dof {
                        assert_eq!(h[(i, j)], h[(j, i)], "not exactly symmetric");
                        let fd: f64 = (0..m)
                            .map(|f| weights[f] * (gp[f * dof + i] - gm[f * dof + i]) / (2.0 * eps))
                            .sum();
                        assert!(
                            (fd - h[(i, j)]).abs() < 1e-5 * (1.0 + fd.abs()),
                            "weights {weights:?} H[{i},{j}] analytic {} fd {fd}",
                            h[(i, j)]
                        );
                    }
                }
            }
        }
        // Efficiency: the segment block against differences of its gradient.
        let (qa, qb) = (random_q(&robot, &mut seed), random_q(&robot, &mut seed));
        let mut block = DMatrix::zeros(dof, dof);
        fs.add_segment_hessian(&qa, &qb, &[4], &[1.0], &mut block);
        for j in 0..dof {
            let (mut bp, mut bm) = (qb.clone(), qb.clone());
            bp[j] += 1e-6;
            bm[j] -= 1e-6;
            let (mut ga, mut gbp, mut gbm) = (vec![0.0; dof], vec![0.0; dof], vec![0.0; dof]);
            let mut phi = [0.0];
            fs.add_segment(&qa, &bp, &[4], &mut phi, Some((&mut ga, &mut gbp)));
            fs.add_segment(&qa, &bm, &[4], &mut phi, Some((&mut ga, &mut gbm)));
            for i in 0..dof {
                assert_eq!(block[(i, j)], block[(j, i)], "not exactly symmetric");
                let fd = (gbp[i] - gbm[i]) / 2e-6;
                assert!((fd - block[(i, j)]).abs() < 1e-6 * (1.0 + fd.abs()));
            }
        }
    }
}
