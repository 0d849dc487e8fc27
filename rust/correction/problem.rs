//! Phi_S as a function of u for one base trajectory and correction index:
//! evaluation, Hessians, joint bounds, and the solve that tries the equality
//! path first and the bounded one when it must.

use super::*;
use crate::deformation::{Deformation, Shape};
use crate::error::{check_finite, Error, Result};
use crate::features::{EePose, FeatureSet, Workspace};
use crate::trajectory::Trajectory;
use nalgebra::{DMatrix, DVector};

/// Phi_S as a function of u for one base trajectory and correction index.
pub struct CorrectionProblem<'a> {
    pub(super) fs: &'a FeatureSet,
    base: &'a Trajectory,
    shape: Shape,
    pub(super) subset: Vec<usize>,
    /// Phi_S of the waypoints (and segments) that u does not move.
    fixed: Vec<f64>,
    ws: Workspace,
    q: Vec<f64>,
    qb: Vec<f64>,
    grad: Vec<f64>,
    grad_b: Vec<f64>,
    /// One waypoint's Hessian block, reused.
    ht: DMatrix<f64>,
    /// The end-effector pose at each moved waypoint in the last evaluation,
    /// and the u it was made at (empty before the first): the solver asks
    /// for the Hessian at the point it has just evaluated and accepted, and
    /// this spares that request a second kinematics pass.
    poses: Vec<EePose>,
    posed_at: Vec<f64>,
}

impl<'a> CorrectionProblem<'a> {
    pub fn new(
        fs: &'a FeatureSet,
        base: &'a Trajectory,
        deformation: &Deformation,
        index: usize,
        subset: &[usize],
    ) -> Result<Self> {
        fs.check_trajectory(base)?;
        deformation.check_trajectory(base)?;
        if subset.is_empty() {
            return Err(Error::Value {
                arg: "features",
                problem: "at least one feature is needed".into(),
            });
        }
        if let Some(&bad) = subset.iter().find(|&&i| i >= fs.len()) {
            return Err(Error::Value {
                arg: "features",
                problem: format!("feature index {bad} out of range for {} features", fs.len()),
            });
        }
        let shape = deformation.shape(index)?;
        let dof = fs.robot().dof();
        let m = subset.len();
        let mut p = Self {
            fs,
            base,
            shape,
            subset: subset.to_vec(),
            fixed: vec![0.0; m],
            ws: fs.new_workspace(),
            q: vec![0.0; dof],
            qb: vec![0.0; dof],
            grad: vec![0.0; m * dof],
            grad_b: vec![0.0; m * dof],
            ht: DMatrix::zeros(dof, dof),
            poses: Vec::new(),
            posed_at: Vec::new(),
        };
        p.poses = vec![p.ws.ee_pose(); p.shape.range().len()];
        let moved = p.shape.range();
        let mut fixed = vec![0.0; m];
        for (t, q) in base.waypoints().enumerate() {
            if !moved.contains(&t) {
                fs.add_waypoint(q, &p.subset, &mut p.ws, &mut fixed, None);
            }
        }
        if fs.has_segment(&p.subset) {
            for t in 0..base.n_waypoints() - 1 {
                if !moved.contains(&t) && !moved.contains(&(t + 1)) {
                    fs.add_segment(
                        base.waypoint(t),
                        base.waypoint(t + 1),
                        &p.subset,
                        &mut fixed,
                        None,
                    );
                }
            }
        }
        p.fixed = fixed;
        Ok(p)
    }

    pub fn n_constraints(&self) -> usize {
        self.subset.len()
    }

    pub fn dof(&self) -> usize {
        self.q.len()
    }

    /// Deformation weight of waypoint t (0 outside the moved range).
    fn weight(&self, t: usize) -> f64 {
        if self.shape.range().contains(&t) {
            self.shape.weights[t - self.shape.first]
        } else {
            0.0
        }
    }

    fn deformed(base: &Trajectory, t: usize, w: f64, u: &[f64], out: &mut [f64]) {
        for ((o, b), du) in out.iter_mut().zip(base.waypoint(t)).zip(u) {
            *o = b + w * du;
        }
    }

