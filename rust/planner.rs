//! The robot's plan for a weight vector theta:
//!
//!   xi_R = argmin_xi  theta^T Phi(xi) + w_s sum_t ||q_{t+1} - q_t||^2
//!
//! with the start and goal configurations fixed and every waypoint inside the
//! joint limits, by a TrajOpt-style sequential quadratic program over the
//! interior waypoints x ((T-2) * dof values, waypoint after waypoint).
//!
//! Each iteration builds a convex model of the cost around the current x_k:
//!
//! * smoothness exactly: it is quadratic, with the block-tridiagonal Hessian
//!   2 w_s (K^T K kron I), K the first-difference operator with the endpoints
//!   fixed (diagonal blocks 4 w_s I, off-diagonal blocks -2 w_s I);
//! * the feature term to first order (its gradient theta^T dPhi/dxi) plus,
//!   unless `feature_curvature` is off, its curvature: the Hessian of
//!   theta^T phi at each waypoint (dof x dof) and of each segment feature at
//!   each pair of waypoints, by forward differences of their analytic
//!   gradients. When the resulting model is not convex (checked by a block
//!   Cholesky factorisation), each of those small blocks is projected onto
//!   the positive semidefinite cone (negative eigenvalues set to zero), which
//!   keeps the model convex while keeping the positive curvature. The
//!   Hessian keeps the block-tridiagonal pattern of the smoothness term.
//!
//! The step minimises the model over the box that intersects the joint
//! limits with the trust region |x - x_k|_inf <= Delta; the QP is solved by
//! Clarabel with P given as a sparse upper triangle built block by block.
//! A step is accepted when actual / predicted improvement > 0.1 (and Delta
//! grows by 1.5, up to `trust_radius`, when the ratio is > 0.75); otherwise
//! it is rejected and Delta halves.
//!
//! Termination, in cost units with threshold tol = `tolerance` * max(|cost|,
//! 1e-3) (relative 1e-6 of the cost by default, absolute 1e-9 near zero):
//!
//! * `Converged`: the step is not held back by the trust region (so it is the
//!   minimiser of the convex model over the joint-limit box) and the model
//!   predicts an improvement below tol: x is stationary to that tolerance.
//!   The final step is taken when it lowers the cost.
//! * When Delta falls below `min_trust_radius` after a rejection, the model
//!   is minimised once more over the joint-limit box alone: if even that
//!   predicts an improvement below tol, the point is stationary and the plan
//!   is `Converged`; otherwise the model promises progress the cost does not
//!   deliver (a kink, e.g. a clamped height feature) and the plan is `Stalled`.
//! * `MaxIterations` (iteration limit) and `Failed` (the QP solver failed)
//!   return the best trajectory found, which is never worse than the seed.

use crate::error::{check_finite, check_len, Error, Result};
use crate::features::{FeatureSet, Workspace};
use crate::trajectory::Trajectory;
use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSettingsBuilder, DefaultSolver, IPSolver, NonnegativeConeT, SolverStatus,
};
use nalgebra::{DMatrix, DVector, SymmetricEigen};

#[derive(Debug, Clone)]
pub struct PlannerOptions {
    /// w_s, the weight of sum_t ||q_{t+1} - q_t||^2.
    pub smoothness: f64,
    /// Number of QPs solved at most.
    pub max_iterations: usize,
    /// Initial and largest trust radius Delta (rad, per joint and waypoint).
    pub trust_radius: f64,
    /// Below this trust radius a rejected step ends the solve.
    pub min_trust_radius: f64,
    /// Relative tolerance on the cost (floored at an absolute 1e-3 * tolerance).
    pub tolerance: f64,
    /// Model the feature term's curvature (finite differences of the analytic
    /// gradients, projected to be convex when needed); when false, the feature
    /// term is linear and only the smoothness Hessian and the trust region
    /// shape the step.
    pub feature_curvature: bool,
}

