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
//! Variables the interior-point solution leaves within 1e-6 rad of a joint
//! limit are put exactly on it, so waypoints never leave the limits.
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
//!   deliver (a kink, e.g. a feature clamped to [0, 1]) and the plan is `Stalled`.
//! * `MaxIterations` (iteration limit) and `Failed` (the QP solver failed)
//!   return the best trajectory found, which is never worse than the seed.
//!
//! With a `CollisionScene` (`plan_with_collisions`), as in TrajOpt, every link
//! sphere keeps `margin` from every obstacle at each interior waypoint and at
//! the midpoint of each segment, and the joint limits are pulled in by
//! `joint_margin`. The distance of a link to an obstacle is that of its
//! closest sphere (as TrajOpt takes one distance per link and object). Each
//! QP carries these distances linearised at x_k where they are below
//! `margin + ACTIVE_DISTANCE`, as l1 penalties with slacks
//! (min ... + mu sum s, d + grad d . step + s >= margin, s >= 0), so a QP is
//! feasible even from a seed in collision; steps are judged on the exact
//! merit cost + mu * sum over points, links and obstacles of
//! max(0, margin - d). When the
//! SQP stops with a violation above `COLLISION_TOLERANCE`, mu grows tenfold
//! (up to `MU_MAX`) and the SQP goes on; if even that leaves a violation the
//! plan is `Infeasible` and comes with its clearance (never silently).

use crate::collision::CollisionScene;
use crate::error::{check_finite, check_len, check_positive, Error, Num, Result};
use crate::features::{FeatureSet, Workspace};
use crate::interrupt;
use crate::kinematics::{Frames, Robot};
use crate::limits::{at_most, check_magnitude, MAX_ITERATIONS};
use crate::trajectory::Trajectory;
use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSettingsBuilder, DefaultSolver, IPSolver, NonnegativeConeT, SolverStatus,
};
use nalgebra::{DMatrix, DVector, DVectorView, DVectorViewMut, SymmetricEigen};
use std::borrow::Cow;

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
    /// A collision constraint could not be met (the plan's `min_distance` is
    /// below the margin); the trajectory is the best compromise found.
    Infeasible,
}

impl PlanStatus {
    pub fn as_str(&self) -> &'static str {
        match self {
            PlanStatus::Converged => "converged",
            PlanStatus::MaxIterations => "max_iterations",
            PlanStatus::Stalled => "stalled",
            PlanStatus::Failed => "failed",
            PlanStatus::Infeasible => "infeasible",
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
    /// With a collision scene: the smallest model distance between a link
    /// sphere and an obstacle over the waypoints (start and goal included)
    /// and the segment midpoints (None without one, or without obstacles).
    pub min_distance: Option<f64>,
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
    check_magnitude("smoothness", &[smoothness])?;
    if !(smoothness.is_finite() && smoothness >= 0.0) {
        return Err(Error::Value {
            arg: "smoothness",
            problem: format!("must be non-negative and finite, got {}", Num(smoothness)),
        });
    }
    let phi = fs.phi(xi)?;
    let feature: f64 = theta.iter().zip(&phi).map(|(a, b)| a * b).sum();
    let smooth = smoothness * squared_steps(xi);
    Ok((feature + smooth, feature, smooth))
}

/// Plan from `start` to `goal` with `n_waypoints` waypoints, seeded by `seed`
/// (same shape; endpoints equal to `start` and `goal` to a relative 1e-9, and
/// replaced by them exactly; interior waypoints outside the joint limits are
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
    plan_with_collisions(fs, theta, start, goal, n_waypoints, seed, opts, None)
}