    /// Phi_S(xi_base + deform(u)) into `phi` and d Phi_S / d u into `jac`.
    pub fn evaluate(&mut self, u: &[f64], phi: &mut [f64], jac: &mut DMatrix<f64>) {
        self.evaluate_with(u, phi, jac, None)
    }

    /// `evaluate`, and with `hess = (weights, h)` also overwrite `h` with
    /// 2I + sum_k weights_k Hess_u Phi_k (analytic features only), reusing
    /// the forward kinematics of the same pass.
    fn evaluate_with(
        &mut self,
        u: &[f64],
        phi: &mut [f64],
        jac: &mut DMatrix<f64>,
        mut hess: Option<(&[f64], &mut DMatrix<f64>)>,
    ) {
        let dof = self.dof();
        phi.copy_from_slice(&self.fixed);
        jac.fill(0.0);
        if let Some((_, h)) = hess.as_mut() {
            h.fill(0.0);
            for j in 0..dof {
                h[(j, j)] = 2.0;
            }
        }
        for t in self.shape.range() {
            let w = self.weight(t);
            Self::deformed(self.base, t, w, u, &mut self.q);
            self.grad.fill(0.0);
            self.fs
                .add_waypoint(&self.q, &self.subset, &mut self.ws, phi, Some(&mut self.grad));
            let pose = &mut self.poses[t - self.shape.first];
            self.ws.ee_pose_into(pose);
            for k in 0..self.subset.len() {
                for j in 0..dof {
                    jac[(k, j)] += w * self.grad[k * dof + j];
                }
            }
            if let Some((weights, h)) = hess.as_mut() {
                self.ht.fill(0.0);
                self.fs
                    .add_hessian_at_pose(&self.subset, weights, pose, &mut self.ht);
                let s = w * w;
                h.zip_apply(&self.ht, |a, b| *a += s * b);
            }
        }
        self.posed_at.clear();
        self.posed_at.extend_from_slice(u);
        if self.fs.has_segment(&self.subset) {
            let r = self.shape.range();
            let first = r.start.saturating_sub(1);
            let last = r.end.min(self.base.n_waypoints() - 1);
            for t in first..last {
                let (wa, wb) = (self.weight(t), self.weight(t + 1));
                Self::deformed(self.base, t, wa, u, &mut self.q);
                Self::deformed(self.base, t + 1, wb, u, &mut self.qb);
                self.grad.fill(0.0);
                self.grad_b.fill(0.0);
                self.fs.add_segment(
                    &self.q,
                    &self.qb,
                    &self.subset,
                    phi,
                    Some((&mut self.grad, &mut self.grad_b)),
                );
                for k in 0..self.subset.len() {
                    for j in 0..dof {
                        jac[(k, j)] += wa * self.grad[k * dof + j] + wb * self.grad_b[k * dof + j];
                    }
                }
                if let Some((weights, h)) = hess.as_mut() {
                    self.ht.fill(0.0);
                    self.fs
                        .add_segment_hessian(&self.q, &self.qb, &self.subset, weights, &mut self.ht);
                    let s = (wb - wa) * (wb - wa);
                    h.zip_apply(&self.ht, |a, b| *a += s * b);
                }
            }
        }
    }

    /// 2I + sum_k weights_k Hess_u Phi_k at u from the poses kept by the
    /// last evaluation, when that was at u (the same numbers as evaluating
    /// again with `hess`). False, with `h` untouched, when it was elsewhere
    /// or a segment feature is in the subset (its Hessian needs both ends).
    pub(super) fn hessian_from_poses(&mut self, u: &[f64], weights: &[f64], h: &mut DMatrix<f64>) -> bool {
        if self.posed_at.as_slice() != u || self.fs.has_segment(&self.subset) {
            return false;
        }
        h.fill(0.0);
        for j in 0..self.dof() {
            h[(j, j)] = 2.0;
        }
        for t in self.shape.range() {
            let w = self.weight(t);
            self.ht.fill(0.0);
            let pose = &self.poses[t - self.shape.first];
            self.fs
                .add_hessian_at_pose(&self.subset, weights, pose, &mut self.ht);
            let s = w * w;
            h.zip_apply(&self.ht, |a, b| *a += s * b);
        }
        true
    }

