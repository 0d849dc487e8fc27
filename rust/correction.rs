//! The optimal correction of the paper's eq. (5) and (13):
//!
//!   u* = argmin ||u||^2  s.t.  Phi_S(xi_base + deform(u, index)) = target
//!
//! for any subset S of features. With equalities only, a feasible-path
//! trust-region method: a restoration phase (Newton or Gauss-Newton steps on
//! ||g||^2 in the row space of J) until the targets are met, then steps along
//! the null space of J on the Lagrangian's quadratic model, each projected
//! back onto the constraints and accepted only if ||u|| shrank. From a
//! feasible start (the human's own push) the answer is thus never longer than
//! the start. A stationary least-squares fit that misses the targets is
//! `Infeasible`. With a bound on ||u|| or the joint limits of the deformed
//! trajectory, the free solve is tried first (a free local minimum inside the
//! bounds is a bounded one); otherwise each step is a small QP solved by
//! Clarabel, globalised by a backtracking line search on the l1 merit
//! ||u||^2 + rho ||g||_1.
//!
//! Only the waypoints the deformation moves change with u, so the features of
//! every other waypoint are summed once, up front.

use crate::deformation::{Deformation, Shape};
use crate::error::{check_finite, Error, Num, Result};
use crate::features::{FeatureSet, Workspace};
use crate::interrupt;
use crate::limits::{at_most, MAX_ITERATIONS, MAX_MAGNITUDE};
use crate::trajectory::Trajectory;
use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettingsBuilder, DefaultSolver, IPSolver, NonnegativeConeT, SecondOrderConeT, SolverStatus,
    SupportedConeT, ZeroConeT,
};
use nalgebra::{DMatrix, DVector};

/// How a solve ended. Only `Converged` is an answer; every other status comes
/// with the best `u` found so that a caller can inspect it, never use it blindly.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Status {
    /// Constraints met to `tolerance` and the step has vanished (KKT point).
    Converged,
    /// No u meets the target (within bounds); `u` is the best least-squares fit.
    Infeasible,
    /// The iteration limit was hit before convergence.
    MaxIterations,
    /// A feature's gradient vanishes along the moved waypoints while its target
    /// is not met: no correction at this index can change it.
    Degenerate,
}

impl Status {
    pub fn as_str(&self) -> &'static str {
        match self {
            Status::Converged => "converged",
            Status::Infeasible => "infeasible",
            Status::MaxIterations => "max_iterations",
            Status::Degenerate => "degenerate",
        }
    }
}

#[derive(Debug, Clone)]
pub struct CorrectionOptions {
    pub max_iterations: usize,
    /// Largest allowed |Phi_S_i - target_i| at a solution.
    pub tolerance: f64,
    /// A feature whose gradient norm (w.r.t. u) is below this counts as flat.
    pub gradient_tolerance: f64,
    /// Optional bound ||u|| <= u_norm_max (solved with Clarabel).
    pub u_norm_max: Option<f64>,
    /// Keep the deformed trajectory inside the robot's joint limits (Clarabel).
    pub joint_limits: bool,
}

impl Default for CorrectionOptions {
    fn default() -> Self {
        Self {
            max_iterations: 50,
            tolerance: 1e-10,
            gradient_tolerance: 1e-12,
            u_norm_max: None,
            joint_limits: false,
        }
    }
}

#[derive(Debug, Clone)]
pub struct Correction {
    pub u: Vec<f64>,
    pub status: Status,
    pub iterations: usize,
    /// max_i |Phi_S_i(xi_base + deform(u)) - target_i| at the returned u.
    pub residual: f64,
}

impl Correction {
    pub fn converged(&self) -> bool {
        self.status == Status::Converged
    }
    pub fn norm(&self) -> f64 {
        self.u.iter().map(|v| v * v).sum::<f64>().sqrt()
    }
}