impl Default for PlannerOptions {
    fn default() -> Self {
        Self {
            smoothness: 1.0,
            max_iterations: 100,
            trust_radius: 0.3,
            min_trust_radius: 1e-5,
            tolerance: 1e-6,
            feature_curvature: true,
        }
    }
}

/// How a plan ended. Only `Converged` is a (local) optimum; the others come
/// with the best trajectory found so far.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlanStatus {
    /// Stationary: the convex model, minimised over the joint limits, promises
    /// less than the tolerance.
    Converged,
    /// The iteration limit was hit first.
    MaxIterations,
    /// The trust region collapsed while the model still promised progress.
    Stalled,
    /// The QP solver failed.
    Failed,
}

impl PlanStatus {
    pub fn as_str(&self) -> &'static str {
        match self {
            PlanStatus::Converged => "converged",
            PlanStatus::MaxIterations => "max_iterations",
            PlanStatus::Stalled => "stalled",
            PlanStatus::Failed => "failed",
        }
    }
}

#[derive(Debug, Clone)]
pub struct Plan {
    /// T x dof, starting at `start` and ending at `goal` exactly.
    pub xi: Trajectory,
    pub status: PlanStatus,
    /// Number of QPs solved (SQP iterations, rejected steps included).
    pub iterations: usize,
    /// feature_cost + smoothness_cost.
    pub cost: f64,
    /// theta^T Phi(xi).
    pub feature_cost: f64,
    /// w_s sum_t ||q_{t+1} - q_t||^2.
    pub smoothness_cost: f64,
}

impl Plan {
    pub fn converged(&self) -> bool {
        self.status == PlanStatus::Converged
    }
}

/// (total, feature, smoothness) cost of `xi`: theta^T Phi(xi) and
/// w_s sum_t ||q_{t+1} - q_t||^2.
pub fn trajectory_cost(
    fs: &FeatureSet,
    theta: &[f64],
    xi: &Trajectory,
    smoothness: f64,
) -> Result<(f64, f64, f64)> {
    check_theta(fs, theta)?;
    fs.check_trajectory(xi)?;
    if !(smoothness.is_finite() && smoothness >= 0.0) {
        return Err(Error::Value {
            arg: "smoothness",
            problem: format!("must be non-negative and finite, got {smoothness}"),
        });
    }
    let phi = fs.phi(xi)?;
    let feature: f64 = theta.iter().zip(&phi).map(|(a, b)| a * b).sum();
    let smooth = smoothness * squared_steps(xi);
    Ok((feature + smooth, feature, smooth))
}

/// Plan from `start` to `goal` with `n_waypoints` waypoints, seeded by `seed`
/// (same shape and endpoints; interior waypoints outside the joint limits are
/// clamped into them) or by the straight joint-space line.
pub fn plan(
    fs: &FeatureSet,
    theta: &[f64],
    start: &[f64],
    goal: &[f64],
    n_waypoints: usize,
    seed: Option<&Trajectory>,
    opts: &PlannerOptions,
) -> Result<Plan> {
    check_theta(fs, theta)?;
    let robot = fs.robot();
    let dof = robot.dof();
    for (arg, q) in [("start", start), ("goal", goal)] {
        check_len(arg, q, dof)?;
        check_finite(arg, q)?;
        for (j, (&v, &(lo, hi))) in q.iter().zip(robot.joint_limits()).enumerate() {
            if !(lo <= v && v <= hi) {
                return Err(Error::Value {
                    arg,
                    problem: format!(
                        "joint {j} ('{}') = {v} is outside its limits [{lo}, {hi}]",
                        robot.joint_names()[j]
                    ),
                });
            }
        }
    }
    if n_waypoints < 3 {
        return Err(Error::Value {
            arg: "n_waypoints",
            problem: format!(
                "at least 3 waypoints are needed (start, goal and one to move), got {n_waypoints}"
            ),
        });
    }
    validate_options(opts)?;
    let xi = match seed {
        None => Trajectory::straight_line(start, goal, n_waypoints)?,
        Some(s) => {
            check_seed(s, start, goal, n_waypoints, dof)?;
            let mut s = s.clone();
            for t in 1..n_waypoints - 1 {
                robot.clamp_to_limits(s.waypoint_mut(t));
            }
            s
        }
    };
    let mut problem = Problem::new(fs, theta, n_waypoints, opts);
    problem.run(xi, opts)
}