    /// Evaluate a trial point in one forward-kinematics pass: Phi, the
    /// Jacobian, g = Phi - target and, with `hessian` = (weights, out), the
    /// Lagrangian Hessian for those multipliers. Returns whether g and the
    /// Jacobian are finite.
    pub(super) fn evaluate_trial(
        &mut self,
        u: &DVector<f64>,
        target: &[f64],
        hessian: Option<(&[f64], &mut DMatrix<f64>)>,
        phi: &mut [f64],
        jac: &mut DMatrix<f64>,
        g: &mut DVector<f64>,
    ) -> bool {
        self.evaluate_with(u.as_slice(), phi, jac, hessian);
        for (gk, (p, t)) in g.iter_mut().zip(phi.iter().zip(target)) {
            *gk = p - t;
        }
        g.iter().all(|v| v.is_finite()) && jac.iter().all(|v| v.is_finite())
    }

    /// 2I + sum_k lambda_k Hess g_k, the Hessian of the Lagrangian, by
    /// forward differences of the constraint Jacobian, for features without an
    /// analytic Hessian (learned ones; the others get theirs in
    /// `evaluate_with`) (n cheap evaluations: only the moved waypoints are
    /// recomputed), then shifted until positive definite so that every SQP
    /// step is a descent direction.
    pub(super) fn lagrangian_hessian(
        &mut self,
        u: &DVector<f64>,
        jac: &DMatrix<f64>,
        active: &[usize],
        lambda: &DVector<f64>,
    ) -> DMatrix<f64> {
        let h = self.lagrangian_hessian_raw(u, jac, active, lambda);
        self.convexified(h, jac, active)
    }

    /// The difference-quotient Lagrangian Hessian above, symmetrised but not
    /// convexified.
    pub(super) fn lagrangian_hessian_raw(
        &mut self,
        u: &DVector<f64>,
        jac: &DMatrix<f64>,
        active: &[usize],
        lambda: &DVector<f64>,
    ) -> DMatrix<f64> {
        let n = u.len();
        let m = self.n_constraints();
        let mut h = DMatrix::identity(n, n).scale(2.0);
        let mut phi = vec![0.0; m];
        let mut jp = DMatrix::zeros(m, n);
        let mut up = u.clone();
        for j in 0..n {
            let step = 1e-6 * (1.0 + u[j].abs());
            up[j] = u[j] + step;
            self.evaluate(up.as_slice(), &mut phi, &mut jp);
            up[j] = u[j];
            for (a, &k) in active.iter().enumerate() {
                for i in 0..n {
                    h[(i, j)] += lambda[a] * (jp[(k, i)] - jac[(k, i)]) / step;
                }
            }
        }
        (&h + h.transpose()) * 0.5
    }

    /// Make the Lagrangian Hessian model positive definite (see below).
    pub(super) fn convexified(&self, h: DMatrix<f64>, jac: &DMatrix<f64>, active: &[usize]) -> DMatrix<f64> {
        let n = h.nrows();
        let h = (&h + h.transpose()) * 0.5;
        if !h.iter().all(|v| v.is_finite()) {
            return DMatrix::identity(n, n).scale(2.0);
        }
        if h.clone().cholesky().is_some() {
            return h;
        }
        // At a constrained minimum the Hessian need only be positive on the
        // constraints' tangent space: adding sigma J^T J convexifies across
        // it without bending the steps along it. A shift is the last resort.
        let ja = jac.select_rows(active);
        let jtj = ja.transpose() * &ja;
        let scale = (jtj.trace() / n as f64).max(1e-300);
        let mut sigma = 1.0 / scale;
        for _ in 0..12 {
            let aug = &h + &jtj * sigma;
            if aug.clone().cholesky().is_some() {
                return aug;
            }
            sigma *= 10.0;
        }
        let mut shift = 1e-3;
        loop {
            let shifted = &h + DMatrix::identity(n, n).scale(shift);
            if shifted.clone().cholesky().is_some() {
                return shifted;
            }
            shift *= 10.0;
        }
    }