/// Phi_S as a function of u for one base trajectory and correction index.
pub struct CorrectionProblem<'a> {
    fs: &'a FeatureSet,
    base: &'a Trajectory,
    shape: Shape,
    subset: Vec<usize>,
    /// Phi_S of the waypoints (and segments) that u does not move.
    fixed: Vec<f64>,
    ws: Workspace,
    q: Vec<f64>,
    qb: Vec<f64>,
    grad: Vec<f64>,
    grad_b: Vec<f64>,
    /// One waypoint's Hessian block, reused.
    ht: DMatrix<f64>,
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
        };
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
            for k in 0..self.subset.len() {
                for j in 0..dof {
                    jac[(k, j)] += w * self.grad[k * dof + j];
                }
            }
            if let Some((weights, h)) = hess.as_mut() {
                self.ht.fill(0.0);
                self.fs
                    .add_hessian_at_workspace(&self.subset, weights, &self.ws, &mut self.ht);
                **h += &self.ht * (w * w);
            }
        }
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
                    **h += &self.ht * ((wb - wa) * (wb - wa));
                }
            }
        }
    }

    /// 2I + sum_k lambda_k Hess g_k, the Hessian of the Lagrangian, by
    /// forward differences of the constraint Jacobian, for features without an
    /// analytic Hessian (learned ones; the others get theirs in `evaluate_with`) (n cheap evaluations:
    /// only the moved waypoints are recomputed), then shifted until positive
    /// definite so that every SQP step is a descent direction.
    /// Evaluate a trial point in one forward-kinematics pass: Phi, the
    /// Jacobian, g = Phi - target and, with `hessian` = (weights, out), the
    /// Lagrangian Hessian for those multipliers. Returns whether g and the
    /// Jacobian are finite.
    fn evaluate_trial(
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

    fn lagrangian_hessian(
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
    fn lagrangian_hessian_raw(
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
    fn convexified(&self, h: DMatrix<f64>, jac: &DMatrix<f64>, active: &[usize]) -> DMatrix<f64> {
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

        let mut u = initial.map_or_else(|| DVector::zeros(n), DVector::from_column_slice);
        let mut phi = vec![0.0; m];
        let mut jac = DMatrix::zeros(m, n);
        self.evaluate(u.as_slice(), &mut phi, &mut jac);
        if !(phi.iter().all(|v| v.is_finite()) && jac.iter().all(|v| v.is_finite())) {
            return Err(Error::Value {
                arg: "features",
                problem: "Phi_S or its gradient is not finite on xi_base".into(),
            });
        }
        let free = self.solve_equalities(target, opts, u.clone(), phi.clone(), jac.clone());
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
        let mut g = DVector::from_iterator(m, phi.iter().zip(target).map(|(p, t)| p - t));
        // Model of the Lagrangian's Hessian; 2I at the start makes the first
        // step the closed-form least-norm one.
        let mut hess = DMatrix::identity(n, n).scale(2.0);
        let mut iterations = 0;
        let mut stall = StallWatch::default();
        let mut try_u = DVector::zeros(n);
        let mut try_jac = DMatrix::zeros(m, n);
        let mut try_g = DVector::zeros(m);
        let exact = self.fs.has_hessian(&self.subset);
        let mut try_hess = DMatrix::zeros(n, n);

        let status = loop {
            let (active, met) = active_rows(&jac, &g, opts);
            if active.is_empty() {
                break met;
            }
            let ja = jac.select_rows(&active);
            let ga = g.select_rows(&active);
            // Convergence is judged on the features u can move; flat unmet
            // ones make the answer `Degenerate`, not a reason to keep going.
            let res = ga.amax();
            // Kinked (learned) features: constraints met while ||u|| stops shrinking.
            if stall.stalled(res <= opts.tolerance, u.norm_squared()) {
                break met;
            }
            let Some((d, lambda, restoring)) =
                qp_step(&ja, &ga, &u, &hess, bounds.as_deref(), opts.u_norm_max)
            else {
                break Status::Infeasible;
            };
            if !d.iter().all(|v| v.is_finite()) {
                // Targets far outside any feature's range blow the step up.
                break Status::Infeasible;
            }
            let mut d = d;
            let d_norm = d.norm();
            // A crude trust region: multipliers from a nearly flat gradient can
            // propose steps far outside where the linearisation means anything.
            let cap = 2.0 * (1.0 + u.norm());
            if d_norm > cap {
                d *= cap / d_norm;
            }
            // With bounds the step itself is the optimality measure.
            if d_norm <= 1e-10 * (1.0 + u.norm()) {
                if restoring {
                    break Status::Infeasible; // the best fit inside the bounds
                }
                if res <= opts.tolerance {
                    break met;
                }
            }
            if iterations >= opts.max_iterations || interrupt::requested() {
                break Status::MaxIterations;
            }
            // l1 merit ||u||^2 + rho ||g||_1 with rho above the current
            // multipliers. Letting rho fall again matters: a constraint whose
            // gradient starts near zero (efficiency on a straight line) gives
            // huge early multipliers that would otherwise freeze the merit.
            // When the bounds make the linearised targets unreachable the step
            // is a least-squares fit inside them, judged by ||g||^2 alone.
            let rho = 1.1 * lambda.amax() + 1e-8;
            let merit_of = |u: &DVector<f64>, ga: &DVector<f64>| {
                if restoring {
                    ga.norm_squared()
                } else {
                    u.norm_squared() + rho * ga.lp_norm(1)
                }
            };
            let merit = merit_of(&u, &ga);
            let slope = if restoring {
                -1e-12
            } else {
                2.0 * u.dot(&d) - rho * ga.lp_norm(1)
            };
            let mut alpha = 1.0;
            let mut accepted = false;
            // Multipliers per constraint (0 for flat ones): the Hessian of the
            // Lagrangian at the accepted point is built during its evaluation.
            let mut weights = vec![0.0; m];
            for (a, &k) in active.iter().enumerate() {
                weights[k] = lambda[a];
            }
            for _ in 0..41 {
                try_u.copy_from(&u);
                try_u.axpy(alpha, &d, 1.0);
                let finite = self.evaluate_trial(
                    &try_u,
                    target,
                    exact.then_some((&weights[..], &mut try_hess)),
                    &mut phi,
                    &mut try_jac,
                    &mut try_g,
                );
                let try_ga = try_g.select_rows(&active);
                // A step into NaN territory is just a bad step: shorten it.
                let try_merit = if finite {
                    merit_of(&try_u, &try_ga)
                } else {
                    f64::INFINITY
                };
                let feasible_and_shorter = finite
                    && !restoring
                    && try_ga.amax() <= opts.tolerance
                    && try_u.norm_squared() <= u.norm_squared() + 1e-14;
                if feasible_and_shorter || try_merit <= merit + 1e-4 * alpha * slope.min(0.0) {
                    accepted = true;
                    break;
                }
                alpha *= 0.5;
            }
            iterations += 1;
            if !accepted {
                // Nothing along the step improves the merit: a stationary point
                // of the fit (the target is out of reach) or of ||u||.
                break if res <= opts.tolerance && !restoring {
                    met
                } else {
                    Status::Infeasible
                };
            }
            std::mem::swap(&mut u, &mut try_u);
            std::mem::swap(&mut g, &mut try_g);
            std::mem::swap(&mut jac, &mut try_jac);
            hess = if exact {
                self.convexified(try_hess.clone(), &jac, &active)
            } else {
                self.lagrangian_hessian(&u, &jac, &active, &lambda)
            };
        };
        Ok(Correction {
            residual: g.amax(),
            u: u.iter().copied().collect(),
            status,
            iterations,
        })
    }
}

impl CorrectionProblem<'_> {
    /// Equality constraints alone, by a feasible-path trust-region method in
    /// two phases. Restoration: from an infeasible u, Levenberg-Marquardt
    /// steps on ||g||^2 (each the least-norm step of the linearised
    /// constraints inside the radius) until g = 0 to the tolerance; a
    /// stationary point of ||g||^2 with g != 0 is `Infeasible`. Optimality:
    /// from a feasible u, each step minimises the quadratic model of the
    /// Lagrangian in the null space of J inside the radius and is then
    /// projected back onto g = 0 by Gauss-Newton least-norm corrections; it
    /// is accepted only if the projected point is feasible and shorter. So
    /// from a feasible point ||u|| never grows: started at a known feasible
    /// point (the human's push) the answer is never longer than it, and the
    /// iterates cannot wander off where the linearisation means nothing,
    /// which the merit-function SQP this replaces did with nearly parallel
    /// feature gradients. Stops at a KKT point (u in the row space of J).
    fn solve_equalities(
        &mut self,
        target: &[f64],
        opts: &CorrectionOptions,
        mut u: DVector<f64>,
        mut phi: Vec<f64>,
        mut jac: DMatrix<f64>,
    ) -> Correction {
        let m = self.n_constraints();
        let n = self.dof();
        let mut g = DVector::from_iterator(m, phi.iter().zip(target).map(|(p, t)| p - t));
        let exact = self.fs.has_hessian(&self.subset);
        let mut try_u = DVector::zeros(n);
        let mut try_jac = DMatrix::zeros(m, n);
        let mut try_g = DVector::zeros(m);
        let mut try_hess = DMatrix::zeros(n, n);
        // The Lagrangian Hessian at u, once known (optimality phase).
        let mut hess = DMatrix::zeros(n, n);
        let mut have_hess = false;
        // The first radius: the length of the Cauchy step of the linearised
        // infeasibility (the minimiser of ||g + J d|| along -J^T g), at least
        // 1 + ||u||. With nearly parallel gradients it stays at the scale of
        // the well-conditioned directions, where the least-norm step can be a
        // hundred times too long.
        let mut radius = {
            let jtg = jac.transpose() * &g;
            let jjtg = &jac * &jtg;
            let cauchy = jtg.norm_squared() * jtg.norm() / jjtg.norm_squared();
            if cauchy.is_finite() {
                cauchy.max(1.0 + u.norm())
            } else {
                1.0 + u.norm()
            }
        };
        let mut feasible = false;
        // The Hessian of the scaled residuals' sum sum_k g_k H_k at u
        // (restoration, analytic features).
        let mut rhess: Option<DMatrix<f64>> = None;
        let mut iterations = 0;
        let mut stall = StallWatch::default();

        let status = loop {
            let (active, met) = active_rows(&jac, &g, opts);
            if active.is_empty() {
                break met;
            }
            let res = g.select_rows(&active).amax();
            // Each row scaled to a unit gradient: the same constraints, but a
            // feature with a weak gradient no longer looks like a direction
            // the constraints leave free (J's numerical rank is judged on
            // J J^T's eigenvalues).
            let (ja, _, row_scale) = scaled_rows(&jac, &g, &active);
            if !feasible && res <= opts.tolerance {
                // Optimality from here on; its steps are on the scale of u.
                feasible = true;
                radius = u.norm().max(1e-300);
            }
            if feasible && in_row_space(&u, &ja) {
                break met;
            }
            // Kinked (learned) features have no smooth KKT point: a feasible u
            // whose norm stops shrinking is the answer.
            if feasible && !exact && stall.stalled(true, u.norm_squared()) {
                break met;
            }
            if iterations >= opts.max_iterations || interrupt::requested() {
                break Status::MaxIterations;
            }
            if radius <= 1e-14 * (1.0 + u.norm()) {
                // No step of any length improves: a least-squares fit that
                // misses the target, or (feasible) a point where the
                // optimality measure is below what rounding lets us resolve.
                break if feasible {
                    Status::MaxIterations
                } else {
                    Status::Infeasible
                };
            }
            let Some(gram) = Gram::new(&ja) else {
                break Status::Infeasible;
            };
            iterations += 1;
            if !feasible {
                // Restoration: a trust-region step on 1/2 ||g||^2 (rows
                // scaled). Gauss-Newton's model J^T J misses the constraints'
                // curvature, which dominates along the directions where J is
                // weak (nearly parallel gradients) and makes it crawl; with
                // analytic Hessians the model is Newton's, J^T J + sum g_k H_k.
                // On the raw rows: scaling would blow up the residual of a
                // feature whose gradient fades (a proximity feature far away).
                let (ja, ga) = (jac.select_rows(&active), g.select_rows(&active));
                let Some(gram) = Gram::new(&ja) else {
                    break Status::Infeasible;
                };
                let jtg = ja.transpose() * &ga;
                let (d, pred) = match &rhess {
                    Some(s) => {
                        // In the row space of J only: along its null space
                        // g does not change to first order, and the faint
                        // curvature sum g_k H_k there would send the step to
                        // the boundary for nothing (a least-norm restoration).
                        let y = DMatrix::from_columns(
                            &gram
                                .range
                                .iter()
                                .map(|&i| gram.eig.eigenvectors.column(i))
                                .collect::<Vec<_>>(),
                        );
                        let hy = y.transpose() * (ja.transpose() * &ja + s) * &y;
                        let cy = y.transpose() * &jtg;
                        let t = tangent_minimiser(&hy, &cy, radius);
                        let pred = -(cy.dot(&t) + 0.5 * t.dot(&(&hy * &t)));
                        (&y * t, pred)
                    }
                    None => {
                        let (d, pred) = normal_step(&gram, &ja, &ga, radius);
                        (d, 0.5 * pred)
                    }
                };
                if !(pred.is_finite() && d.iter().all(|v| v.is_finite())) {
                    // Targets far outside any feature's range blow the step up.
                    break Status::Infeasible;
                }
                // The constraints cannot be moved any closer: a stationary
                // point of the least-squares fit.
                if pred <= 1e-14 * ga.norm_squared() {
                    break Status::Infeasible;
                }
                // The residual's Hessian at the trial, weighted by its
                // predicted (linearised, scaled) residual.
                let predicted = &ga + &ja * &d;
                let mut weights = vec![0.0; m];
                for (a, &k) in active.iter().enumerate() {
                    weights[k] = predicted[a];
                }
                try_u.copy_from(&u);
                try_u += &d;
                let finite = self.evaluate_trial(
                    &try_u,
                    target,
                    exact.then_some((&weights[..], &mut try_hess)),
                    &mut phi,
                    &mut try_jac,
                    &mut try_g,
                );
                let actual = 0.5 * (ga.norm_squared() - try_g.select_rows(&active).norm_squared());
                let ratio = if finite { actual / pred } else { f64::NEG_INFINITY };
                let d_norm = d.norm();
                if ratio < ACCEPT_RATIO {
                    radius = 0.5 * d_norm.min(radius);
                    continue;
                }
                update_radius(&mut radius, ratio, d_norm);
                std::mem::swap(&mut u, &mut try_u);
                std::mem::swap(&mut g, &mut try_g);
                std::mem::swap(&mut jac, &mut try_jac);
                rhess = exact.then(|| {
                    let mut s = &try_hess + try_hess.transpose();
                    s *= 0.5;
                    for j in 0..n {
                        s[(j, j)] -= 2.0;
                    }
                    s
                });
                have_hess = false;
                continue;
            }

            // Optimality. Least-squares multipliers: J^T lambda ~ -2u.
            let lambda = &ja * gram.pinv_mul(&(&u * -2.0));
            let mut weights = vec![0.0; m];
            for (a, &k) in active.iter().enumerate() {
                weights[k] = lambda[a] / row_scale[a];
            }
            if !have_hess {
                if exact {
                    self.evaluate_trial(
                        &u,
                        target,
                        Some((&weights[..], &mut hess)),
                        &mut phi,
                        &mut try_jac,
                        &mut try_g,
                    );
                    hess = (&hess + hess.transpose()) * 0.5;
                } else {
                    hess = self.lagrangian_hessian_raw(&u, &jac, &active, &lambda);
                }
                have_hess = true;
            }
            if gram.null.is_empty() {
                // The constraints fix u locally; in_row_space held above
                // unless rounding kept it from it.
                break met;
            }
            let z = DMatrix::from_columns(
                &gram
                    .null
                    .iter()
                    .map(|&i| gram.eig.eigenvectors.column(i))
                    .collect::<Vec<_>>(),
            );
            let hz = z.transpose() * &hess * &z;
            let cz = z.transpose() * (&u * 2.0);
            // KKT: no component of u along the constraints' null space (with
            // dependent rows this is stabler than projecting with J's pinv).
            if cz.norm() <= 2e-9 * (1.0 + u.norm()) {
                break met;
            }
            let t = tangent_minimiser(&hz, &cz, radius);
            let pred = -(cz.dot(&t) + 0.5 * t.dot(&(&hz * &t)));
            let d = &z * &t;
            let d_norm = d.norm();
            if !(pred > 0.0 && d.iter().all(|v| v.is_finite())) {
                break Status::MaxIterations;
            }
            try_u.copy_from(&u);
            try_u += &d;
            let mut back_on = false;
            let mut last = f64::INFINITY;
            for round in 0..=MAX_PROJECTIONS {
                let finite = self.evaluate_trial(
                    &try_u,
                    target,
                    exact.then_some((&weights[..], &mut try_hess)),
                    &mut phi,
                    &mut try_jac,
                    &mut try_g,
                );
                if !finite {
                    break;
                }
                let tga = try_g.select_rows(&active);
                let r = tga.amax();
                // Gauss-Newton converges quadratically near g = 0; a residual
                // that does not halve means the trial left that neighbourhood.
                if r <= opts.tolerance || r > 0.5 * last || round == MAX_PROJECTIONS {
                    back_on = r <= opts.tolerance;
                    break;
                }
                last = r;
                let (tja, tgs, _) = scaled_rows(&try_jac, &try_g, &active);
                let Some(p) = projector_of(&tja) else { break };
                try_u -= p.least_norm(&tja, &tgs);
            }
            // ||u||^2 - ||u + s||^2 = -(2u + s).s, exact to the size of s.
            let s = &try_u - &u;
            let actual = -(&u * 2.0 + &s).dot(&s);
            let ratio = if back_on { actual / pred } else { f64::NEG_INFINITY };
            // Accepted only if shorter: from a feasible start ||u|| never grows.
            if !(ratio >= ACCEPT_RATIO && actual > 0.0) {
                radius = 0.5 * d_norm.min(radius);
                continue;
            }
            update_radius(&mut radius, ratio, d_norm);
            std::mem::swap(&mut u, &mut try_u);
            std::mem::swap(&mut g, &mut try_g);
            std::mem::swap(&mut jac, &mut try_jac);
            if exact {
                std::mem::swap(&mut hess, &mut try_hess);
                hess = (&hess + hess.transpose()) * 0.5;
            } else {
                have_hess = false;
            }
        };
        Correction {
            residual: g.amax(),
            u: u.iter().copied().collect(),
            status,
            iterations,
        }
    }
}

/// A trial that achieves less than this share of the predicted decrease is
/// refused (Nocedal & Wright's eta, Algorithm 4.1).
const ACCEPT_RATIO: f64 = 0.05;

/// Gauss-Newton corrections that bring a tangential trial back onto g = 0.
const MAX_PROJECTIONS: usize = 8;

/// Nocedal & Wright's radius update (Algorithm 4.1): shrink after a poor
/// step, grow after a good one that reached the boundary.
fn update_radius(radius: &mut f64, ratio: f64, d_norm: f64) {
    if ratio < 0.25 {
        *radius = 0.25 * d_norm;
    } else if ratio > 0.75 && d_norm >= 0.8 * *radius {
        *radius *= 2.0;
    }
}

/// The active rows of J and g, each divided by its row's gradient norm (and
/// those norms).
fn scaled_rows(
    jac: &DMatrix<f64>,
    g: &DVector<f64>,
    active: &[usize],
) -> (DMatrix<f64>, DVector<f64>, Vec<f64>) {
    let mut ja = jac.select_rows(active);
    let mut ga = g.select_rows(active);
    let mut norms = Vec::with_capacity(active.len());
    for a in 0..active.len() {
        let s = ja.row(a).norm();
        ja.row_mut(a).unscale_mut(s);
        ga[a] /= s;
        norms.push(s);
    }
    (ja, ga, norms)
}

/// Least-norm solves with J: Cholesky of J J^T when the rows are independent.
fn projector_of(ja: &DMatrix<f64>) -> Option<Projector> {
    if ja.nrows() <= ja.ncols() {
        if let Some(c) = (ja * ja.transpose()).cholesky() {
            return Some(Projector::Rows(c));
        }
    }
    Gram::new(ja).map(Projector::Gram)
}

/// The Levenberg-Marquardt step on ||g + J d|| with ||d|| <= radius (the
/// least-norm Gauss-Newton step when it fits), by the eigenvectors of J^T J
/// and the secular equation, and its predicted decrease of ||g||^2.
fn normal_step(gram: &Gram, ja: &DMatrix<f64>, ga: &DVector<f64>, radius: f64) -> (DVector<f64>, f64) {
    let (eig, range) = (&gram.eig, &gram.range);
    let jtg = ja.transpose() * ga;
    let a: Vec<f64> = range
        .iter()
        .map(|&i| eig.eigenvectors.column(i).dot(&jtg))
        .collect();
    let s: Vec<f64> = range.iter().map(|&i| eig.eigenvalues[i]).collect();
    let nu = secular_shift(&a, &s, radius);
    let mut d = DVector::zeros(ja.ncols());
    for (k, &i) in range.iter().enumerate() {
        d -= eig.eigenvectors.column(i) * (a[k] / (s[k] + nu));
    }
    let pred = ga.norm_squared() - (ga + ja * &d).norm_squared();
    (d, pred)
}

/// `min_x 1/2 x^T H x + c^T x  s.t. ||x|| <= r` for a symmetric H that may be
/// indefinite (Moré-Sorensen, by the eigenvectors of H): the shift nu of
/// (H + nu I) x = -c is at least -lambda_min(H); in the hard case a multiple
/// of the lowest eigenvector takes x to the boundary.
fn tangent_minimiser(h: &DMatrix<f64>, c: &DVector<f64>, r: f64) -> DVector<f64> {
    let eig = h.clone().symmetric_eigen();
    let k = c.len();
    let a: Vec<f64> = (0..k).map(|i| eig.eigenvectors.column(i).dot(c)).collect();
    let (low, smin) = eig
        .eigenvalues
        .iter()
        .copied()
        .enumerate()
        .fold((0, f64::INFINITY), |b, (i, v)| if v < b.1 { (i, v) } else { b });
    let scale = eig.eigenvalues.amax().max(1e-300);
    let floor = 1e-12 * scale;
    let shift = if smin > floor { 0.0 } else { floor - smin };
    let s: Vec<f64> = eig.eigenvalues.iter().map(|v| v + shift).collect();
    let nu = secular_shift(&a, &s, r);
    let mut x = DVector::zeros(k);
    for i in 0..k {
        x -= eig.eigenvectors.column(i) * (a[i] / (s[i] + nu));
    }
    if shift > 0.0 {
        // Negative curvature: the minimiser lies on the boundary.
        let left = r * r - x.norm_squared();
        if left > 0.0 {
            let e = eig.eigenvectors.column(low);
            let sign = if e.dot(&x) >= 0.0 { 1.0 } else { -1.0 };
            // Solve ||x + tau e|| = r for tau of the sign that grows x.
            let b = e.dot(&x);
            let tau = -b + sign * (b * b + left).sqrt();
            x += e * tau;
        }
    }
    x
}

/// Feasible iterations without any decrease of ||u|| after which a point is
/// accepted as the (nonsmooth) minimum.
const STALL_ITERATIONS: usize = 5;

/// Features with kinks (a learned network's LeakyReLU units, its [0, 1]
/// clamp) have no smooth KKT point: a feasible iterate whose ||u|| has not
/// shrunk for [`STALL_ITERATIONS`] feasible iterations is the answer.
#[derive(Debug)]
struct StallWatch {
    count: usize,
    best_norm2: f64,
}

impl Default for StallWatch {
    fn default() -> Self {
        Self {
            count: 0,
            best_norm2: f64::INFINITY,
        }
    }
}

impl StallWatch {
    /// Record an iterate (`feasible`, `norm2` = ||u||^2); true once it has stalled.
    fn stalled(&mut self, feasible: bool, norm2: f64) -> bool {
        if !feasible {
            self.count = 0;
            return false;
        }
        self.count = if norm2 >= self.best_norm2 * (1.0 - 1e-12) {
            self.count + 1
        } else {
            0
        };
        self.best_norm2 = self.best_norm2.min(norm2);
        self.count >= STALL_ITERATIONS
    }
}

/// The constraint rows u can move (gradient norm above the tolerance), and
/// the status of stopping now: `Degenerate` when a flat row's target is unmet.
fn active_rows(jac: &DMatrix<f64>, g: &DVector<f64>, opts: &CorrectionOptions) -> (Vec<usize>, Status) {
    let active: Vec<usize> = (0..g.len())
        .filter(|&k| jac.row(k).norm() > opts.gradient_tolerance)
        .collect();
    let flat_unmet = (0..g.len()).any(|k| !active.contains(&k) && g[k].abs() > opts.tolerance);
    let met = if flat_unmet {
        Status::Degenerate
    } else {
        Status::Converged
    };
    (active, met)
}

/// KKT stationarity of min ||u||^2 s.t. g(u) = 0: u = J^T lambda for some lambda.
fn in_row_space(u: &DVector<f64>, ja: &DMatrix<f64>) -> bool {
    let rows = if ja.nrows() <= ja.ncols() {
        (ja * ja.transpose()).cholesky()
    } else {
        None
    };
    let proj = match rows {
        Some(chol) => ja.transpose() * chol.solve(&(ja * u)),
        // Dependent rows (more features than joints): project with the
        // pseudo-inverse instead.
        None => match Gram::new(ja) {
            Some(gram) => gram.pinv_mul(&(ja.transpose() * (ja * u))),
            None => return false,
        },
    };
    (u - proj).norm() <= 1e-9 * (1.0 + u.norm())
}

/// J^T J by its eigenvectors, split into the row space of J and its null
/// space: directions whose squared singular value is below 1e-14 of the
/// largest count as null (numerically dependent rows: more features than
/// joints, or nearly parallel gradients).
struct Gram {
    eig: nalgebra::SymmetricEigen<f64, nalgebra::Dyn>,
    range: Vec<usize>,
    null: Vec<usize>,
}

impl Gram {
    fn new(ja: &DMatrix<f64>) -> Option<Self> {
        let eig = (ja.transpose() * ja).symmetric_eigen();
        let top = eig.eigenvalues.amax();
        if !(top > 0.0 && top.is_finite()) {
            return None;
        }
        let (range, null) = (0..ja.ncols()).partition(|&i| eig.eigenvalues[i] > 1e-14 * top);
        Some(Self { eig, range, null })
    }

    /// (J^T J)^+ x.
    fn pinv_mul(&self, x: &DVector<f64>) -> DVector<f64> {
        let mut out = DVector::zeros(x.len());
        for &i in &self.range {
            let v = self.eig.eigenvectors.column(i);
            out += v * (v.dot(x) / self.eig.eigenvalues[i]);
        }
        out
    }
}

/// Least-norm solves with J: by a Cholesky factor of J J^T when its rows
/// are independent (the common, cheap case), else by [`Gram`].
enum Projector {
    Rows(nalgebra::Cholesky<f64, nalgebra::Dyn>),
    Gram(Gram),
}

impl Projector {
    /// The least-norm x with J x = r (least squares when r is out of reach).
    fn least_norm(&self, ja: &DMatrix<f64>, r: &DVector<f64>) -> DVector<f64> {
        match self {
            Projector::Rows(c) => ja.transpose() * c.solve(r),
            Projector::Gram(g) => g.pinv_mul(&(ja.transpose() * r)),
        }
    }
}

/// x(nu) = -sum_i e_i a_i / (s_i + nu) over an orthonormal basis e_i with
/// s_i > 0: the smallest nu >= 0 with ||x(nu)|| <= r, by Newton's method on
/// 1/||x(nu)|| - 1/r (concave and increasing in nu, so the iterates rise
/// monotonically to the root).
fn secular_shift(a: &[f64], s: &[f64], r: f64) -> f64 {
    // nu does not change when a and r are scaled together; scaling keeps
    // the squares finite for absurd targets.
    let scale = a.iter().fold(0.0_f64, |m, v| m.max(v.abs()));
    if !(scale > 0.0 && scale.is_finite()) {
        return 0.0;
    }
    let a: Vec<f64> = a.iter().map(|v| v / scale).collect();
    let r = r / scale;
    let norm2 = |nu: f64| {
        a.iter()
            .zip(s)
            .map(|(a, s)| a * a / ((s + nu) * (s + nu)))
            .sum::<f64>()
    };
    if norm2(0.0) <= r * r {
        return 0.0;
    }
    let mut nu = 0.0;
    for _ in 0..60 {
        let x2 = norm2(nu);
        let x = x2.sqrt();
        if (x - r).abs() <= 1e-10 * r {
            break;
        }
        let d3: f64 = a.iter().zip(s).map(|(a, s)| a * a / (s + nu).powi(3)).sum();
        // phi = 1/x - 1/r, phi' = d3 / x^3, Newton step -phi / phi'.
        let step = (1.0 / r - 1.0 / x) * x2 * x / d3;
        if !(step.is_finite() && step > 0.0) {
            break;
        }
        nu += step;
    }
    nu
}

/// The SQP step with bounds, by Clarabel, over x = u + d:
/// min 1/2 (x-u)^T B (x-u) + 2 u^T (x-u) s.t. J x = J u - g, box, ||x|| <= r.
/// When the linearised equalities cannot be met inside the bounds, falls
/// back to the least-squares fit min ||J x - (J u - g)||^2 inside them.
fn qp_step(
    ja: &DMatrix<f64>,
    ga: &DVector<f64>,
    u: &DVector<f64>,
    hess: &DMatrix<f64>,
    bounds: Option<&[(f64, f64)]>,
    radius: Option<f64>,
) -> Option<(DVector<f64>, DVector<f64>, bool)> {
    let m = ja.nrows();
    let n = u.len();
    let rhs = ja * u - ga;
    // Inequality rows shared by both problems: x_j <= hi_j, -x_j <= -lo_j, SOC.
    let mut ineq_rows: Vec<Vec<f64>> = Vec::new();
    let mut ineq_b: Vec<f64> = Vec::new();
    if let Some(b) = bounds {
        for (j, (lo, hi)) in b.iter().enumerate() {
            if hi.is_finite() {
                let mut r = vec![0.0; n];
                r[j] = 1.0;
                ineq_rows.push(r);
                ineq_b.push(*hi);
            }
            if lo.is_finite() {
                let mut r = vec![0.0; n];
                r[j] = -1.0;
                ineq_rows.push(r);
                ineq_b.push(-lo);
            }
        }
    }
    let n_box = ineq_rows.len();
    if let Some(r) = radius {
        // s = (r, x) in the second-order cone: [0; -I] x + s = [r; 0].
        ineq_rows.push(vec![0.0; n]);
        ineq_b.push(r);
        for j in 0..n {
            let mut row = vec![0.0; n];
            row[j] = -1.0;
            ineq_rows.push(row);
            ineq_b.push(0.0);
        }
    }
    let mut tail_cones: Vec<SupportedConeT<f64>> = Vec::new();
    if n_box > 0 {
        tail_cones.push(NonnegativeConeT(n_box));
    }
    if radius.is_some() {
        tail_cones.push(SecondOrderConeT(n + 1));
    }
    let settings = DefaultSettingsBuilder::default()
        .verbose(false)
        .max_iter(100)
        .build()
        .ok()?;

    let mut a_rows: Vec<Vec<f64>> = (0..m).map(|i| ja.row(i).iter().copied().collect()).collect();
    a_rows.extend(ineq_rows.iter().cloned());
    let mut b: Vec<f64> = rhs.iter().copied().collect();
    b.extend(&ineq_b);
    let mut cones = vec![ZeroConeT(m)];
    cones.extend(tail_cones.iter().cloned());
    let q: Vec<f64> = (u * 2.0 - hess * u).iter().copied().collect();
    if let Some((x, z)) = clarabel_solve(&dense_upper(hess), &q, &a_rows, &b, &cones, settings.clone()) {
        let lambda = DVector::from_iterator(m, z.iter().take(m).copied());
        return Some((DVector::from_vec(x) - u, lambda, false));
    }
    if ineq_rows.is_empty() {
        return None;
    }
    let jtj = ja.transpose() * ja;
    let eps = 1e-9 * jtj.trace().max(1e-12);
    let p = dense_upper(&((jtj + DMatrix::identity(n, n).scale(eps)) * 2.0));
    let q: Vec<f64> = (ja.transpose() * &rhs * -2.0).iter().copied().collect();
    let (x, _) = clarabel_solve(&p, &q, &ineq_rows, &ineq_b, &tail_cones, settings)?;
    Some((DVector::from_vec(x) - u, DVector::zeros(m), true))
}

fn clarabel_solve(
    p: &CscMatrix<f64>,
    q: &[f64],
    a_rows: &[Vec<f64>],
    b: &[f64],
    cones: &[SupportedConeT<f64>],
    settings: clarabel::solver::DefaultSettings<f64>,
) -> Option<(Vec<f64>, Vec<f64>)> {
    let n = q.len();
    let a = csc_from_rows(a_rows, n);
    let mut solver = DefaultSolver::new(p, q, &a, b, cones, settings).ok()?;
    solver.solve();
    match solver.solution.status {
        SolverStatus::Solved | SolverStatus::AlmostSolved => {
            Some((solver.solution.x.clone(), solver.solution.z.clone()))
        }
        _ => None,
    }
}

/// Upper triangle of a dense symmetric matrix as CSC (Clarabel wants only that).
fn dense_upper(m: &DMatrix<f64>) -> CscMatrix<f64> {
    let n = m.ncols();
    let (mut colptr, mut rowval, mut nzval) = (vec![0], Vec::new(), Vec::new());
    for j in 0..n {
        for i in 0..=j {
            if m[(i, j)] != 0.0 {
                rowval.push(i);
                nzval.push(m[(i, j)]);
            }
        }
        colptr.push(rowval.len());
    }
    CscMatrix::new(n, n, colptr, rowval, nzval)
}

fn csc_from_rows(rows: &[Vec<f64>], n: usize) -> CscMatrix<f64> {
    let (mut colptr, mut rowval, mut nzval) = (vec![0], Vec::new(), Vec::new());
    for j in 0..n {
        for (i, r) in rows.iter().enumerate() {
            if r[j] != 0.0 {
                rowval.push(i);
                nzval.push(r[j]);
            }
        }
        colptr.push(rowval.len());
    }
    CscMatrix::new(rows.len(), n, colptr, rowval, nzval)
}

fn validate_options(opts: &CorrectionOptions) -> Result<()> {
    let bad = |arg, problem: String| Err(Error::Value { arg, problem });
    if !(opts.tolerance.is_finite() && opts.tolerance > 0.0) {
        return bad(
            "tolerance",
            format!("must be positive, got {}", Num(opts.tolerance)),
        );
    }
    if !(opts.gradient_tolerance.is_finite() && opts.gradient_tolerance >= 0.0) {
        return bad(
            "gradient_tolerance",
            format!("must be non-negative, got {}", Num(opts.gradient_tolerance)),
        );
    }
    if let Some(r) = opts.u_norm_max {
        if !(r.is_finite() && r > 0.0) {
            return bad("u_norm_max", format!("must be positive, got {}", Num(r)));
        }
        if r > MAX_MAGNITUDE {
            return bad(
                "u_norm_max",
                format!("must be at most {MAX_MAGNITUDE:e} Nm (None for no bound), got {r:e}"),
            );
        }
    }
    at_most("max_iterations", opts.max_iterations, MAX_ITERATIONS)?;
    Ok(())
}

/// One-shot form of [`CorrectionProblem::solve`].
#[allow(clippy::too_many_arguments)]
pub fn optimal_correction_from(
    fs: &FeatureSet,
    xi_base: &Trajectory,
    target: &[f64],
    deformation: &Deformation,
    index: usize,
    subset: &[usize],
    opts: &CorrectionOptions,
    initial: Option<&[f64]>,
) -> Result<Correction> {
    CorrectionProblem::new(fs, xi_base, deformation, index, subset)?.solve_from(target, opts, initial)
}

/// One-shot form of [`CorrectionProblem::solve`].
pub fn optimal_correction(
    fs: &FeatureSet,
    xi_base: &Trajectory,
    target: &[f64],
    deformation: &Deformation,
    index: usize,
    subset: &[usize],
    opts: &CorrectionOptions,
) -> Result<Correction> {
    CorrectionProblem::new(fs, xi_base, deformation, index, subset)?.solve(target, opts)
}

/// What [`explain_push`] found: u*, the features it was solved for, and
/// Phi(xi_R), Phi(xi_H) over all features (the learner records them).
#[derive(Debug, Clone)]
pub struct PushExplanation {
    pub u_star: Correction,
    pub subset: Vec<usize>,
    pub phi_r: Vec<f64>,
    pub phi_h: Vec<f64>,
}

/// u_H* for a push: Algorithm 1's detection step, as the learner and the
/// batches do it. xi_H = deform(xi_R, u_H, index); the features the push
/// changed by more than `feature_tolerance` are the constraints (a feature it
/// left unchanged needs no correction: chasing a 1e-9 wobble of a far-away
/// feature along its vanishing gradient could take an absurd u). When the
/// solve from 0 fails or ends longer than ||u_H||, it is repeated from u_H,
/// which meets these targets: from there the SQP stays near ||u_H|| instead of
/// wandering to a far solution; the better converged answer is kept. With no
/// feature changed, u* = 0 over all features.
///
/// # Errors
/// As [`Deformation::apply`], [`FeatureSet::phi`] and [`optimal_correction`];
/// [`Error::Value`] (arg `feature_tolerance`) for a negative or NaN tolerance.
#[allow(clippy::too_many_arguments)]
pub fn explain_push(
    fs: &FeatureSet,
    xi_r: &Trajectory,
    u_h: &[f64],
    deformation: &Deformation,
    index: usize,
    feature_tolerance: f64,
    opts: &CorrectionOptions,
) -> Result<PushExplanation> {
    if !feature_tolerance.is_finite() || feature_tolerance < 0.0 {
        return Err(Error::Value {
            arg: "feature_tolerance",
            problem: format!("must be finite and >= 0, got {}", Num(feature_tolerance)),
        });
    }
    let xi_h = deformation.apply(xi_r, u_h, index)?;
    let (phi_r, phi_h) = (fs.phi(xi_r)?, fs.phi(&xi_h)?);
    let changed: Vec<usize> = (0..fs.len())
        .filter(|&k| (phi_h[k] - phi_r[k]).abs() > feature_tolerance)
        .collect();
    if changed.is_empty() {
        let all: Vec<usize> = (0..fs.len()).collect();
        let u_star = optimal_correction(fs, xi_r, &phi_r, deformation, index, &all, opts)?;
        return Ok(PushExplanation {
            u_star,
            subset: all,
            phi_r,
            phi_h,
        });
    }
    let target: Vec<f64> = changed.iter().map(|&k| phi_h[k]).collect();
    let mut problem = CorrectionProblem::new(fs, xi_r, deformation, index, &changed)?;
    let mut c = problem.solve_from(&target, opts, None)?;
    let u_h_norm = u_h.iter().map(|v| v * v).sum::<f64>().sqrt();
    if !c.converged() || c.norm() > u_h_norm {
        let again = problem.solve_from(&target, opts, Some(u_h))?;
        if again.converged() && (!c.converged() || again.norm() < c.norm()) {
            c = again;
        }
    }
    Ok(PushExplanation {
        u_star: c,
        subset: changed,
        phi_r,
        phi_h,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::Feature;
    use crate::test_support::crossing_scene;

    /// The crossing scene plus a far-away object whose feature is flat along
    /// the whole trajectory, and efficiency.
    fn scene() -> (FeatureSet, Trajectory) {
        crossing_scene(
            vec![
                Feature::proximity("far", "far", 0.1, false),
                Feature::efficiency("efficiency", 1.0),
            ],
            vec![("far".into(), [5.0, 5.0, 5.0])],
        )
    }

    fn kkt_check(
        fs: &FeatureSet,
        xi: &Trajectory,
        d: &Deformation,
        index: usize,
        subset: &[usize],
        c: &Correction,
    ) {
        let mut p = CorrectionProblem::new(fs, xi, d, index, subset).unwrap();
        let mut phi = vec![0.0; subset.len()];
        let mut jac = DMatrix::zeros(subset.len(), fs.robot().dof());
        p.evaluate(&c.u, &mut phi, &mut jac);
        // Stationarity of ||u||^2 + lambda^T g: u lies in the row space of J.
        let u = DVector::from_column_slice(&c.u);
        let jjt = &jac * jac.transpose();
        let proj = jac.transpose() * jjt.cholesky().unwrap().solve(&(&jac * &u));
        let off = (&u - proj).norm();
        assert!(
            off < 1e-8 * (1.0 + u.norm()),
            "u* is {off:e} off the row space of J: {c:?}"
        );
    }

    /// The scene of benches/batch.rs: two proximity features off a 20-waypoint
    /// line, 64 pushes u_H = J_v^T F of 20 N turning around the vertical at
    /// waypoints 4 to 8. Under the merit-function SQP one of them ended
    /// `max_iterations` at ||u|| 12.9 (issue 14).
    fn batch_bench_problems() -> (FeatureSet, Trajectory, Deformation, Vec<(Vec<f64>, usize)>) {
        let robot = crate::test_support::panda();
        let q_a = crate::test_support::PANDA_HOME;
        let mut q_b = q_a;
        q_b[0] += 1.0;
        q_b[1] += 0.3;
        let xi = Trajectory::straight_line(&q_a, &q_b, 20).unwrap();
        let mut features = Vec::new();
        let mut objects = Vec::new();
        for (k, (s, r, angle)) in [(0.3, 0.06, 0.0), (0.7, 0.08, 2.4_f64)].into_iter().enumerate() {
            let q: Vec<f64> = q_a.iter().zip(&q_b).map(|(a, b)| a + s * (b - a)).collect();
            let p = robot.ee_pose(&q).unwrap().translation.vector;
            let name = format!("object{k}");
            features.push(Feature::proximity(&name, &name, 0.15 + 0.02 * k as f64, false));
            objects.push((name, [p.x + r * angle.cos(), p.y + r * angle.sin(), p.z - 0.03]));
        }
        let fs = FeatureSet::new(robot, features, objects).unwrap();
        let pushes = (0..64)
            .map(|k| {
                let index = 4 + k % 5;
                let angle = 2.0 * std::f64::consts::PI * k as f64 / 64.0;
                let (fx, fy) = (20.0 * angle.cos(), 20.0 * angle.sin());
                let jac = fs.robot().jacobian(xi.waypoint(index)).unwrap();
                let u = (0..7).map(|j| jac[(0, j)] * fx + jac[(1, j)] * fy).collect();
                (u, index)
            })
            .collect();
        (fs, xi, Deformation::windowed(20, 0.05, 5).unwrap(), pushes)
    }

    #[test]
    fn every_push_of_the_batch_bench_converges_no_longer_than_u_h() {
        let (fs, xi, d, pushes) = batch_bench_problems();
        let opts = CorrectionOptions::default();
        for (k, (u_h, index)) in pushes.iter().enumerate() {
            let target = fs.phi(&d.apply(&xi, u_h, *index).unwrap()).unwrap();
            let norm_h = u_h.iter().map(|v| v * v).sum::<f64>().sqrt();
            let mut p = CorrectionProblem::new(&fs, &xi, &d, *index, &[0, 1]).unwrap();
            for initial in [None, Some(&u_h[..])] {
                let c = p.solve_from(&target, &opts, initial).unwrap();
                assert!(c.converged(), "push {k} from {initial:?}: {c:?}");
                assert!(c.residual <= 1e-10, "push {k}: {c:?}");
                // A feasible start bounds the answer.
                if initial.is_some() {
                    assert!(c.norm() <= norm_h, "push {k}: {} > {norm_h}", c.norm());
                }
                // Independent check of the targets through the public deformation.
                let got = fs.phi(&d.apply(&xi, &c.u, *index).unwrap()).unwrap();
                for i in 0..2 {
                    assert!((got[i] - target[i]).abs() < 1e-8, "push {k}");
                }
                kkt_check(&fs, &xi, &d, *index, &[0, 1], &c);
            }
        }
    }

    #[test]
    fn target_already_met_gives_zero() {
        let (fs, xi) = scene();
        let d = Deformation::windowed(20, 0.05, 5).unwrap();
        let target = fs.phi(&xi).unwrap();
        let c = optimal_correction(
            &fs,
            &xi,
            &target,
            &d,
            6,
            &[0, 1, 2, 3],
            &CorrectionOptions::default(),
        )
        .unwrap();
        assert_eq!(c.status, Status::Converged);
        assert_eq!(c.u, vec![0.0; 7]);
        assert_eq!(c.iterations, 0);
    }

    #[test]
    fn explain_push_leaves_out_the_features_the_push_did_not_change() {
        // The crossing scene plus a far-away feature (no efficiency, whose
        // isotropic constraint may end `max_iterations` honestly).
        let (fs, xi) = crossing_scene(
            vec![Feature::proximity("far", "far", 0.1, false)],
            vec![("far".into(), [5.0, 5.0, 5.0])],
        );
        let d = Deformation::windowed(20, 0.05, 5).unwrap();
        let u_h = [1.0, -0.5, 0.3, 0.8, 0.0, 0.4, -0.2];
        let e = explain_push(&fs, &xi, &u_h, &d, 6, 1e-3, &CorrectionOptions::default()).unwrap();
        let (c, subset) = (e.u_star, e.subset);
        assert_eq!(e.phi_r, fs.phi(&xi).unwrap());
        assert_eq!(e.phi_h, fs.phi(&d.apply(&xi, &u_h, 6).unwrap()).unwrap());
        // The far-away feature (index 2) is flat along the path: never a constraint.
        assert!(!subset.contains(&2), "{subset:?}");
        assert!(c.converged(), "{c:?}");
        let norm_h = u_h.iter().map(|v| v * v).sum::<f64>().sqrt();
        assert!(c.norm() <= norm_h + 1e-9);
        // A zero push changes nothing: u* = 0 over every feature.
        let zero = explain_push(&fs, &xi, &[0.0; 7], &d, 6, 1e-3, &CorrectionOptions::default()).unwrap();
        assert_eq!(zero.subset, (0..fs.len()).collect::<Vec<_>>());
        assert_eq!(zero.u_star.u, vec![0.0; 7]);
        for bad in [-1.0, f64::NAN] {
            assert!(matches!(
                explain_push(&fs, &xi, &u_h, &d, 6, bad, &CorrectionOptions::default()),
                Err(Error::Value {
                    arg: "feature_tolerance",
                    ..
                })
            ));
        }
    }

    #[test]
    fn explains_a_real_correction_with_no_more_effort_and_meets_kkt() {
        let (fs, xi) = scene();
        for d in [
            Deformation::windowed(20, 0.05, 5).unwrap(),
            Deformation::whole(20, 0.02).unwrap(),
        ] {
            for (subset, u_h) in [
                (vec![0usize], [1.0, -2.0, 0.5, 1.0, 0.0, 0.5, 0.0]),
                (vec![1], [-1.0, 1.5, 0.0, -0.5, 1.0, 0.0, 0.3]),
                (vec![0, 1], [2.0, 1.0, -1.0, 0.0, 0.5, -0.5, 0.0]),
            ] {
                let xi_h = d.apply(&xi, &u_h, 6).unwrap();
                let all = fs.phi(&xi_h).unwrap();
                let target: Vec<f64> = subset.iter().map(|&i| all[i]).collect();
                let c = optimal_correction(&fs, &xi, &target, &d, 6, &subset, &CorrectionOptions::default())
                    .unwrap();
                assert_eq!(c.status, Status::Converged, "{subset:?}: {c:?}");
                assert!(c.residual < 1e-8);
                let u_h_norm = u_h.iter().map(|v| v * v).sum::<f64>().sqrt();
                assert!(
                    c.norm() <= u_h_norm + 1e-9,
                    "||u*|| {} > ||u_H|| {u_h_norm}",
                    c.norm()
                );
                // Independent check of the constraint, through the public deformation.
                let xi_star = d.apply(&xi, &c.u, 6).unwrap();
                let got = fs.phi(&xi_star).unwrap();
                for (k, &i) in subset.iter().enumerate() {
                    assert!((got[i] - target[k]).abs() < 1e-8);
                }
                kkt_check(&fs, &xi, &d, 6, &subset, &c);
            }
        }
    }

    /// Efficiency on a straight line has a zero gradient at u = 0, which makes
    /// subsets that include it hard. Whatever the solver reports must be true.
    #[test]
    fn statuses_are_honest_when_efficiency_is_in_the_subset() {
        let (fs, xi) = scene();
        for d in [
            Deformation::windowed(20, 0.05, 5).unwrap(),
            Deformation::whole(20, 0.02).unwrap(),
        ] {
            let u_h = [0.5, 1.0, 0.0, 1.0, -0.5, 0.5, 1.0];
            let subset = [0usize, 1, 3];
            let xi_h = d.apply(&xi, &u_h, 6).unwrap();
            let all = fs.phi(&xi_h).unwrap();
            let target: Vec<f64> = subset.iter().map(|&i| all[i]).collect();
            let c =
                optimal_correction(&fs, &xi, &target, &d, 6, &subset, &CorrectionOptions::default()).unwrap();
            assert!(c.u.iter().all(|v| v.is_finite()) && c.residual.is_finite());
            if c.converged() {
                assert!(c.residual <= 1e-10);
                kkt_check(&fs, &xi, &d, 6, &subset, &c);
            } else {
                assert!(c.residual > 1e-10 || c.iterations == 50, "{c:?}");
            }
        }
    }

    #[test]
    fn flat_feature_with_met_target_is_zero_and_unmet_is_degenerate() {
        let (fs, xi) = scene();
        let d = Deformation::windowed(20, 0.05, 5).unwrap();
        let phi = fs.phi(&xi).unwrap();
        // The paper's vase case: the feature is flat and already at its target.
        let c = optimal_correction(&fs, &xi, &[phi[2]], &d, 6, &[2], &CorrectionOptions::default()).unwrap();
        assert_eq!(c.status, Status::Converged);
        assert_eq!(c.norm(), 0.0);
        // Flat and asked to change: no correction can do it.
        let c = optimal_correction(
            &fs,
            &xi,
            &[phi[2] + 0.5],
            &d,
            6,
            &[2],
            &CorrectionOptions::default(),
        )
        .unwrap();
        assert_eq!(c.status, Status::Degenerate);
        assert!(c.u.iter().all(|v| v.is_finite()));
        assert!((c.residual - 0.5).abs() < 1e-9);
    }

    #[test]
    fn unreachable_target_is_flagged_with_a_least_squares_fit() {
        let (fs, xi) = scene();
        let d = Deformation::windowed(20, 0.05, 5).unwrap();
        let phi = fs.phi(&xi).unwrap();
        // Only five waypoints move and each contributes at most 1.
        let target = [phi[0] + 10.0];
        let c = optimal_correction(&fs, &xi, &target, &d, 6, &[0], &CorrectionOptions::default()).unwrap();
        assert!(
            matches!(c.status, Status::Infeasible | Status::MaxIterations),
            "{c:?}"
        );
        assert!(c.u.iter().all(|v| v.is_finite()));
        // The fit did move toward the target: the residual shrank from 10.
        assert!(c.residual < 10.0 && c.residual > 5.0, "{c:?}");
    }

    #[test]
    fn inactive_bounds_agree_with_the_closed_form() {
        let (fs, xi) = scene();
        let d = Deformation::windowed(20, 0.05, 5).unwrap();
        let u_h = [1.0, -1.0, 0.5, 0.5, 0.0, 0.5, 0.0];
        let xi_h = d.apply(&xi, &u_h, 6).unwrap();
        let target = [fs.phi(&xi_h).unwrap()[0]];
        let free = optimal_correction(&fs, &xi, &target, &d, 6, &[0], &CorrectionOptions::default()).unwrap();
        let opts = CorrectionOptions {
            u_norm_max: Some(100.0),
            joint_limits: true,
            ..Default::default()
        };
        let boxed = optimal_correction(&fs, &xi, &target, &d, 6, &[0], &opts).unwrap();
        assert_eq!(boxed.status, Status::Converged, "{boxed:?}");
        for (a, b) in free.u.iter().zip(&boxed.u) {
            assert!((a - b).abs() < 1e-6, "free {:?} vs bounded {:?}", free.u, boxed.u);
        }
    }

    #[test]
    fn a_tight_norm_bound_is_respected_and_flagged() {
        let (fs, xi) = scene();
        let d = Deformation::windowed(20, 0.05, 5).unwrap();
        let u_h = [2.0, -2.0, 1.0, 1.0, 0.0, 1.0, 0.0];
        let xi_h = d.apply(&xi, &u_h, 6).unwrap();
        let target = [fs.phi(&xi_h).unwrap()[0]];
        let free = optimal_correction(&fs, &xi, &target, &d, 6, &[0], &CorrectionOptions::default()).unwrap();
        let radius = 0.5 * free.norm();
        let opts = CorrectionOptions {
            u_norm_max: Some(radius),
            ..Default::default()
        };
        let c = optimal_correction(&fs, &xi, &target, &d, 6, &[0], &opts).unwrap();
        assert_ne!(c.status, Status::Converged, "{c:?}");
        assert!(c.norm() <= radius * (1.0 + 1e-6), "{} > {radius}", c.norm());
    }

    #[test]
    fn joint_limits_keep_the_deformed_trajectory_inside() {
        let (fs, xi) = scene();
        let d = Deformation::windowed(20, 0.5, 5).unwrap();
        let limits = fs.robot().joint_limits().to_vec();
        let u_h = [3.0, -3.0, 2.0, 2.0, 0.0, 2.0, 1.0];
        let xi_h = d.apply(&xi, &u_h, 6).unwrap();
        let target = [fs.phi(&xi_h).unwrap()[0]];
        let opts = CorrectionOptions {
            joint_limits: true,
            ..Default::default()
        };
        let c = optimal_correction(&fs, &xi, &target, &d, 6, &[0], &opts).unwrap();
        let xi_star = d.apply(&xi, &c.u, 6).unwrap();
        for q in xi_star.waypoints() {
            for (v, (lo, hi)) in q.iter().zip(&limits) {
                assert!(*v >= lo - 1e-7 && *v <= hi + 1e-7, "{v} outside [{lo}, {hi}]");
            }
        }
    }

    #[test]
    fn an_absurd_target_is_infeasible_not_infinite() {
        let (fs, xi) = scene();
        let d = Deformation::windowed(20, 0.05, 5).unwrap();
        let c = optimal_correction(&fs, &xi, &[4e298], &d, 6, &[0], &CorrectionOptions::default()).unwrap();
        assert_eq!(c.status, Status::Infeasible);
        assert!(c.u.iter().all(|v| v.is_finite()) && c.residual.is_finite());
    }

    #[test]
    fn bad_input_is_an_error() {
        let (fs, xi) = scene();
        let d = Deformation::windowed(20, 0.05, 5).unwrap();
        let o = CorrectionOptions::default();
        assert!(optimal_correction(&fs, &xi, &[0.0, 0.0], &d, 6, &[0], &o).is_err());
        assert!(optimal_correction(&fs, &xi, &[f64::NAN], &d, 6, &[0], &o).is_err());
        assert!(optimal_correction(&fs, &xi, &[0.0], &d, 6, &[9], &o).is_err());
        assert!(optimal_correction(&fs, &xi, &[], &d, 6, &[], &o).is_err());
        assert!(optimal_correction(&fs, &xi, &[0.0], &d, 19, &[0], &o).is_err());
        let d10 = Deformation::windowed(10, 0.05, 5).unwrap();
        assert!(optimal_correction(&fs, &xi, &[0.0], &d10, 1, &[0], &o).is_err());
        let bad = CorrectionOptions {
            tolerance: 0.0,
            ..Default::default()
        };
        assert!(optimal_correction(&fs, &xi, &[0.0], &d, 6, &[0], &bad).is_err());
    }
}