fn check_theta(fs: &FeatureSet, theta: &[f64]) -> Result<()> {
    check_len("theta", theta, fs.len())?;
    check_finite("theta", theta)
}

fn check_seed(s: &Trajectory, start: &[f64], goal: &[f64], n_waypoints: usize, dof: usize) -> Result<()> {
    if s.dof() != dof || s.n_waypoints() != n_waypoints {
        return Err(Error::Shape {
            arg: "seed",
            expected: format!("({n_waypoints}, {dof}) (n_waypoints, one column per joint)"),
            got: format!("({}, {})", s.n_waypoints(), s.dof()),
        });
    }
    for (name, t, q) in [("start", 0, start), ("goal", n_waypoints - 1, goal)] {
        let w = s.waypoint(t);
        if let Some(j) = (0..dof).find(|&j| (w[j] - q[j]).abs() > 1e-9 * (1.0 + q[j].abs())) {
            return Err(Error::Value {
                arg: "seed",
                problem: format!(
                    "waypoint {t} must be the {name} configuration: joint {j} is {} instead of {}",
                    w[j], q[j]
                ),
            });
        }
    }
    Ok(())
}

fn validate_options(opts: &PlannerOptions) -> Result<()> {
    let positive = |arg: &'static str, v: f64| {
        if v.is_finite() && v > 0.0 {
            Ok(())
        } else {
            Err(Error::Value {
                arg,
                problem: format!("must be positive and finite, got {v}"),
            })
        }
    };
    positive("smoothness", opts.smoothness)?;
    positive("trust_radius", opts.trust_radius)?;
    positive("min_trust_radius", opts.min_trust_radius)?;
    positive("tolerance", opts.tolerance)?;
    if opts.max_iterations == 0 {
        return Err(Error::Value {
            arg: "max_iterations",
            problem: "must be at least 1".into(),
        });
    }
    if opts.min_trust_radius > opts.trust_radius {
        return Err(Error::Value {
            arg: "min_trust_radius",
            problem: format!(
                "must not exceed trust_radius ({}), got {}",
                opts.trust_radius, opts.min_trust_radius
            ),
        });
    }
    Ok(())
}

/// sum_t ||q_{t+1} - q_t||^2.
fn squared_steps(xi: &Trajectory) -> f64 {
    (0..xi.n_waypoints() - 1)
        .map(|t| {
            xi.waypoint(t)
                .iter()
                .zip(xi.waypoint(t + 1))
                .map(|(a, b)| (b - a) * (b - a))
                .sum::<f64>()
        })
        .sum()
}

/// Forward-difference step for the curvature of the feature term.
const CURVATURE_STEP: f64 = 1e-6;
/// The trust box used when asking whether any progress is possible at all.
const UNBOUNDED_RADIUS: f64 = 1e3;

/// A symmetric block-tridiagonal matrix over the interior waypoints: `diag[i]`
/// is block (i, i), `off[i]` block (i, i + 1) (its transpose is (i + 1, i)).
struct BlockTridiagonal {
    diag: Vec<DMatrix<f64>>,
    off: Vec<DMatrix<f64>>,
}

impl BlockTridiagonal {
    /// Positive definite, by block Cholesky: S_0 = D_0, S_{i+1} = D_{i+1} - E_i^T S_i^-1 E_i.
    fn is_positive_definite(&self) -> bool {
        let mut s = self.diag[0].clone();
        for i in 0..self.diag.len() {
            let Some(chol) = std::mem::replace(&mut s, DMatrix::zeros(0, 0)).cholesky() else {
                return false;
            };
            if i + 1 < self.diag.len() {
                let x = chol.solve(&self.off[i]);
                s = &self.diag[i + 1] - self.off[i].transpose() * x;
            }
        }
        true
    }