    /// Box bounds on u that keep every moved waypoint inside the joint limits.
    /// Joint j of waypoint t is base + w_t u_j, so each joint is bounded alone.
    fn joint_bounds(&self) -> Vec<(f64, f64)> {
        let limits = self.fs.robot().joint_limits();
        (0..self.dof())
            .map(|j| {
                let (lo, hi) = limits[j];
                let mut b = (f64::NEG_INFINITY, f64::INFINITY);
                for t in self.shape.range() {
                    let w = self.weight(t);
                    if w.abs() < 1e-300 {
                        continue;
                    }
                    let q = self.base.waypoint(t)[j];
                    let (a, c) = ((lo - q) / w, (hi - q) / w);
                    let (a, c) = if w > 0.0 { (a, c) } else { (c, a) };
                    b.0 = b.0.max(a);
                    b.1 = b.1.min(c);
                }
                b
            })
            .collect()
    }

    /// Solve for u* with the target Phi_S values, starting from u = 0.
    pub fn solve(&mut self, target: &[f64], opts: &CorrectionOptions) -> Result<Correction> {
        self.solve_from(target, opts, None)
    }

    /// Solve for u* starting from `initial` (u = 0 when None). A start at a
    /// known feasible point, such as the human's own push, keeps the SQP in
    /// the ball ||u|| <= ||initial|| (the merit only decreases from there).
    pub fn solve_from(
        &mut self,
        target: &[f64],
        opts: &CorrectionOptions,
        initial: Option<&[f64]>,
    ) -> Result<Correction> {
        let m = self.n_constraints();
        let n = self.dof();
        if let Some(u0) = initial {
            crate::error::check_len("initial", u0, n)?;
            crate::limits::check_magnitude("initial", u0)?;
        }
        if target.len() != m {
            return Err(Error::Shape {
                arg: "target",
                expected: format!("{m} values (one per selected feature)"),
                got: format!("{}", target.len()),
            });
        }
        check_finite("target", target)?;
        validate_options(opts)?;
        let bounds = opts.joint_limits.then(|| self.joint_bounds());
        if let Some(b) = &bounds {
            if let Some(j) = b.iter().position(|(lo, hi)| lo > hi || *lo > 0.0 || *hi < 0.0) {
                return Err(Error::Value {
                    arg: "xi_base",
                    problem: format!("joint {j} is outside its limits on the moved waypoints"),
                });
            }
        }
        let constrained = bounds.is_some() || opts.u_norm_max.is_some();

        let u = initial.map_or_else(|| DVector::zeros(n), DVector::from_column_slice);
        let mut phi = vec![0.0; m];
        let mut jac = DMatrix::zeros(m, n);
        self.evaluate(u.as_slice(), &mut phi, &mut jac);
        if !(phi.iter().all(|v| v.is_finite()) && jac.iter().all(|v| v.is_finite())) {
            return Err(Error::Value {
                arg: "features",
                problem: "Phi_S or its gradient is not finite on xi_base".into(),
            });
        }
        let free = self.solve_free(target, opts, &u, &phi, &jac, initial.is_some());
        if !constrained {
            return Ok(free);
        }
        // A local minimum without the bounds that meets them is one with
        // them (the feasible set only shrank around it): the bounded QP path
        // is needed only when the free answer breaks a bound or failed.
        let inside = free
            .u
            .iter()
            .enumerate()
            .all(|(j, &v)| bounds.as_ref().is_none_or(|b| v >= b[j].0 && v <= b[j].1))
            && opts.u_norm_max.is_none_or(|r| free.norm() <= r);
        if free.converged() && inside {
            return Ok(free);
        }
        self.solve_bounded(target, opts, bounds.as_deref(), u, phi, jac)
    }
}