/// `plan`, keeping the arm `collision.margin()` away from the scene's
/// obstacles and `collision.joint_margin()` inside its joint limits (see the
/// module doc).
#[allow(clippy::too_many_arguments)]
pub fn plan_with_collisions(
    fs: &FeatureSet,
    theta: &[f64],
    start: &[f64],
    goal: &[f64],
    n_waypoints: usize,
    seed: Option<&Trajectory>,
    opts: &PlannerOptions,
    collision: Option<&CollisionScene>,
) -> Result<Plan> {
    check_theta(fs, theta)?;
    if let Some(c) = collision {
        c.check_robot(fs.robot())?;
    }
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
    let mut xi = match seed {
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
    // Exactly the given endpoints (the line's a + 1 * (b - a) can be 1 ulp off b).
    xi.waypoint_mut(0).copy_from_slice(start);
    xi.waypoint_mut(n_waypoints - 1).copy_from_slice(goal);
    let mut problem = Problem::new(fs, theta, n_waypoints, opts);
    if let Some(c) = collision {
        problem.limits = c.joint_limits(robot);
        for t in 1..n_waypoints - 1 {
            for (v, &(lo, hi)) in xi.waypoint_mut(t).iter_mut().zip(&problem.limits) {
                *v = v.clamp(lo, hi);
            }
        }
        problem.collide = Some(Collide::new(c, fs.robot(), n_waypoints));
    }
    let plan = problem.run(xi, opts)?;
    interrupt::check()?;
    Ok(plan)
}

fn check_theta(fs: &FeatureSet, theta: &[f64]) -> Result<()> {
    check_len("theta", theta, fs.len())?;
    check_magnitude("theta", theta)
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
    check_positive("smoothness", opts.smoothness)?;
    check_magnitude("smoothness", &[opts.smoothness])?;
    at_most("max_iterations", opts.max_iterations, MAX_ITERATIONS)?;
    check_positive("trust_radius", opts.trust_radius)?;
    check_positive("min_trust_radius", opts.min_trust_radius)?;
    check_positive("tolerance", opts.tolerance)?;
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
/// Distance (rad) within which a QP solution counts as on a joint limit and
/// is put exactly on it.
const LIMIT_SNAP: f64 = 1e-6;
/// The trust box used when asking whether any progress is possible at all.
const UNBOUNDED_RADIUS: f64 = 1e3;

/// Link-obstacle distances below margin + this (m) are linearised into each
/// QP; a step that brings a farther one inside the margin is rejected by the
/// exact merit, which counts them all. Chosen for speed, not accuracy: 0.1 m
/// gave 380 rows in the first QP of the benchmark's attracted replan, 0.03 m
/// gives 38, ending at the same clearance (20.0 mm).
const ACTIVE_DISTANCE: f64 = 0.03;
/// The largest collision violation (m) a plan may keep and still meet its
/// constraints.
pub const COLLISION_TOLERANCE: f64 = 1e-4;
/// First and largest l1 penalty weight mu (cost per metre of violation).
const MU_START: f64 = 10.0;
const MU_MAX: f64 = 1e5;

/// One linearised distance: value at x_k and gradient in the joint space of
/// the (at most two) interior waypoints its configuration mixes.
struct Row {
    value: f64,
    grad: Vec<f64>,
    /// (interior waypoint index, weight): the configuration is
    /// sum weight * q, the midpoint of a segment or a waypoint.
    parts: Vec<(usize, f64)>,
}

/// The collision side of a solve.
struct Collide<'a> {
    scene: &'a CollisionScene,
    robot: &'a Robot,
    mu: f64,
    frames: Frames,
    q: Vec<f64>,
    d: Vec<f64>,
    /// Where distances are taken: (a, b) is the midpoint of waypoints a and
    /// b (a == b: the waypoint itself). Every waypoint and every segment; the
    /// fixed endpoints only count towards the plan's clearance.
    points: Vec<(usize, usize)>,
    rows: Vec<Row>,
    /// Per (capsule, obstacle): the closest sphere's pair index and distance.
    closest: Vec<(usize, f64)>,
    sphere_capsule: Vec<usize>,
}

impl<'a> Collide<'a> {
    fn new(scene: &'a CollisionScene, robot: &'a Robot, n_waypoints: usize) -> Self {
        let points = (0..n_waypoints)
            .map(|t| (t, t))
            .chain((0..n_waypoints - 1).map(|t| (t, t + 1)))
            .collect();
        Self {
            scene,
            robot,
            mu: MU_START,
            frames: robot.new_frames(),
            q: vec![0.0; robot.dof()],
            d: vec![0.0; scene.n_pairs()],
            points,
            rows: Vec::new(),
            closest: vec![(0, f64::INFINITY); scene.capsules().len() * scene.obstacles().len()],
            sphere_capsule: scene.sphere_capsules(),
        }
    }

    /// `self.closest` from the pair distances in `self.d`.
    fn reduce(&mut self) {
        let no = self.scene.obstacles().len();
        self.closest.fill((0, f64::INFINITY));
        for (s, &c) in self.sphere_capsule.iter().enumerate() {
            for k in 0..no {
                let r = s * no + k;
                let slot = &mut self.closest[c * no + k];
                if self.d[r] < slot.1 {
                    *slot = (r, self.d[r]);
                }
            }
        }
    }

    fn forward(&mut self, xi: &Trajectory, (a, b): (usize, usize)) {
        let (qa, qb) = (xi.waypoint(a), xi.waypoint(b));
        for (v, (x, y)) in self.q.iter_mut().zip(qa.iter().zip(qb)) {
            *v = if a == b { *x } else { 0.5 * (x + y) };
        }
        self.robot.forward(&self.q, &mut self.frames);
    }

    /// (sum over points and pairs of max(0, margin - d), smallest d, smallest
    /// d where a variable moves it: not at the fixed start and goal).
    fn violation(&mut self, xi: &Trajectory) -> (f64, f64, f64) {
        let m = self.scene.margin();
        let last = xi.n_waypoints() - 1;
        let (mut sum, mut least, mut free) = (0.0, f64::INFINITY, f64::INFINITY);
        for k in 0..self.points.len() {
            let (a, b) = self.points[k];
            let fixed = a == b && (a == 0 || a == last);
            self.forward(xi, (a, b));
            self.scene
                .distances_into(self.robot, &self.frames, &mut self.d, None);
            self.reduce();
            for &(_, v) in &self.closest {
                sum += (m - v).max(0.0);
                least = least.min(v);
                if !fixed {
                    free = free.min(v);
                }
            }
        }
        (sum, least, free)
    }

    /// The rows of the pairs within margin + ACTIVE_DISTANCE at xi.
    fn linearise(&mut self, xi: &Trajectory) {
        let dof = self.robot.dof();
        let n = xi.n_waypoints();
        let reach = self.scene.margin() + ACTIVE_DISTANCE;
        self.rows.clear();
        for k in 0..self.points.len() {
            let (a, b) = self.points[k];
            let parts: Vec<(usize, f64)> = if a == b {
                vec![(a, 1.0)]
            } else {
                vec![(a, 0.5), (b, 0.5)]
            }
            .into_iter()
            .filter(|&(w, _)| 0 < w && w < n - 1)
            .map(|(w, f)| (w - 1, f))
            .collect();
            if parts.is_empty() {
                continue;
            }
            self.forward(xi, (a, b));
            self.scene
                .distances_into(self.robot, &self.frames, &mut self.d, None);
            self.reduce();
            // Gradients of the active closest pairs only.
            for &(r, v) in &self.closest {
                if v < reach {
                    let mut grad = vec![0.0; dof];
                    self.scene.pair_gradient(self.robot, &self.frames, r, &mut grad);
                    self.rows.push(Row {
                        value: v,
                        grad,
                        parts: parts.clone(),
                    });
                }
            }
        }
    }

    /// grad d . step for one row.
    fn linear(&self, row: &Row, step: &[f64]) -> f64 {
        let dof = self.robot.dof();
        row.parts
            .iter()
            .map(|&(w, f)| {
                f * row
                    .grad
                    .iter()
                    .zip(&step[w * dof..(w + 1) * dof])
                    .map(|(g, s)| g * s)
                    .sum::<f64>()
            })
            .sum()
    }

    /// mu * (linearised violation now - after `step`).
    fn predicted_gain(&self, step: &[f64]) -> f64 {
        let m = self.scene.margin();
        let gain: f64 = self
            .rows
            .iter()
            .map(|r| (m - r.value).max(0.0) - (m - r.value - self.linear(r, step)).max(0.0))
            .sum();
        self.mu * gain
    }
}

/// A symmetric block-tridiagonal matrix over the interior waypoints: `diag[i]`
/// is block (i, i), `off[i]` block (i, i + 1) (its transpose is (i + 1, i)).
struct BlockTridiagonal {
    diag: Vec<DMatrix<f64>>,
    off: Vec<DMatrix<f64>>,
}

impl BlockTridiagonal {
    /// Positive definite, by block Cholesky: S_0 = D_0, S_{i+1} = D_{i+1} - E_i^T S_i^-1 E_i.
    /// `scratch` holds four dof x dof matrices (S, X, E^T and E^T X), reused:
    /// the factorisation works in S's storage and hands it back. E^T X is the
    /// same gemm as `E.transpose() * X` (so the same rounding).
    fn is_positive_definite(&self, scratch: &mut [DMatrix<f64>; 4]) -> bool {
        let [s, x, et, ex] = scratch;
        s.copy_from(&self.diag[0]);
        for i in 0..self.diag.len() {
            let Some(chol) = std::mem::replace(s, DMatrix::zeros(0, 0)).cholesky() else {
                // S's storage went with the failed factorisation.
                *s = DMatrix::zeros(self.diag[0].nrows(), self.diag[0].ncols());
                return false;
            };
            if i + 1 < self.diag.len() {
                x.copy_from(&self.off[i]);
                chol.solve_mut(x);
                self.off[i].transpose_to(et);
                ex.gemm(1.0, et, x, 0.0);
                *s = chol.unpack_dirty();
                s.copy_from(&self.diag[i + 1]);
                *s -= &*ex;
            } else {
                *s = chol.unpack_dirty();
            }
        }
        true
    }

    /// out = M v, with `tmp` (dof values) as scratch. The same products and
    /// sums, in the same order, as `D v_i + E v_(i+1) + E^T v_(i-1)` on owned vectors.
    fn mul(&self, v: &[f64], out: &mut [f64], tmp: &mut DVector<f64>) {
        let dof = self.diag[0].nrows();
        let block = |i: usize| DVectorView::from_slice(&v[i * dof..(i + 1) * dof], dof);
        for i in 0..self.diag.len() {
            let mut y = DVectorViewMut::from_slice(&mut out[i * dof..(i + 1) * dof], dof);
            y.gemv(1.0, &self.diag[i], &block(i), 0.0);
            if i + 1 < self.diag.len() {
                tmp.gemv(1.0, &self.off[i], &block(i + 1), 0.0);
                y += &*tmp;
            }
            if i > 0 {
                tmp.gemv_tr(1.0, &self.off[i - 1], &block(i - 1), 0.0);
                y += &*tmp;
            }
        }
    }

    /// The upper triangle as CSC. With `dense_off` false the off-diagonal
    /// blocks are known to be diagonal and only their diagonals are stored.
    /// Written into `out`, whose vectors keep their capacity from call to call.
    fn upper_csc_into(&self, dense_off: bool, out: &mut CscMatrix<f64>) {
        let dof = self.diag[0].nrows();
        let n = dof * self.diag.len();
        (out.m, out.n) = (n, n);
        let CscMatrix {
            colptr,
            rowval,
            nzval,
            ..
        } = out;
        colptr.clear();
        rowval.clear();
        nzval.clear();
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
    /// The per-waypoint and the segment features among them, with their weights.
    per_waypoint: (Vec<usize>, Vec<f64>),
    segment: (Vec<usize>, Vec<f64>),
    ws: Workspace,
    settings: DefaultSettings<f64>,
    // Scratch for the curvature.
    scratch_phi: Vec<f64>,
    grad_a: Vec<f64>,
    grad_b: Vec<f64>,
    /// The feature curvature blocks of the last model (per interior
    /// waypoint, per segment), and what they are computed from; kept so
    /// each model reuses the storage of the one before.
    per: Vec<DMatrix<f64>>,
    seg: Vec<DMatrix<f64>>,
    fd: FdScratch,
    /// B d for `predicted`, and one block of it.
    bd: Vec<f64>,
    block: DVector<f64>,
    /// Scratch of `BlockTridiagonal::is_positive_definite`.
    pd: [DMatrix<f64>; 4],
    /// The collision constraints, when planning with a scene.
    collide: Option<Collide<'a>>,
}

/// Buffers of the finite-difference curvature.
struct FdScratch {
    q: Vec<f64>,
    g0: Vec<f64>,
    g1: Vec<f64>,
    raw: DMatrix<f64>,
}

/// Cost, Phi and Jacobian at one trajectory.
struct Point {
    xi: Trajectory,
    phi: Vec<f64>,
    jac: DMatrix<f64>,
    feature: f64,
    smooth: f64,
    /// Collision violation (sum over points and pairs), smallest distance,
    /// and smallest distance away from the fixed endpoints.
    viol: f64,
    least: f64,
    least_free: f64,
}

impl Point {
    fn cost(&self) -> f64 {
        self.feature + self.smooth
    }
    /// The exact l1 merit; the cost itself without collisions (mu = 0, viol = 0).
    fn merit(&self, mu: f64) -> f64 {
        self.cost() + mu * self.viol
    }
}

/// Bounds on one step (see `Problem::step_bounds`).
struct Bounds {
    lo: Vec<f64>,
    hi: Vec<f64>,
    by_trust: Vec<(bool, bool)>,
}

/// The QP's matrices and right-hand side, reused from step to step.
struct QpData {
    p: CscMatrix<f64>,
    /// [I; -I] d + s = [hi; -lo], s >= 0.
    a: CscMatrix<f64>,
    b: Vec<f64>,
}

impl QpData {
    fn new(n: usize) -> Self {
        let colptr: Vec<usize> = (0..=n).map(|c| 2 * c).collect();
        let rowval: Vec<usize> = (0..n).flat_map(|c| [c, n + c]).collect();
        let nzval: Vec<f64> = (0..n).flat_map(|_| [1.0, -1.0]).collect();
        Self {
            p: CscMatrix::new(n, n, vec![0; n + 1], Vec::new(), Vec::new()),
            a: CscMatrix::new(2 * n, n, colptr, rowval, nzval),
            b: Vec::with_capacity(2 * n),
        }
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
        let split = |segment: bool| -> (Vec<usize>, Vec<f64>) {
            active
                .iter()
                .filter(|&&i| fs.features()[i].is_segment() == segment)
                .map(|&i| (i, theta[i]))
                .unzip()
        };
        let (per_waypoint, segment) = (split(false), split(true));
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
            per: Vec::new(),
            seg: Vec::new(),
            fd: FdScratch {
                q: vec![0.0; 2 * dof],
                g0: vec![0.0; 2 * dof],
                g1: vec![0.0; 2 * dof],
                raw: DMatrix::zeros(2 * dof, 2 * dof),
            },
            bd: vec![0.0; (n_waypoints - 2) * dof],
            block: DVector::zeros(dof),
            pd: std::array::from_fn(|_| DMatrix::zeros(dof, dof)),
            collide: None,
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
            viol: 0.0,
            least: f64::INFINITY,
            least_free: f64::INFINITY,
        }
    }

    /// Fill in the cost, Phi and Jacobian of `p.xi`.
    fn evaluate(&mut self, p: &mut Point) -> Result<()> {
        self.fs
            .phi_subset_into(&p.xi, &self.active, &mut self.ws, &mut p.phi, Some(&mut p.jac))?;
        p.feature = self.theta.iter().zip(&p.phi).map(|(a, b)| a * b).sum();
        p.smooth = self.w_s * squared_steps(&p.xi);
        if let Some(c) = &mut self.collide {
            (p.viol, p.least, p.least_free) = c.violation(&p.xi);
        }
        Ok(())
    }

    fn mu(&self) -> f64 {
        self.collide.as_ref().map_or(0.0, |c| c.mu)
    }

    /// The model and the collision rows around `p`.
    fn linearise(&mut self, p: &Point, curvature: bool, model: &mut Model) {
        self.model_into(p, curvature, model);
        if let Some(c) = &mut self.collide {
            c.linearise(&p.xi);
        }
    }

    /// The improvement the model promises for step d, penalties included.
    fn promised(&mut self, model: &Model, d: &[f64]) -> f64 {
        let gain = self.collide.as_ref().map_or(0.0, |c| c.predicted_gain(d));
        self.predicted(model, d) + gain
    }

    /// theta^T d phi / d q at one configuration, per-waypoint features only.
    fn waypoint_gradient(&mut self, q: &[f64], out: &mut [f64]) {
        let dof = self.dof;
        let (sub, weights) = &self.per_waypoint;
        let grad = &mut self.grad_a[..sub.len() * dof];
        self.fs
            .add_waypoint(q, sub, &mut self.ws, &mut self.scratch_phi, Some(&mut grad[..]));
        out.fill(0.0);
        for (r, w) in weights.iter().enumerate() {
            for (o, g) in out.iter_mut().zip(&grad[r * dof..(r + 1) * dof]) {
                *o += w * g;
            }
        }
    }

    /// theta^T d phi / d (qa, qb) for one pair, segment features only.
    fn segment_gradient(&mut self, qa: &[f64], qb: &[f64], out: &mut [f64]) {
        let dof = self.dof;
        let (sub, weights) = &self.segment;
        let n = sub.len() * dof;
        let (ga, gb) = (&mut self.grad_a[..n], &mut self.grad_b[..n]);
        self.fs.add_segment(
            qa,
            qb,
            sub,
            &mut self.scratch_phi,
            Some((&mut ga[..], &mut gb[..])),
        );
        out.fill(0.0);
        for (r, w) in weights.iter().enumerate() {
            for j in 0..dof {
                out[j] += w * ga[r * dof + j];
                out[dof + j] += w * gb[r * dof + j];
            }
        }
    }

    /// Symmetrised forward-difference Hessian of theta^T phi at each interior
    /// waypoint (per-waypoint features) into `self.per` and of each pair
    /// (segment features, restricted to the interior waypoints of the pair)
    /// into `self.seg`. The blocks are allocated at the first model only.
    fn feature_hessians(&mut self, xi: &Trajectory) {
        let dof = self.dof;
        let h = CURVATURE_STEP;
        // Taken out of self (no allocation) so the gradients can borrow it.
        let (mut per, mut seg) = (std::mem::take(&mut self.per), std::mem::take(&mut self.seg));
        let mut fd = std::mem::replace(
            &mut self.fd,
            FdScratch {
                q: Vec::new(),
                g0: Vec::new(),
                g1: Vec::new(),
                raw: DMatrix::zeros(0, 0),
            },
        );
        if !self.per_waypoint.0.is_empty() {
            per.resize_with(self.n_interior(), || DMatrix::zeros(dof, dof));
            let (q, g0, g1) = (&mut fd.q[..dof], &mut fd.g0[..dof], &mut fd.g1[..dof]);
            for t in 1..self.n_waypoints - 1 {
                q.copy_from_slice(xi.waypoint(t));
                self.waypoint_gradient(q, g0);
                for j in 0..dof {
                    let v = q[j];
                    q[j] = v + h;
                    self.waypoint_gradient(q, g1);
                    q[j] = v;
                    for i in 0..dof {
                        fd.raw[(i, j)] = (g1[i] - g0[i]) / h;
                    }
                }
                // (H + H^T) / 2, element by element as the owned expression did it.
                let block = &mut per[t - 1];
                for j in 0..dof {
                    for i in 0..dof {
                        block[(i, j)] = (fd.raw[(i, j)] + fd.raw[(j, i)]) * 0.5;
                    }
                }
            }
        }
        if !self.segment.0.is_empty() {
            let last_pair = self.n_waypoints - 2;
            // Only the coordinates of interior waypoints are variables.
            let range = |t: usize| {
                let first = if t == 0 { dof } else { 0 };
                let last = if t == last_pair { dof } else { 2 * dof };
                (first, last)
            };
            if seg.len() != self.n_waypoints - 1 {
                seg = (0..self.n_waypoints - 1)
                    .map(|t| {
                        let (first, last) = range(t);
                        DMatrix::zeros(last - first, last - first)
                    })
                    .collect();
            }
            let (pair, g0, g1) = (&mut fd.q, &mut fd.g0, &mut fd.g1);
            for (t, block) in seg.iter_mut().enumerate() {
                pair[..dof].copy_from_slice(xi.waypoint(t));
                pair[dof..].copy_from_slice(xi.waypoint(t + 1));
                self.segment_gradient(&pair[..dof], &pair[dof..], g0);
                for j in 0..2 * dof {
                    let v = pair[j];
                    pair[j] = v + h;
                    self.segment_gradient(&pair[..dof], &pair[dof..], g1);
                    pair[j] = v;
                    for i in 0..2 * dof {
                        fd.raw[(i, j)] = (g1[i] - g0[i]) / h;
                    }
                }
                let (first, last) = range(t);
                for j in first..last {
                    for i in first..last {
                        block[(i - first, j - first)] = (fd.raw[(i, j)] + fd.raw[(j, i)]) * 0.5;
                    }
                }
            }
        }
        (self.per, self.seg, self.fd) = (per, seg, fd);
    }

    /// The smoothness Hessian plus the feature curvature blocks (each projected
    /// onto the PSD cone when `project`).
    /// Written into `out` (blocks of the right sizes, overwritten).
    fn assemble_into(
        &self,
        per: &[DMatrix<f64>],
        seg: &[DMatrix<f64>],
        project: bool,
        out: &mut BlockTridiagonal,
    ) {
        let dof = self.dof;
        let ni = self.n_interior();
        let BlockTridiagonal { diag, off } = out;
        // identity * s, as `&eye * s` computed it (signed zeros included).
        for (blocks, s) in [(&mut *diag, 4.0 * self.w_s), (&mut *off, -2.0 * self.w_s)] {
            for b in blocks.iter_mut() {
                b.fill_with_identity();
                b.scale_mut(s);
            }
        }
        // Only the projection (rare: a non-convex model) allocates.
        fn fix(m: &DMatrix<f64>, project: bool) -> Cow<'_, DMatrix<f64>> {
            if project {
                Cow::Owned(psd_part(m))
            } else {
                Cow::Borrowed(m)
            }
        }
        for (i, h) in per.iter().enumerate() {
            diag[i] += &*fix(h, project);
        }
        for (t, h) in seg.iter().enumerate() {
            let h = fix(h, project);
            let a_inner = t >= 1;
            let b_inner = t < ni;
            match (a_inner, b_inner) {
                (true, true) => {
                    diag[t - 1] += h.view((0, 0), (dof, dof));
                    diag[t] += h.view((dof, dof), (dof, dof));
                    off[t - 1] += h.view((0, dof), (dof, dof));
                }
                (false, true) => diag[t] += &*h,
                (true, false) => diag[t - 1] += &*h,
                (false, false) => {}
            }
        }
        debug_assert_eq!((diag.len(), off.len()), (ni, ni.saturating_sub(1)));
    }

    /// A model with its storage allocated, to be filled by `model_into`.
    fn new_model(&self) -> Model {
        let (dof, ni) = (self.dof, self.n_interior());
        let block = || DMatrix::zeros(dof, dof);
        Model {
            grad: vec![0.0; ni * dof],
            hess: BlockTridiagonal {
                diag: (0..ni).map(|_| block()).collect(),
                off: (0..ni.saturating_sub(1)).map(|_| block()).collect(),
            },
            dense_off: false,
        }
    }

    /// The model around `p`, into `model` (from `new_model`).
    fn model_into(&mut self, p: &Point, curvature: bool, model: &mut Model) {
        let dof = self.dof;
        let x = p.xi.as_slice();
        for (c, g) in model.grad.iter_mut().enumerate() {
            let col = dof + c;
            let feat: f64 = (0..self.active.len())
                .map(|k| self.theta[k] * p.jac[(k, col)])
                .sum();
            let smooth = 2.0 * self.w_s * (2.0 * x[col] - x[col - dof] - x[col + dof]);
            *g = feat + smooth;
        }
        if curvature {
            self.feature_hessians(&p.xi);
        }
        let (per, seg): (&[DMatrix<f64>], &[DMatrix<f64>]) = if curvature {
            (&self.per, &self.seg)
        } else {
            (&[], &[])
        };
        self.assemble_into(per, seg, false, &mut model.hess);
        if curvature && !model.hess.is_positive_definite(&mut self.pd) {
            self.assemble_into(per, seg, true, &mut model.hess);
        }
        model.dense_off = !seg.is_empty();
    }

    /// Bounds on the step d: joint limits of x + d intersected with |d| <= delta.
    /// Also says, per variable, whether its upper / lower bound is the trust region's.
    fn step_bounds(&self, x: &[f64], delta: f64, b: &mut Bounds) {
        let dof = self.dof;
        let Bounds { lo, hi, by_trust } = b;
        for c in 0..x.len() {
            let (ql, qh) = self.limits[c % dof];
            let (room_lo, room_hi) = (ql - x[c], qh - x[c]);
            lo[c] = room_lo.max(-delta);
            hi[c] = room_hi.min(delta);
            by_trust[c] = (-delta > room_lo, delta < room_hi);
        }
    }

    /// argmin g^T d + 1/2 d^T B d over lo <= d <= hi, by Clarabel.
    /// Clarabel copies its inputs, so `qp` (P, A and b) is rebuilt in place
    /// each call and only A is left as it is: it depends on n alone.
    fn solve_qp(&self, model: &Model, bounds: &Bounds, qp: &mut QpData) -> Option<Vec<f64>> {
        if let Some(c) = &self.collide {
            if !c.rows.is_empty() {
                return self.solve_qp_collide(c, model, bounds, qp);
            }
        }
        let n = model.grad.len();
        let (lo, hi) = (&bounds.lo[..], &bounds.hi[..]);
        model.hess.upper_csc_into(model.dense_off, &mut qp.p);
        qp.b.clear();
        qp.b.extend(hi.iter().copied().chain(lo.iter().map(|v| -v)));
        let cones = [NonnegativeConeT(2 * n)];
        let mut solver =
            DefaultSolver::new(&qp.p, &model.grad, &qp.a, &qp.b, &cones, self.settings.clone()).ok()?;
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

    /// The QP with the collision rows as l1 penalties: variables (d, s),
    /// min g^T d + 1/2 d^T B d + mu sum s over lo <= d <= hi,
    /// -grad . d - s <= value - margin and -s <= 0. Returns d.
    fn solve_qp_collide(
        &self,
        c: &Collide,
        model: &Model,
        bounds: &Bounds,
        qp: &mut QpData,
    ) -> Option<Vec<f64>> {
        let n = model.grad.len();
        let m = c.rows.len();
        let dof = self.dof;
        let (lo, hi) = (&bounds.lo[..], &bounds.hi[..]);
        model.hess.upper_csc_into(model.dense_off, &mut qp.p);
        let nnz = qp.p.rowval.len();
        qp.p.colptr.extend(std::iter::repeat_n(nnz, m));
        (qp.p.m, qp.p.n) = (n + m, n + m);
        // Rows touching each interior waypoint, in row order.
        let mut touching: Vec<Vec<(usize, f64)>> = vec![Vec::new(); self.n_interior()];
        for (r, row) in c.rows.iter().enumerate() {
            for &(w, f) in &row.parts {
                touching[w].push((r, f));
            }
        }
        let (mut colptr, mut rowval, mut nzval) = (vec![0], Vec::new(), Vec::new());
        for col in 0..n {
            let (w, j) = (col / dof, col % dof);
            rowval.extend([col, n + col]);
            nzval.extend([1.0, -1.0]);
            for &(r, f) in &touching[w] {
                let v = -f * c.rows[r].grad[j];
                if v != 0.0 {
                    rowval.push(2 * n + r);
                    nzval.push(v);
                }
            }
            colptr.push(rowval.len());
        }
        for k in 0..m {
            rowval.extend([2 * n + k, 2 * n + m + k]);
            nzval.extend([-1.0, -1.0]);
            colptr.push(rowval.len());
        }
        let a = CscMatrix::new(2 * n + 2 * m, n + m, colptr, rowval, nzval);
        let margin = c.scene.margin();
        let b: Vec<f64> = hi
            .iter()
            .copied()
            .chain(lo.iter().map(|v| -v))
            .chain(c.rows.iter().map(|r| r.value - margin))
            .chain(std::iter::repeat_n(0.0, m))
            .collect();
        let q: Vec<f64> = model
            .grad
            .iter()
            .copied()
            .chain(std::iter::repeat_n(c.mu, m))
            .collect();
        let cones = [NonnegativeConeT(2 * n + 2 * m)];
        let mut solver = DefaultSolver::new(&qp.p, &q, &a, &b, &cones, self.settings.clone()).ok()?;
        solver.solve();
        match solver.solution.status {
            SolverStatus::Solved | SolverStatus::AlmostSolved => {
                let mut d = solver.solution.x[..n].to_vec();
                for ((v, l), h) in d.iter_mut().zip(lo).zip(hi) {
                    *v = v.clamp(*l, *h);
                }
                d.iter().all(|v| v.is_finite()).then_some(d)
            }
            _ => None,
        }
    }

    /// -(g^T d + 1/2 d^T B d): the improvement the model promises.
    fn predicted(&mut self, model: &Model, d: &[f64]) -> f64 {
        model.hess.mul(d, &mut self.bd, &mut self.block);
        let lin: f64 = model.grad.iter().zip(d).map(|(g, v)| g * v).sum();
        let quad: f64 = self.bd.iter().zip(d).map(|(b, v)| b * v).sum();
        -(lin + 0.5 * quad)
    }

    fn run(&mut self, xi: Trajectory, opts: &PlannerOptions) -> Result<Plan> {
        let dof = self.dof;
        let n = self.n_interior() * dof;
        let interior = dof..dof + n;
        let mut cand = self.point(xi.clone());
        let mut cur = self.point(xi);
        self.evaluate(&mut cur)?;
        let mut model = self.new_model();
        self.linearise(&cur, opts.feature_curvature, &mut model);
        let mut bounds = Bounds {
            lo: vec![0.0; n],
            hi: vec![0.0; n],
            by_trust: vec![(false, false); n],
        };
        let mut qp = QpData::new(n);
        let mut delta = opts.trust_radius;
        let mut iterations = 0;
        let status = loop {
            let status = loop {
                // An interrupted plan stops like one out of iterations; `run` then
                // reports the interruption instead.
                if iterations >= opts.max_iterations || interrupt::requested() {
                    break PlanStatus::MaxIterations;
                }
                let mu = self.mu();
                let x = &cur.xi.as_slice()[interior.clone()];
                self.step_bounds(x, delta, &mut bounds);
                let Some(mut d) = self.solve_qp(&model, &bounds, &mut qp) else {
                    break PlanStatus::Failed;
                };
                let Bounds { lo, hi, by_trust } = &bounds;
                iterations += 1;
                // Put variables the QP left a hair inside a joint limit onto it.
                for c in 0..n {
                    let (ql, qh) = self.limits[c % dof];
                    if !by_trust[c].1 && hi[c] - d[c] < LIMIT_SNAP {
                        d[c] = qh - x[c];
                    } else if !by_trust[c].0 && d[c] - lo[c] < LIMIT_SNAP {
                        d[c] = ql - x[c];
                    }
                }
                let limited = d.iter().zip(by_trust).any(|(v, &(tl, th))| {
                    (th && *v >= delta * (1.0 - 1e-5)) || (tl && *v <= -delta * (1.0 - 1e-5))
                });
                let pred = self.promised(&model, &d);
                let threshold = opts.tolerance * cur.merit(mu).abs().max(1e-3);
                cand.xi.as_mut_slice().copy_from_slice(cur.xi.as_slice());
                for (c, (v, s)) in cand.xi.as_mut_slice()[interior.clone()]
                    .iter_mut()
                    .zip(&d)
                    .enumerate()
                {
                    let (ql, qh) = self.limits[c % dof];
                    *v = (*v + s).clamp(ql, qh);
                }
                self.evaluate(&mut cand)?;
                let actual = cur.merit(mu) - cand.merit(mu);
                if !limited && pred <= threshold {
                    if actual > 0.0 {
                        std::mem::swap(&mut cur, &mut cand);
                        if self.collide.is_some() {
                            self.linearise(&cur, opts.feature_curvature, &mut model);
                        }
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
                    self.linearise(&cur, opts.feature_curvature, &mut model);
                    if ratio > 0.75 {
                        delta = (1.5 * delta).min(opts.trust_radius);
                    }
                } else {
                    delta *= 0.5;
                    if delta < opts.min_trust_radius {
                        // Is any progress possible at all? Minimise the model over
                        // the joint limits alone.
                        let x = &cur.xi.as_slice()[interior.clone()];
                        self.step_bounds(x, UNBOUNDED_RADIUS, &mut bounds);
                        break match self.solve_qp(&model, &bounds, &mut qp) {
                            None => PlanStatus::Failed,
                            Some(d) if self.promised(&model, &d) <= threshold => PlanStatus::Converged,
                            Some(_) => PlanStatus::Stalled,
                        };
                    }
                }
            };
            // Still in collision at a stationary point of the merit: weigh the
            // violation more and go on (TrajOpt's penalty loop).
            let margin = self.collide.as_ref().map(|c| c.scene.margin());
            if let (Some(m), Some(c)) = (margin, self.collide.as_mut()) {
                // (A collision at the fixed start or goal no weight can move.)
                let violated = m - cur.least_free > COLLISION_TOLERANCE;
                let stopped = matches!(status, PlanStatus::Converged | PlanStatus::Stalled);
                if violated && stopped && c.mu < MU_MAX && iterations < opts.max_iterations {
                    c.mu *= 10.0;
                    delta = opts.trust_radius;
                    continue;
                }
            }
            break status;
        };
        let (status, min_distance) = match &self.collide {
            None => (status, None),
            Some(c) => {
                let least = (c.scene.n_pairs() > 0).then_some(cur.least);
                let violated = c.scene.margin() - cur.least > COLLISION_TOLERANCE;
                let status = if violated && status != PlanStatus::Failed {
                    PlanStatus::Infeasible
                } else {
                    status
                };
                (status, least)
            }
        };
        Ok(Plan {
            cost: cur.cost(),
            feature_cost: cur.feature,
            smoothness_cost: cur.smooth,
            xi: cur.xi,
            status,
            iterations,
            min_distance,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::Feature;
    use crate::kinematics::Robot;
    use crate::test_support::{panda, PANDA_HOME};

    const T: usize = 20;

    fn goal() -> [f64; 7] {
        let mut g = PANDA_HOME;
        g[0] += 1.0;
        g[1] += 0.3;
        g
    }

    fn line() -> Trajectory {
        Trajectory::straight_line(&PANDA_HOME, &goal(), T).unwrap()
    }

    /// A Panda turning across the table past a laptop and a vase placed a few
    /// centimetres off the end-effector path of the straight line, plus
    /// efficiency (a segment feature).
    fn scene() -> FeatureSet {
        let robot = panda();
        let line = line();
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

    /// Joint 0 starts and ends 0.3 rad below its upper limit; the object sits
    /// where the end effector would be 0.8 rad beyond it, so attraction to it
    /// pulls joint 0 past the limit.
    fn limit_scene(robot: Robot) -> (FeatureSet, [f64; 7], [f64; 7]) {
        let hi = robot.joint_limits()[0].1;
        let mut start = PANDA_HOME;
        start[0] = hi - 0.3;
        let mut goal = start;
        goal[1] += 0.3;
        let mut beyond = start;
        beyond[0] = hi + 0.8;
        let o = robot.ee_pose(&beyond).unwrap().translation.vector;
        let fs = FeatureSet::new(
            robot,
            vec![Feature::proximity("o", "o", 0.3, false)],
            vec![("o".into(), o.into())],
        )
        .unwrap();
        (fs, start, goal)
    }

    fn within_limits(robot: &Robot, xi: &Trajectory) {
        for (t, q) in xi.waypoints().enumerate() {
            for (j, (v, (lo, hi))) in q.iter().zip(robot.joint_limits()).enumerate() {
                assert!(
                    lo <= v && v <= hi,
                    "waypoint {t} joint {j}: {v} outside [{lo}, {hi}]"
                );
            }
        }
    }

    fn min_distance(fs: &FeatureSet, xi: &Trajectory, object: usize) -> f64 {
        let o = fs.objects()[object];
        xi.waypoints()
            .map(|q| (fs.robot().ee_pose(q).unwrap().translation.vector - o).norm())
            .fold(f64::INFINITY, f64::min)
    }

    /// Gradient of the total cost with respect to the interior waypoints,
    /// independently of the planner: phi_and_jacobian and the closed-form
    /// smoothness gradient.
    fn total_gradient(fs: &FeatureSet, theta: &[f64], xi: &Trajectory, w_s: f64) -> Vec<f64> {
        let (_, jac) = fs.phi_and_jacobian(xi).unwrap();
        let dof = xi.dof();
        let x = xi.as_slice();
        (dof..x.len() - dof)
            .map(|c| {
                let feat: f64 = (0..fs.len()).map(|k| theta[k] * jac[(k, c)]).sum();
                feat + 2.0 * w_s * (2.0 * x[c] - x[c - dof] - x[c + dof])
            })
            .collect()
    }

    /// First-order optimality over the joint-limit box: zero gradient on free
    /// variables, and on variables at a limit a gradient whose descent
    /// direction points out of the box.
    fn assert_kkt(fs: &FeatureSet, theta: &[f64], p: &Plan, w_s: f64) -> usize {
        let g = total_gradient(fs, theta, &p.xi, w_s);
        let dof = p.xi.dof();
        let (_, jac) = fs.phi_and_jacobian(&p.xi).unwrap();
        let scale = 1.0 + jac.amax() * theta.iter().fold(0.0f64, |a, b| a.max(b.abs()));
        let limits = fs.robot().joint_limits();
        let mut at_limit = 0;
        for (c, gc) in g.iter().enumerate() {
            let v = p.xi.as_slice()[dof + c];
            let (lo, hi) = limits[c % dof];
            if (v - hi).abs() < 1e-9 {
                at_limit += 1;
                assert!(
                    *gc <= 1e-4 * scale,
                    "variable {c} at its upper limit with gradient {gc}"
                );
            } else if (v - lo).abs() < 1e-9 {
                at_limit += 1;
                assert!(
                    *gc >= -1e-4 * scale,
                    "variable {c} at its lower limit with gradient {gc}"
                );
            } else {
                assert!(
                    gc.abs() < 1e-4 * scale,
                    "free variable {c}: gradient {gc} (scale {scale})"
                );
            }
        }
        at_limit
    }

    #[test]
    fn plan_meets_endpoints_and_limits_and_lowers_the_cost() {
        let fs = scene();
        for theta in [[1.0, 0.5, 0.0], [1.0, 0.5, 2.0], [-1.0, 0.0, 0.0]] {
            let p = plan(
                &fs,
                &theta,
                &PANDA_HOME,
                &goal(),
                T,
                None,
                &PlannerOptions::default(),
            )
            .unwrap();
            assert_eq!(p.status, PlanStatus::Converged, "theta {theta:?}: {:?}", p.status);
            assert!(p.iterations > 1);
            assert_eq!(p.xi.n_waypoints(), T);
            assert_eq!(p.xi.waypoint(0), &PANDA_HOME[..]);
            assert_eq!(p.xi.waypoint(T - 1), &goal()[..]);
            within_limits(fs.robot(), &p.xi);
            let (total, feature, smooth) = trajectory_cost(&fs, &theta, &p.xi, 1.0).unwrap();
            assert!((total - p.cost).abs() < 1e-12 * (1.0 + total.abs()));
            assert!((feature - p.feature_cost).abs() < 1e-12 * (1.0 + feature.abs()));
            assert!((smooth - p.smoothness_cost).abs() < 1e-12 * (1.0 + smooth));
            let (seed_cost, _, _) = trajectory_cost(&fs, &theta, &line(), 1.0).unwrap();
            assert!(
                p.cost < seed_cost - 1e-3,
                "theta {theta:?}: {} vs seed {seed_cost}",
                p.cost
            );
        }
    }

    #[test]
    fn endpoints_are_exact_even_where_the_line_rounds() {
        let fs = scene();
        let start = [
            -0.426815,
            0.547088,
            -0.11665490838874838,
            -1.361754,
            0.064141,
            1.905179,
            0.3,
        ];
        let goal = [0.5, 0.2, 0.23775550839117313, -1.7, 0.1, 1.6, 0.23775550839117313];
        let p = plan(
            &fs,
            &[1.0, 1.0, 0.0],
            &start,
            &goal,
            9,
            None,
            &PlannerOptions::default(),
        )
        .unwrap();
        assert_eq!(p.xi.waypoint(0), &start[..]);
        assert_eq!(p.xi.waypoint(8), &goal[..]);
        let mut seed = p.xi.clone();
        seed.waypoint_mut(8)[2] += 1e-12;
        let q = plan(
            &fs,
            &[1.0, 1.0, 0.0],
            &start,
            &goal,
            9,
            Some(&seed),
            &PlannerOptions::default(),
        )
        .unwrap();
        assert_eq!(q.xi.waypoint(8), &goal[..]);
    }

    #[test]
    fn zero_weights_give_the_straight_line() {
        let fs = scene();
        // A seed bent away from the line: the smoothness optimum with fixed
        // endpoints is the evenly spaced line, whatever the seed.
        let mut seed = line();
        for t in 1..T - 1 {
            let s = (std::f64::consts::PI * t as f64 / (T - 1) as f64).sin();
            for (j, v) in seed.waypoint_mut(t).iter_mut().enumerate() {
                *v += 0.4 * s * if j % 2 == 0 { 1.0 } else { -0.5 };
            }
        }
        let opts = PlannerOptions {
            smoothness: 0.7,
            ..Default::default()
        };
        let p = plan(&fs, &[0.0; 3], &PANDA_HOME, &goal(), T, Some(&seed), &opts).unwrap();
        assert_eq!(p.status, PlanStatus::Converged);
        let want = line();
        for (a, b) in p.xi.as_slice().iter().zip(want.as_slice()) {
            assert!((a - b).abs() < 1e-7, "{a} vs {b}");
        }
        // The closed-form cost of the line: w_s (T-1) ||(goal - start)/(T-1)||^2.
        let d2: f64 = PANDA_HOME
            .iter()
            .zip(goal())
            .map(|(a, b)| (b - a) * (b - a))
            .sum();
        assert!((p.smoothness_cost - 0.7 * d2 / (T - 1) as f64).abs() < 1e-10);
        assert_eq!(p.feature_cost, 0.0);
        // From the line itself there is nothing to do: one QP confirms it.
        let q = plan(&fs, &[0.0; 3], &PANDA_HOME, &goal(), T, None, &opts).unwrap();
        assert_eq!((q.status, q.iterations), (PlanStatus::Converged, 1));
        assert_eq!(q.xi, want);
    }

    #[test]
    fn a_limit_the_optimum_wants_to_cross_is_held_exactly() {
        let (fs, start, goal) = limit_scene(panda());
        let hi = fs.robot().joint_limits()[0].1;
        let opts = PlannerOptions {
            tolerance: 1e-12,
            ..Default::default()
        };
        let p = plan(&fs, &[-5.0], &start, &goal, 8, None, &opts).unwrap();
        assert_eq!(p.status, PlanStatus::Converged);
        within_limits(fs.robot(), &p.xi);
        for t in 1..7 {
            let v = p.xi.waypoint(t)[0];
            assert!((v - hi).abs() < 1e-12, "waypoint {t}: joint 0 at {v}, limit {hi}");
        }
        // At the limit the cost still falls outward: d cost / d q0 < 0.
        let g = total_gradient(&fs, &[-5.0], &p.xi, 1.0);
        for t in 1..7 {
            assert!(
                g[(t - 1) * 7] < -1e-3,
                "waypoint {t}: gradient {}",
                g[(t - 1) * 7]
            );
        }
        assert_eq!(assert_kkt(&fs, &[-5.0], &p, 1.0), 6);
    }

    #[test]
    fn kkt_holds_at_the_returned_plan() {
        let fs = scene();
        let opts = PlannerOptions {
            tolerance: 1e-12,
            max_iterations: 300,
            smoothness: 0.5,
            ..Default::default()
        };
        for theta in [[1.0, 0.5, 0.0], [1.0, 0.5, 2.0], [-1.0, 0.3, 0.5]] {
            let mut g = PANDA_HOME;
            g[0] += 0.5;
            let p = plan(&fs, &theta, &PANDA_HOME, &g, 7, None, &opts).unwrap();
            assert_eq!(p.status, PlanStatus::Converged, "theta {theta:?}");
            assert_kkt(&fs, &theta, &p, 0.5);
        }
    }

    #[test]
    fn proximity_weights_push_away_and_pull_toward() {
        let fs = scene();
        let base = min_distance(&fs, &line(), 0);
        let opts = PlannerOptions::default();
        let away = plan(&fs, &[2.0, 0.0, 0.0], &PANDA_HOME, &goal(), T, None, &opts).unwrap();
        let toward = plan(&fs, &[-2.0, 0.0, 0.0], &PANDA_HOME, &goal(), T, None, &opts).unwrap();
        assert!(away.converged() && toward.converged());
        let (a, t) = (min_distance(&fs, &away.xi, 0), min_distance(&fs, &toward.xi, 0));
        assert!(a > base + 0.02, "repelled: {a} vs line {base}");
        assert!(t < base - 0.02, "attracted: {t} vs line {base}");
    }

    #[test]
    fn replanning_from_the_previous_plan_is_quicker() {
        let fs = scene();
        let opts = PlannerOptions::default();
        let theta = [1.0, 0.5, 1.0];
        let cold = plan(&fs, &theta, &PANDA_HOME, &goal(), T, None, &opts).unwrap();
        let nudged = [1.1, 0.45, 1.0];
        let warm = plan(&fs, &nudged, &PANDA_HOME, &goal(), T, Some(&cold.xi), &opts).unwrap();
        let fresh = plan(&fs, &nudged, &PANDA_HOME, &goal(), T, None, &opts).unwrap();
        assert!(warm.converged() && fresh.converged());
        assert!(
            warm.iterations < fresh.iterations,
            "{} vs {}",
            warm.iterations,
            fresh.iterations
        );
        assert!((warm.cost - fresh.cost).abs() < 1e-5 * fresh.cost.abs());
        // Seeded by its own converged answer, the planner stops at once.
        let again = plan(&fs, &nudged, &PANDA_HOME, &goal(), T, Some(&warm.xi), &opts).unwrap();
        assert_eq!((again.status, again.iterations), (PlanStatus::Converged, 1));
    }

    #[test]
    fn the_linear_model_reaches_the_same_plan_more_slowly() {
        let fs = scene();
        let theta = [1.0, 0.5, 0.0];
        let mut g = PANDA_HOME;
        g[0] += 0.5;
        let curved = plan(&fs, &theta, &PANDA_HOME, &g, 8, None, &PlannerOptions::default()).unwrap();
        let opts = PlannerOptions {
            feature_curvature: false,
            max_iterations: 2000,
            ..Default::default()
        };
        let linear = plan(&fs, &theta, &PANDA_HOME, &g, 8, None, &opts).unwrap();
        assert!(curved.converged());
        assert!(linear.iterations > curved.iterations);
        assert!((linear.cost - curved.cost).abs() < 1e-4 * curved.cost.abs());
    }

    #[test]
    fn statuses_are_honest() {
        let fs = scene();
        let theta = [1.0, 0.5, 1.0];
        let opts = PlannerOptions {
            max_iterations: 1,
            ..Default::default()
        };
        let p = plan(&fs, &theta, &PANDA_HOME, &goal(), T, None, &opts).unwrap();
        assert_eq!(p.status, PlanStatus::MaxIterations);
        assert!(!p.converged());
        assert_eq!(p.iterations, 1);
        assert_eq!(p.status.as_str(), "max_iterations");
        // Never worse than the seed, and still a valid trajectory.
        let (seed_cost, _, _) = trajectory_cost(&fs, &theta, &line(), 1.0).unwrap();
        assert!(p.cost <= seed_cost);
        within_limits(fs.robot(), &p.xi);
        // A trust region that may not move at all: the plan stays at the seed
        // and says it stalled rather than converged.
        let opts = PlannerOptions {
            trust_radius: 1e-9,
            min_trust_radius: 1e-9,
            ..Default::default()
        };
        let p = plan(&fs, &theta, &PANDA_HOME, &goal(), T, None, &opts).unwrap();
        assert_eq!(p.status, PlanStatus::MaxIterations);
    }

    /// A feature clamped at 1 has a kink: wanting the end effector higher
    /// drives waypoints onto it, where the one-sided gradient promises an
    /// improvement no step delivers. That is a stall, not convergence. (The
    /// clamp is a learned feature's [0, 1] normalisation of a linear net on
    /// the end effector's height.)
    #[test]
    fn a_kink_is_reported_as_a_stall() {
        let robot = panda();
        let mut goal = PANDA_HOME;
        goal[0] += 1.0;
        let line = Trajectory::straight_line(&PANDA_HOME, &goal, 10).unwrap();
        let z = robot.ee_pose(line.waypoint(5)).unwrap().translation.vector.z;
        let clamped_height = |table_z: f64| {
            let mut w = nalgebra::DMatrix::zeros(1, crate::features::raw_state_dim(0));
            w[(0, 2)] = 1.0; // the end effector's height
            let mut mlp =
                crate::mlp::Mlp::new(vec![(w, nalgebra::DVector::from_element(1, -table_z))], 0.01).unwrap();
            mlp.set_normalization(0.0, 0.5).unwrap();
            FeatureSet::new(robot.clone(), vec![Feature::learned("h", mlp)], vec![]).unwrap()
        };
        let fs = clamped_height(z - 0.48);
        let p = plan(
            &fs,
            &[-5.0],
            &PANDA_HOME,
            &goal,
            10,
            None,
            &PlannerOptions::default(),
        )
        .unwrap();
        assert_eq!(p.status, PlanStatus::Stalled);
        assert_eq!(p.status.as_str(), "stalled");
        within_limits(fs.robot(), &p.xi);
        let (seed_cost, _, _) = trajectory_cost(&fs, &[-5.0], &line, 1.0).unwrap();
        assert!(p.cost < seed_cost);
        // Already past the kink everywhere, the feature is flat: converged at once.
        let fs = clamped_height(z - 0.51);
        let p = plan(
            &fs,
            &[-5.0],
            &PANDA_HOME,
            &goal,
            10,
            None,
            &PlannerOptions::default(),
        )
        .unwrap();
        assert_eq!((p.status, p.iterations), (PlanStatus::Converged, 1));
    }

    #[test]
    fn bad_input_is_an_error() {
        let fs = scene();
        let o = PlannerOptions::default();
        let (s, g) = (PANDA_HOME, goal());
        let th = [1.0, 0.0, 0.0];
        let shape = |r: Result<Plan>, want: &str| match r {
            Err(Error::Shape { arg, .. }) => assert_eq!(arg, want),
            other => panic!("expected a shape error on {want}, got {other:?}"),
        };
        let value = |r: Result<Plan>, want: &str| match r {
            Err(Error::Value { arg, problem }) => {
                assert_eq!(arg, want, "{problem}");
                problem
            }
            other => panic!("expected a value error on {want}, got {other:?}"),
        };
        shape(plan(&fs, &[1.0], &s, &g, T, None, &o), "theta");
        assert!(matches!(
            plan(&fs, &[f64::NAN, 0.0, 0.0], &s, &g, T, None, &o),
            Err(Error::NonFinite { arg: "theta" })
        ));
        shape(plan(&fs, &th, &s[..6], &g, T, None, &o), "start");
        shape(plan(&fs, &th, &s, &[0.0; 8], T, None, &o), "goal");
        let mut bad = s;
        bad[3] = 0.5;
        let msg = value(plan(&fs, &th, &bad, &g, T, None, &o), "start");
        assert!(msg.contains("joint 3") && msg.contains("panda_joint4"), "{msg}");
        let mut bad = g;
        bad[0] = 3.5;
        let msg = value(plan(&fs, &th, &s, &bad, T, None, &o), "goal");
        assert!(msg.contains("joint 0"), "{msg}");
        let mut bad = s;
        bad[2] = f64::INFINITY;
        assert!(matches!(
            plan(&fs, &th, &bad, &g, T, None, &o),
            Err(Error::NonFinite { arg: "start" })
        ));
        value(plan(&fs, &th, &s, &g, 2, None, &o), "n_waypoints");
        shape(plan(&fs, &th, &s, &g, T + 1, Some(&line()), &o), "seed");
        let wrong_dof = Trajectory::new(T, 6, vec![0.0; T * 6]).unwrap();
        shape(plan(&fs, &th, &s, &g, T, Some(&wrong_dof), &o), "seed");
        let mut moved = line();
        moved.waypoint_mut(T - 1)[1] += 0.01;
        value(plan(&fs, &th, &s, &g, T, Some(&moved), &o), "seed");
        for (opts, arg) in [
            (
                PlannerOptions {
                    smoothness: 0.0,
                    ..Default::default()
                },
                "smoothness",
            ),
            (
                PlannerOptions {
                    max_iterations: 0,
                    ..Default::default()
                },
                "max_iterations",
            ),
            (
                PlannerOptions {
                    trust_radius: -0.1,
                    ..Default::default()
                },
                "trust_radius",
            ),
            (
                PlannerOptions {
                    min_trust_radius: 1.0,
                    ..Default::default()
                },
                "min_trust_radius",
            ),
            (
                PlannerOptions {
                    tolerance: f64::NAN,
                    ..Default::default()
                },
                "tolerance",
            ),
        ] {
            value(plan(&fs, &th, &s, &g, T, None, &opts), arg);
        }
        assert!(matches!(
            trajectory_cost(&fs, &[1.0], &line(), 1.0),
            Err(Error::Shape { arg: "theta", .. })
        ));
        assert!(matches!(
            trajectory_cost(&fs, &th, &line(), -1.0),
            Err(Error::Value {
                arg: "smoothness",
                ..
            })
        ));
        assert!(trajectory_cost(&fs, &th, &wrong_dof, 1.0).is_err());
    }

    #[test]
    fn a_seed_outside_the_limits_is_clamped_into_them() {
        let fs = scene();
        let mut seed = line();
        seed.waypoint_mut(5)[3] = 0.4;
        let p = plan(
            &fs,
            &[1.0, 0.0, 0.0],
            &PANDA_HOME,
            &goal(),
            T,
            Some(&seed),
            &PlannerOptions::default(),
        )
        .unwrap();
        assert!(p.converged());
        within_limits(fs.robot(), &p.xi);
    }

    #[test]
    fn trajectory_cost_is_its_definition() {
        let fs = scene();
        let xi = line();
        let theta = [0.3, -0.2, 1.5];
        let phi = fs.phi(&xi).unwrap();
        let (total, feature, smooth) = trajectory_cost(&fs, &theta, &xi, 2.0).unwrap();
        let want_f: f64 = theta.iter().zip(&phi).map(|(a, b)| a * b).sum();
        let d2: f64 = PANDA_HOME
            .iter()
            .zip(goal())
            .map(|(a, b)| (b - a) * (b - a))
            .sum();
        assert!((feature - want_f).abs() < 1e-14);
        assert!((smooth - 2.0 * d2 / (T - 1) as f64).abs() < 1e-12);
        assert!((total - feature - smooth).abs() < 1e-14);
    }

    fn panda_urdf() -> std::path::PathBuf {
        crate::test_support::pybullet_data().join("franka_panda/panda.urdf")
    }

    fn sphere_at(name: &str, c: [f64; 3], r: f64) -> crate::collision::Obstacle {
        crate::collision::Obstacle::new(name, crate::collision::Shape::Sphere { radius: r }, c).unwrap()
    }

    #[test]
    fn an_obstacle_on_the_path_is_avoided_by_the_margin() {
        let fs = scene();
        let robot = fs.robot();
        let theta = [1.0, 0.5, 0.0];
        let opts = PlannerOptions::default();
        let free = plan(&fs, &theta, &PANDA_HOME, &goal(), T, None, &opts).unwrap();
        // A ball 4 cm below the unconstrained plan's end effector half way.
        let p = robot.ee_pose(free.xi.waypoint(10)).unwrap().translation.vector;
        let obstacles = vec![sphere_at("ball", [p.x, p.y, p.z - 0.04], 0.05)];
        let cs = CollisionScene::from_urdf(robot, &panda_urdf(), obstacles, 0.02, 0.05).unwrap();
        let before = cs.clearance(robot, &free.xi, 2).unwrap().unwrap();
        assert!(
            before.distance < 0.0,
            "the unconstrained plan should hit the ball: {before:?}"
        );
        let p = plan_with_collisions(&fs, &theta, &PANDA_HOME, &goal(), T, None, &opts, Some(&cs)).unwrap();
        assert_eq!(p.status, PlanStatus::Converged, "{p:?}");
        // Waypoints and segment midpoints: what the constraints cover.
        let after = cs.clearance(robot, &p.xi, 2).unwrap().unwrap();
        assert!(after.distance >= 0.02 - COLLISION_TOLERANCE, "{after:?}");
        assert!((p.min_distance.unwrap() - after.distance).abs() < 1e-12);
        // Some pair sits on the margin: the constraint is what bends the plan.
        assert!(after.distance < 0.02 + 1e-3, "{after:?}");
        let lim = cs.joint_limits(robot);
        for q in p.xi.waypoints().skip(1).take(T - 2) {
            for (v, (lo, hi)) in q.iter().zip(&lim) {
                assert!(lo <= v && v <= hi);
            }
        }
        assert!(p.cost > free.cost, "the constrained optimum costs more");
    }

    #[test]
    fn an_unreachable_clearance_is_reported_as_infeasible() {
        let fs = scene();
        let robot = fs.robot();
        // A ball around the goal's end effector: the last interior waypoints cannot leave it.
        let g = robot.ee_pose(&goal()).unwrap().translation.vector;
        let cs = CollisionScene::from_urdf(
            robot,
            &panda_urdf(),
            vec![sphere_at("ball", g.into(), 0.15)],
            0.02,
            0.0,
        )
        .unwrap();
        let p = plan_with_collisions(
            &fs,
            &[1.0, 0.5, 0.0],
            &PANDA_HOME,
            &goal(),
            T,
            None,
            &PlannerOptions::default(),
            Some(&cs),
        )
        .unwrap();
        assert_eq!(p.status, PlanStatus::Infeasible);
        assert_eq!(p.status.as_str(), "infeasible");
        assert!(!p.converged());
        assert!(p.min_distance.unwrap() < 0.02 - COLLISION_TOLERANCE);
    }

    #[test]
    fn far_obstacles_change_nothing() {
        let fs = scene();
        let robot = fs.robot();
        let cs = CollisionScene::from_urdf(
            robot,
            &panda_urdf(),
            vec![sphere_at("far", [5.0, 5.0, 5.0], 0.1)],
            0.02,
            0.0,
        )
        .unwrap();
        let theta = [1.0, 0.5, 2.0];
        let opts = PlannerOptions::default();
        let a = plan(&fs, &theta, &PANDA_HOME, &goal(), T, None, &opts).unwrap();
        let b = plan_with_collisions(&fs, &theta, &PANDA_HOME, &goal(), T, None, &opts, Some(&cs)).unwrap();
        assert_eq!(a.xi, b.xi);
        assert_eq!((a.status, a.iterations), (b.status, b.iterations));
        assert!(a.min_distance.is_none() && b.min_distance.unwrap() > 4.0);
    }

    #[test]
    fn the_joint_margin_holds_where_the_optimum_wants_the_limit() {
        let (fs, start, goal) = limit_scene(panda());
        let hi = fs.robot().joint_limits()[0].1;
        let cs = CollisionScene::from_urdf(fs.robot(), &panda_urdf(), vec![], 0.02, 0.05).unwrap();
        let p = plan_with_collisions(
            &fs,
            &[-5.0],
            &start,
            &goal,
            8,
            None,
            &PlannerOptions::default(),
            Some(&cs),
        )
        .unwrap();
        assert_eq!(p.status, PlanStatus::Converged);
        for t in 1..7 {
            let v = p.xi.waypoint(t)[0];
            assert!((v - (hi - 0.05)).abs() < 1e-9, "waypoint {t}: joint 0 at {v}");
        }
    }

    #[test]
    fn a_scene_for_another_robot_is_refused() {
        let fs = scene();
        let other = Robot::from_urdf_file(&panda_urdf(), "panda_link7").unwrap();
        let cs = CollisionScene::from_urdf(&other, &panda_urdf(), vec![], 0.02, 0.0).unwrap();
        let r = plan_with_collisions(
            &fs,
            &[1.0, 0.0, 0.0],
            &PANDA_HOME,
            &goal(),
            T,
            None,
            &PlannerOptions::default(),
            Some(&cs),
        );
        assert!(matches!(r, Err(Error::Value { arg: "collision", .. })));
    }
}