    /// out = M v.
    fn mul(&self, v: &[f64], out: &mut [f64]) {
        let dof = self.diag[0].nrows();
        let block = |i: usize| DVector::from_column_slice(&v[i * dof..(i + 1) * dof]);
        for i in 0..self.diag.len() {
            let mut y = &self.diag[i] * block(i);
            if i + 1 < self.diag.len() {
                y += &self.off[i] * block(i + 1);
            }
            if i > 0 {
                y += self.off[i - 1].tr_mul(&block(i - 1));
            }
            out[i * dof..(i + 1) * dof].copy_from_slice(y.as_slice());
        }
    }

    /// The upper triangle as CSC. With `dense_off` false the off-diagonal
    /// blocks are known to be diagonal and only their diagonals are stored.
    fn upper_csc(&self, dense_off: bool) -> CscMatrix<f64> {
        let dof = self.diag[0].nrows();
        let n = dof * self.diag.len();
        let mut colptr = Vec::with_capacity(n + 1);
        let mut rowval = Vec::new();
        let mut nzval = Vec::new();
        colptr.push(0);
        for i in 0..self.diag.len() {
            for j in 0..dof {
                if i > 0 {
                    let e = &self.off[i - 1];
                    if dense_off {
                        for r in 0..dof {
                            rowval.push((i - 1) * dof + r);
                            nzval.push(e[(r, j)]);
                        }
                    } else {
                        rowval.push((i - 1) * dof + j);
                        nzval.push(e[(j, j)]);
                    }
                }
                for r in 0..=j {
                    rowval.push(i * dof + r);
                    nzval.push(self.diag[i][(r, j)]);
                }
                colptr.push(rowval.len());
            }
        }
        CscMatrix::new(n, n, colptr, rowval, nzval)
    }
}

/// The nearest positive semidefinite matrix (negative eigenvalues zeroed).
fn psd_part(h: &DMatrix<f64>) -> DMatrix<f64> {
    let eig = SymmetricEigen::new(h.clone());
    if eig.eigenvalues.iter().all(|&l| l >= 0.0) {
        return h.clone();
    }
    let l = eig.eigenvalues.map(|l| l.max(0.0));
    &eig.eigenvectors * DMatrix::from_diagonal(&l) * eig.eigenvectors.transpose()
}

/// The state of one solve: buffers reused across iterations.
struct Problem<'a> {
    fs: &'a FeatureSet,
    n_waypoints: usize,
    dof: usize,
    w_s: f64,
    limits: Vec<(f64, f64)>,
    /// Features with a non-zero weight, and those weights.
    active: Vec<usize>,
    theta: Vec<f64>,
    /// Positions in `active` of the per-waypoint and of the segment features.
    per_waypoint: Vec<usize>,
    segment: Vec<usize>,
    ws: Workspace,
    settings: DefaultSettings<f64>,
    // Scratch for the curvature.
    scratch_phi: Vec<f64>,
    grad_a: Vec<f64>,
    grad_b: Vec<f64>,
}

/// Cost, Phi and Jacobian at one trajectory.
struct Point {
    xi: Trajectory,
    phi: Vec<f64>,
    jac: DMatrix<f64>,
    feature: f64,
    smooth: f64,
}

impl Point {
    fn cost(&self) -> f64 {
        self.feature + self.smooth
    }
}

/// The convex model around a point: gradient and Hessian of the cost with
/// respect to the interior waypoints.
struct Model {
    grad: Vec<f64>,
    hess: BlockTridiagonal,
    dense_off: bool,
}

