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
//! limits with the trust region |x - x_k|_inf <= Delta. When the model's
//! unconstrained minimiser lies inside the box (and clear of the collision
//! rows) it is the step, for one banded Cholesky factorisation; otherwise a
//! primal-dual interior-point method that keeps the block-tridiagonal
//! structure solves the QP (`ipm`), with Clarabel as the fallback.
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
//! `SEGMENT_SUBSTEPS - 1` evenly spaced points of each segment (the eighths;
//! the midpoint alone let plans swing through objects between it and a
//! waypoint), and the joint limits are pulled in by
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

//!
//! Stage 7 of the pipeline: `problem` builds the convex model (with the
//! block-tridiagonal Hessian of `tridiagonal`), `qp` solves one step (by
//! `ipm`, or Clarabel),
//! `sqp` is the trust-region loop, `collisions` the obstacle rows; this
//! file holds the options, the result and the entry points.

mod collisions;
mod ipm;
mod problem;
mod qp;
mod sqp;
mod tridiagonal;

use collisions::Collide;
pub use collisions::{COLLISION_TOLERANCE, SEGMENT_SUBSTEPS};
use problem::Problem;

use crate::collision::CollisionScene;
use crate::error::{check_finite, check_len, check_positive, Error, Num, Result};
use crate::features::FeatureSet;
use crate::interrupt;
use crate::limits::{at_most, check_magnitude, MAX_ITERATIONS};
use crate::trajectory::Trajectory;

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
    /// and the segments' inner points at k / [`SEGMENT_SUBSTEPS`] (None
    /// without one, or without obstacles).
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::Feature;
    use crate::kinematics::Robot;
    use crate::test_support::{panda, PANDA_HOME};

    pub(super) const T: usize = 20;

    pub(super) fn goal() -> [f64; 7] {
        let mut g = PANDA_HOME;
        g[0] += 1.0;
        g[1] += 0.3;
        g
    }

    pub(super) fn line() -> Trajectory {
        Trajectory::straight_line(&PANDA_HOME, &goal(), T).unwrap()
    }

    /// A Panda turning across the table past a laptop and a vase placed a few
    /// centimetres off the end-effector path of the straight line, plus
    /// efficiency (a segment feature).
    pub(super) fn scene() -> FeatureSet {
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
    pub(super) fn limit_scene(robot: Robot) -> (FeatureSet, [f64; 7], [f64; 7]) {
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

    pub(super) fn within_limits(robot: &Robot, xi: &Trajectory) {
        for (t, q) in xi.waypoints().enumerate() {
            for (j, (v, (lo, hi))) in q.iter().zip(robot.joint_limits()).enumerate() {
                assert!(
                    lo <= v && v <= hi,
                    "waypoint {t} joint {j}: {v} outside [{lo}, {hi}]"
                );
            }
        }
    }

    pub(super) fn min_distance(fs: &FeatureSet, xi: &Trajectory, object: usize) -> f64 {
        let o = fs.objects()[object];
        xi.waypoints()
            .map(|q| (fs.robot().ee_pose(q).unwrap().translation.vector - o).norm())
            .fold(f64::INFINITY, f64::min)
    }

    /// Gradient of the total cost with respect to the interior waypoints,
    /// independently of the planner: phi_and_jacobian and the closed-form
    /// smoothness gradient.
    pub(super) fn total_gradient(fs: &FeatureSet, theta: &[f64], xi: &Trajectory, w_s: f64) -> Vec<f64> {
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
    pub(super) fn assert_kkt(fs: &FeatureSet, theta: &[f64], p: &Plan, w_s: f64) -> usize {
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
}