impl<'a> Problem<'a> {
    fn new(fs: &'a FeatureSet, theta: &[f64], n_waypoints: usize, opts: &PlannerOptions) -> Self {
        let active: Vec<usize> = (0..fs.len()).filter(|&i| theta[i] != 0.0).collect();
        let is_segment = |k: &usize| fs.features()[active[*k]].is_segment();
        let per_waypoint = (0..active.len()).filter(|k| !is_segment(k)).collect();
        let segment = (0..active.len()).filter(is_segment).collect();
        let m = active.len();
        let dof = fs.robot().dof();
        let settings = DefaultSettingsBuilder::default()
            .verbose(false)
            .build()
            .expect("default Clarabel settings are valid");
        Self {
            fs,
            n_waypoints,
            dof,
            w_s: opts.smoothness,
            limits: fs.robot().joint_limits().to_vec(),
            theta: active.iter().map(|&i| theta[i]).collect(),
            active,
            per_waypoint,
            segment,
            ws: fs.new_workspace(),
            settings,
            scratch_phi: vec![0.0; m],
            grad_a: vec![0.0; m * dof],
            grad_b: vec![0.0; m * dof],
        }
    }

    fn n_interior(&self) -> usize {
        self.n_waypoints - 2
    }

    fn point(&self, xi: Trajectory) -> Point {
        let m = self.active.len();
        Point {
            phi: vec![0.0; m],
            jac: DMatrix::zeros(m, xi.as_slice().len()),
            xi,
            feature: 0.0,
            smooth: 0.0,
        }
    }

    /// Fill in the cost, Phi and Jacobian of `p.xi`.
    fn evaluate(&mut self, p: &mut Point) -> Result<()> {
        self.fs
            .phi_subset_into(&p.xi, &self.active, &mut self.ws, &mut p.phi, Some(&mut p.jac))?;
        p.feature = self.theta.iter().zip(&p.phi).map(|(a, b)| a * b).sum();
        p.smooth = self.w_s * squared_steps(&p.xi);
        Ok(())
    }

    /// theta^T d phi / d q at one configuration, per-waypoint features only.
    fn waypoint_gradient(&mut self, q: &[f64], out: &mut [f64]) {
        let sub: Vec<usize> = self.per_waypoint.iter().map(|&k| self.active[k]).collect();
        let grad = &mut self.grad_a[..sub.len() * self.dof];
        self.fs
            .add_waypoint(q, &sub, &mut self.ws, &mut self.scratch_phi, Some(grad));
        out.fill(0.0);
        for (r, &k) in self.per_waypoint.iter().enumerate() {
            for (j, o) in out.iter_mut().enumerate() {
                *o += self.theta[k] * grad[r * self.dof + j];
            }
        }
    }

    /// theta^T d phi / d (qa, qb) for one pair, segment features only.
    fn segment_gradient(&mut self, qa: &[f64], qb: &[f64], out: &mut [f64]) {
        let dof = self.dof;
        let sub: Vec<usize> = self.segment.iter().map(|&k| self.active[k]).collect();
        let n = sub.len() * dof;
        self.fs.add_segment(
            qa,
            qb,
            &sub,
            &mut self.scratch_phi,
            Some((&mut self.grad_a[..n], &mut self.grad_b[..n])),
        );
        out.fill(0.0);
        for (r, &k) in self.segment.iter().enumerate() {
            for j in 0..dof {
                out[j] += self.theta[k] * self.grad_a[r * dof + j];
                out[dof + j] += self.theta[k] * self.grad_b[r * dof + j];
            }
        }
    }

    /// Symmetrised forward-difference Hessian of theta^T phi at each interior
    /// waypoint (per-waypoint features) and of each pair (segment features,
    /// restricted to the interior waypoints of the pair).
    fn feature_hessians(&mut self, xi: &Trajectory) -> (Vec<DMatrix<f64>>, Vec<DMatrix<f64>>) {
        let dof = self.dof;
        let h = CURVATURE_STEP;
        let mut per = Vec::new();
        if !self.per_waypoint.is_empty() {
            let (mut g0, mut g1) = (vec![0.0; dof], vec![0.0; dof]);
            for t in 1..self.n_waypoints - 1 {
                let mut q = xi.waypoint(t).to_vec();
                self.waypoint_gradient(&q, &mut g0);
                let mut hess = DMatrix::zeros(dof, dof);
                for j in 0..dof {
                    let v = q[j];
                    q[j] = v + h;
                    self.waypoint_gradient(&q, &mut g1);
                    q[j] = v;
                    for i in 0..dof {
                        hess[(i, j)] = (g1[i] - g0[i]) / h;
                    }
                }
                per.push((&hess + hess.transpose()) * 0.5);
            }
        }
        let mut seg = Vec::new();
        if !self.segment.is_empty() {
            let (mut g0, mut g1) = (vec![0.0; 2 * dof], vec![0.0; 2 * dof]);
            for t in 0..self.n_waypoints - 1 {
                let mut pair = [xi.waypoint(t), xi.waypoint(t + 1)].concat();
                self.segment_gradient(&pair[..dof], &pair[dof..], &mut g0);
                let mut hess = DMatrix::zeros(2 * dof, 2 * dof);
                for j in 0..2 * dof {
                    let v = pair[j];
                    pair[j] = v + h;
                    self.segment_gradient(&pair[..dof], &pair[dof..], &mut g1);
                    pair[j] = v;
                    for i in 0..2 * dof {
                        hess[(i, j)] = (g1[i] - g0[i]) / h;
                    }
                }
                let hess = (&hess + hess.transpose()) * 0.5;
                // Only the coordinates of interior waypoints are variables.
                let first = if t == 0 { dof } else { 0 };
                let last = if t + 1 == self.n_waypoints - 1 {
                    dof
                } else {
                    2 * dof
                };
                seg.push(
                    hess.view((first, first), (last - first, last - first))
                        .into_owned(),
                );
            }
        }
        (per, seg)
    }

    /// The smoothness Hessian plus the feature curvature blocks (each projected
    /// onto the PSD cone when `project`).
    fn assemble(&self, per: &[DMatrix<f64>], seg: &[DMatrix<f64>], project: bool) -> BlockTridiagonal {
        let dof = self.dof;
        let ni = self.n_interior();
        let eye = DMatrix::<f64>::identity(dof, dof);
        let mut diag = vec![&eye * (4.0 * self.w_s); ni];
        let mut off = vec![&eye * (-2.0 * self.w_s); ni.saturating_sub(1)];
        let fix = |m: &DMatrix<f64>| if project { psd_part(m) } else { m.clone() };
        for (i, h) in per.iter().enumerate() {
            diag[i] += fix(h);
        }
        for (t, h) in seg.iter().enumerate() {
            let h = fix(h);
            let a_inner = t >= 1;
            let b_inner = t + 1 <= ni;
            match (a_inner, b_inner) {
                (true, true) => {
                    diag[t - 1] += h.view((0, 0), (dof, dof));
                    diag[t] += h.view((dof, dof), (dof, dof));
                    off[t - 1] += h.view((0, dof), (dof, dof));
                }
                (false, true) => diag[t] += &h,
                (true, false) => diag[t - 1] += &h,
                (false, false) => {}
            }
        }
        BlockTridiagonal { diag, off }
    }

    fn model(&mut self, p: &Point, curvature: bool) -> Model {
        let dof = self.dof;
        let n = self.n_interior() * dof;
        let x = p.xi.as_slice();
        let mut grad = vec![0.0; n];
        for (c, g) in grad.iter_mut().enumerate() {
            let col = dof + c;
            let feat: f64 = (0..self.active.len())
                .map(|k| self.theta[k] * p.jac[(k, col)])
                .sum();
            let smooth = 2.0 * self.w_s * (2.0 * x[col] - x[col - dof] - x[col + dof]);
            *g = feat + smooth;
        }
        let (per, seg) = if curvature {
            self.feature_hessians(&p.xi)
        } else {
            (Vec::new(), Vec::new())
        };
        let mut hess = self.assemble(&per, &seg, false);
        if curvature && !hess.is_positive_definite() {
            hess = self.assemble(&per, &seg, true);
        }
        Model {
            grad,
            hess,
            dense_off: !seg.is_empty(),
        }
    }

    /// Bounds on the step d: joint limits of x + d intersected with |d| <= delta.
    /// Also says, per variable, whether its upper / lower bound is the trust region's.
    fn step_bounds(&self, x: &[f64], delta: f64) -> (Vec<f64>, Vec<f64>, Vec<(bool, bool)>) {
        let dof = self.dof;
        let n = x.len();
        let (mut lo, mut hi, mut by_trust) = (vec![0.0; n], vec![0.0; n], vec![(false, false); n]);
        for c in 0..n {
            let (ql, qh) = self.limits[c % dof];
            let (room_lo, room_hi) = (ql - x[c], qh - x[c]);
            lo[c] = room_lo.max(-delta);
            hi[c] = room_hi.min(delta);
            by_trust[c] = (-delta > room_lo, delta < room_hi);
        }
        (lo, hi, by_trust)
    }

    /// argmin g^T d + 1/2 d^T B d over lo <= d <= hi, by Clarabel.
    fn solve_qp(&self, model: &Model, lo: &[f64], hi: &[f64]) -> Option<Vec<f64>> {
        let n = model.grad.len();
        let p = model.hess.upper_csc(model.dense_off);
        // [I; -I] d + s = [hi; -lo], s >= 0.
        let colptr: Vec<usize> = (0..=n).map(|c| 2 * c).collect();
        let rowval: Vec<usize> = (0..n).flat_map(|c| [c, n + c]).collect();
        let nzval: Vec<f64> = (0..n).flat_map(|_| [1.0, -1.0]).collect();
        let a = CscMatrix::new(2 * n, n, colptr, rowval, nzval);
        let b: Vec<f64> = hi.iter().copied().chain(lo.iter().map(|v| -v)).collect();
        let cones = [NonnegativeConeT(2 * n)];
        let mut solver = DefaultSolver::new(&p, &model.grad, &a, &b, &cones, self.settings.clone()).ok()?;
        solver.solve();
        match solver.solution.status {
            SolverStatus::Solved | SolverStatus::AlmostSolved => {
                let mut d = solver.solution.x.clone();
                // Interior-point solutions can sit a hair outside their bounds.
                for ((v, l), h) in d.iter_mut().zip(lo).zip(hi) {
                    *v = v.clamp(*l, *h);
                }
                d.iter().all(|v| v.is_finite()).then_some(d)
            }
            _ => None,
        }
    }

    /// -(g^T d + 1/2 d^T B d): the improvement the model promises.
    fn predicted(model: &Model, d: &[f64]) -> f64 {
        let mut bd = vec![0.0; d.len()];
        model.hess.mul(d, &mut bd);
        let lin: f64 = model.grad.iter().zip(d).map(|(g, v)| g * v).sum();
        let quad: f64 = bd.iter().zip(d).map(|(b, v)| b * v).sum();
        -(lin + 0.5 * quad)
    }

    fn run(&mut self, xi: Trajectory, opts: &PlannerOptions) -> Result<Plan> {
        let dof = self.dof;
        let n = self.n_interior() * dof;
        let interior = dof..dof + n;
        let mut cand = self.point(xi.clone());
        let mut cur = self.point(xi);
        self.evaluate(&mut cur)?;
        let mut model = self.model(&cur, opts.feature_curvature);
        let mut delta = opts.trust_radius;
        let mut iterations = 0;
        let status = loop {
            if iterations >= opts.max_iterations {
                break PlanStatus::MaxIterations;
            }
            let x = &cur.xi.as_slice()[interior.clone()];
            let (lo, hi, by_trust) = self.step_bounds(x, delta);
            let Some(d) = self.solve_qp(&model, &lo, &hi) else {
                break PlanStatus::Failed;
            };
            iterations += 1;
            let limited = d.iter().zip(&by_trust).any(|(v, &(tl, th))| {
                (th && *v >= delta * (1.0 - 1e-5)) || (tl && *v <= -delta * (1.0 - 1e-5))
            });
            let pred = Self::predicted(&model, &d);
            let threshold = opts.tolerance * cur.cost().abs().max(1e-3);
            cand.xi.as_mut_slice().copy_from_slice(cur.xi.as_slice());
            for (v, s) in cand.xi.as_mut_slice()[interior.clone()].iter_mut().zip(&d) {
                *v += s;
            }
            self.evaluate(&mut cand)?;
            let actual = cur.cost() - cand.cost();
            if !limited && pred <= threshold {
                if actual > 0.0 {
                    std::mem::swap(&mut cur, &mut cand);
                }
                break PlanStatus::Converged;
            }
            let ratio = if pred > 0.0 {
                actual / pred
            } else {
                f64::NEG_INFINITY
            };
            if ratio > 0.1 {
                std::mem::swap(&mut cur, &mut cand);
                model = self.model(&cur, opts.feature_curvature);
                if ratio > 0.75 {
                    delta = (1.5 * delta).min(opts.trust_radius);
                }
            } else {
                delta *= 0.5;
                if delta < opts.min_trust_radius {
                    // Is any progress possible at all? Minimise the model over
                    // the joint limits alone.
                    let x = &cur.xi.as_slice()[interior.clone()];
                    let (lo, hi, _) = self.step_bounds(x, UNBOUNDED_RADIUS);
                    break match self.solve_qp(&model, &lo, &hi) {
                        None => PlanStatus::Failed,
                        Some(d) if Self::predicted(&model, &d) <= threshold => PlanStatus::Converged,
                        Some(_) => PlanStatus::Stalled,
                    };
                }
            }
        };
        Ok(Plan {
            cost: cur.cost(),
            feature_cost: cur.feature,
            smoothness_cost: cur.smooth,
            xi: cur.xi,
            status,
            iterations,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::Feature;
    use crate::test_support::{panda, PANDA_HOME};

    fn goal() -> [f64; 7] {
        let mut g = PANDA_HOME;
        g[0] += 1.0;
        g[1] += 0.3;
        g
    }

    /// A Panda turning across the table past a laptop and a vase placed a few
    /// centimetres off the end-effector path of the straight line.
    fn scene() -> FeatureSet {
        let robot = panda();
        let line = Trajectory::straight_line(&PANDA_HOME, &goal(), 20).unwrap();
        let p = robot.ee_pose(line.waypoint(8)).unwrap().translation.vector;
        let r = robot.ee_pose(line.waypoint(14)).unwrap().translation.vector;
        FeatureSet::new(
            robot,
            vec![
                Feature::proximity("laptop", "laptop", 0.15, false),
                Feature::proximity("vase", "vase", 0.15, false),
                Feature::efficiency("efficiency", 1.0),
            ],
            vec![
                ("laptop".into(), [p.x + 0.05, p.y - 0.05, p.z - 0.05]),
                ("vase".into(), [r.x - 0.04, r.y + 0.06, r.z]),
            ],
        )
        .unwrap()
    }

    #[test]
    fn explore() {
        let fs = scene();
        for curv in [true, false] {
            for theta in [[1.0, 0.5, 0.0], [1.0, 0.5, 2.0], [-1.0, 0.0, 0.0]] {
                let opts = PlannerOptions { feature_curvature: curv, ..Default::default() };
                let t0 = std::time::Instant::now();
                let p = plan(&fs, &theta, &PANDA_HOME, &goal(), 20, None, &opts).unwrap();
                let cold = t0.elapsed();
                let mut th2 = theta;
                th2[0] *= 1.1;
                let t0 = std::time::Instant::now();
                let w = plan(&fs, &th2, &PANDA_HOME, &goal(), 20, Some(&p.xi), &opts).unwrap();
                let warm = t0.elapsed();
                eprintln!(
                    "curv {curv} theta {theta:?}: cold {:?} it {} cost {:.8} ({:?}); warm {:?} it {} ({:?})",
                    p.status, p.iterations, p.cost, cold, w.status, w.iterations, warm
                );
            }
        }
    }
}
