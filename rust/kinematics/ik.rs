//! Inverse kinematics by damped least squares with restarts: the one IK
//! descent, used by `Robot::ik` and by the diagnosis' shifted trajectories.

use std::f64::consts::PI;

use nalgebra::{Isometry3, Matrix6, Matrix6xX, Rotation3, UnitQuaternion, Vector3, Vector6};

use super::*;
use crate::error::{check_finite, check_len, check_positive, Error, Num, Result};
use crate::interrupt;
use crate::rng::SplitMix64;

/// Options of [`Robot::ik`].
#[derive(Debug, Clone, PartialEq)]
pub struct IkOptions {
    /// Total budget of damped-least-squares iterations, shared by the first
    /// attempt from the seed and by the restarts near it. Default 200.
    pub max_iterations: usize,
    /// Success when the end-effector position is within this distance of the
    /// target, in metres. Default 1e-5.
    pub position_tolerance: f64,
    /// Success (when an orientation is requested) when the rotation angle
    /// between the end-effector and target orientations is below this, in
    /// radians. Default 1e-4.
    pub orientation_tolerance: f64,
    /// Initial damping `lambda` of the damped least-squares step; it is then
    /// adapted Levenberg-Marquardt style (halved after a step that reduces
    /// the error, multiplied by 4 after one that does not). Default 0.05.
    pub damping: f64,
    /// Metres per radian: how much one radian of orientation error weighs
    /// against one metre of position error in the step and in the error that
    /// is minimised. Default 0.3.
    pub orientation_weight: f64,
}

impl Default for IkOptions {
    fn default() -> Self {
        IkOptions {
            max_iterations: 200,
            position_tolerance: 1e-5,
            orientation_tolerance: 1e-4,
            damping: 0.05,
            orientation_weight: 0.3,
        }
    }
}

/// A successful inverse-kinematics result.
#[derive(Debug, Clone, PartialEq)]
pub struct IkSolution {
    /// Joint values, within the joint limits.
    pub q: Vec<f64>,
    /// Iterations used, over all attempts.
    pub iterations: usize,
    /// Distance from the end-effector to the target, in metres.
    pub position_error: f64,
    /// Rotation angle between the end-effector and the target orientation, in
    /// radians (0 when no orientation was requested).
    pub orientation_error: f64,
}

// Inverse-kinematics internals.
/// Restarts (after the attempt from the seed) tried while the budget lasts.
const IK_RESTARTS: usize = 6;
/// How many of those start near the seed (the rest sample the joint ranges).
const IK_NEAR_RESTARTS: usize = 2;
/// Bounds of the adaptive damping.
const LAMBDA_MIN: f64 = 1e-6;
const LAMBDA_MAX: f64 = 1e3;
/// Task-space error fed to one step is capped to these magnitudes.
const MAX_POSITION_STEP: f64 = 0.2;
const MAX_ROTATION_STEP: f64 = 0.5;
/// Largest change of any joint in one step (rad or m); bigger steps are scaled down.
const MAX_JOINT_STEP: f64 = 0.5;
/// Accepted steps in a row with negligible progress before an attempt is
/// declared stalled (and a restart tried).
const STALL_STEPS: usize = 10;
/// "Negligible progress": the step removed less than this fraction of the error.
const STALL_RELATIVE_GAIN: f64 = 1e-4;

impl Robot {
    /// Inverse kinematics by damped least squares.
    ///
    /// Drives the end-effector origin to `target` (and, if given, its
    /// orientation to `orientation`), both in the root-link frame, starting
    /// from `seed` (clamped into the joint limits). Each iteration takes
    /// `dq = J^T (J J^T + lambda^2 I)^-1 e`, where `e` is the position error
    /// (3 rows) or the position error and `orientation_weight` times the
    /// rotation-log orientation error (6 rows), capped in size; joints at a
    /// limit that the step would push further out are removed from the step,
    /// the step is scaled so no joint moves more than 0.5, and the iterate is
    /// clamped into the limits. A step is accepted only if it reduces the
    /// (weighted) error; `lambda` is adapted after each step. If the attempt
    /// from the seed stalls (local minimum, often created by a limit), up to
    /// six restarts are tried while the `max_iterations` budget lasts: two
    /// from deterministic perturbations of the seed, then draws spread over
    /// the joint ranges. Results are deterministic.
    ///
    /// Fails with `Error::Unreachable` if no attempt gets within tolerance.
    pub fn ik(
        &self,
        target: &Vector3<f64>,
        orientation: Option<&Rotation3<f64>>,
        seed: &[f64],
        opts: &IkOptions,
    ) -> Result<IkSolution> {
        check_len("seed", seed, self.dof())?;
        check_finite("seed", seed)?;
        check_finite("target", target.as_slice())?;
        if let Some(r) = orientation {
            check_finite("orientation", r.matrix().as_slice())?;
            // A Rotation3 built unchecked may hold any matrix; its quaternion
            // would silently be some other rotation.
            let m = r.matrix();
            if (m.transpose() * m - nalgebra::Matrix3::identity()).norm() > 1e-6 || m.determinant() < 0.0 {
                return Err(Error::Value {
                    arg: "orientation",
                    problem: "not a rotation matrix (orthonormal, determinant +1)".into(),
                });
            }
        }
        validate_options(opts)?;

        let goal = Goal::new(
            *target,
            orientation.map(UnitQuaternion::from_rotation_matrix),
            opts.orientation_weight,
        );
        let mut ws = IkWorkspace::new(self);
        let out = self.ik_in(&goal, seed, opts, &mut ws, false);
        if out.converged {
            return Ok(IkSolution {
                q: ws.q.clone(),
                iterations: out.iterations,
                position_error: out.position_error,
                orientation_error: out.orientation_error,
            });
        }
        let orientation_part = if goal.orientation.is_some() {
            format!(", orientation error {:.3e} rad", out.orientation_error)
        } else {
            String::new()
        };
        Err(Error::Unreachable(format!(
            "remaining position error {:.3e} m{orientation_part} after {} iterations; \
             target [{:.4}, {:.4}, {:.4}]",
            out.position_error, out.iterations, target.x, target.y, target.z
        )))
    }

    /// The body of [`Robot::ik`] on validated inputs, in a reused workspace
    /// (no heap allocation). On success `ws.q` holds the solution and
    /// `ws.frames` its forward kinematics; on failure the outcome carries the
    /// best attempt's errors and `ws.q` / `ws.frames` its final iterate. `seed_forwarded` says that `ws.frames` already
    /// holds the forward kinematics of `seed`, which is then within the limits.
    pub(crate) fn ik_in(
        &self,
        goal: &Goal,
        seed: &[f64],
        opts: &IkOptions,
        ws: &mut IkWorkspace,
        seed_forwarded: bool,
    ) -> IkOutcome {
        ws.seed.copy_from_slice(seed);
        self.clamp_to_limits(&mut ws.seed);
        debug_assert!(!seed_forwarded || ws.seed == seed);
        let mut rng = SplitMix64(0x5eed_0f1c_2024);
        let mut used = 0;
        let mut best: Option<IkOutcome> = None;

        for attempt in 0..=IK_RESTARTS {
            let forwarded = attempt == 0 && seed_forwarded;
            if attempt == 0 {
                ws.start.copy_from_slice(&ws.seed);
            } else {
                if used >= opts.max_iterations {
                    break;
                }
                self.restart_point(&ws.seed, attempt, &mut rng, &mut ws.start);
            }
            let budget = opts.max_iterations - used;
            let mut out = self.dls(goal, budget, opts, ws, forwarded);
            used += out.iterations;
            out.iterations = used;
            if out.converged {
                return out;
            }
            if best.as_ref().is_none_or(|b| out.cost < b.cost) {
                best = Some(out);
                ws.best.copy_from_slice(&ws.q);
            }
        }
        // Hand back the best attempt's iterate (and its forward kinematics),
        // so that a caller that must place an unreachable waypoint somewhere
        // uses this IK's own best effort rather than a second descent.
        if best.is_some() {
            ws.q.copy_from_slice(&ws.best);
            self.forward(&ws.q, &mut ws.frames);
        }
        let mut out = best.unwrap_or(IkOutcome {
            converged: false,
            iterations: 0,
            cost: f64::INFINITY,
            position_error: f64::NAN,
            orientation_error: 0.0,
        });
        out.iterations = used;
        out
    }

    /// Start of restart `attempt` (1-based). The first `IK_NEAR_RESTARTS`
    /// move each joint of the seed uniformly within +-0.3*attempt rad
    /// (revolute) or 0.1*attempt of its range (prismatic); later ones draw
    /// each joint uniformly within its limits (the seed +-pi, or +-0.5 m, for
    /// unlimited joints), which escapes local minima created by the limits.
    fn restart_point(&self, seed: &[f64], attempt: usize, rng: &mut SplitMix64, out: &mut [f64]) {
        let near = attempt <= IK_NEAR_RESTARTS;
        let scale = attempt as f64;
        for (i, v) in out.iter_mut().enumerate() {
            let (lo, hi) = self.joint_limits[i];
            let u = rng.next_f64();
            let range_is_finite = (hi - lo).is_finite();
            *v = match (self.joint_kinds[i], near, range_is_finite) {
                (_, false, true) => lo + u * (hi - lo),
                (JointKind::Revolute, true, _) => seed[i] + 0.3 * scale * (2.0 * u - 1.0),
                (JointKind::Revolute, false, false) => seed[i] + PI * (2.0 * u - 1.0),
                (JointKind::Prismatic, true, true) => seed[i] + 0.1 * scale * (hi - lo) * (2.0 * u - 1.0),
                (JointKind::Prismatic, true, false) => seed[i] + 0.05 * scale * (2.0 * u - 1.0),
                (JointKind::Prismatic, false, false) => seed[i] + 0.5 * (2.0 * u - 1.0),
            }
            .clamp(lo, hi);
        }
    }

    /// One damped-least-squares attempt from `ws.start`; leaves the final
    /// iterate in `ws.q` and its forward kinematics in `ws.frames` (which
    /// already hold those of the start when `forwarded`).
    fn dls(
        &self,
        goal: &Goal,
        budget: usize,
        opts: &IkOptions,
        ws: &mut IkWorkspace,
        forwarded: bool,
    ) -> IkOutcome {
        let n = self.dof();
        ws.q.copy_from_slice(&ws.start);
        if !forwarded {
            self.forward(&ws.q, &mut ws.frames);
        }
        let mut err = goal.error(ws.frames.ee());
        let mut lambda = opts.damping.max(LAMBDA_MIN);
        let mut slow_steps = 0;
        let mut iterations = 0;

        while iterations < budget && !interrupt::requested() {
            if err.converged(opts) {
                break;
            }
            iterations += 1;

            ws.frames.jacobian_into(self, &mut ws.jac);
            for c in 0..n {
                for r in 3..6 {
                    ws.jac[(r, c)] = match goal.orientation {
                        Some(_) => ws.jac[(r, c)] * goal.weight,
                        None => 0.0,
                    };
                }
            }
            let e = err.step_target(goal);

            let mut ok = dls_step(&ws.jac, &e, lambda, &mut ws.dq);
            if ok {
                // Joints sitting at a limit that the step pushes further out
                // are frozen, and the step recomputed without them.
                // Repeat until no frozen joint is pushed outward (at most n rounds).
                for _ in 0..n {
                    let mut blocked = false;
                    for (i, &(lo, hi)) in self.joint_limits.iter().enumerate() {
                        let d = ws.dq[i];
                        if (d < 0.0 && ws.q[i] <= lo) || (d > 0.0 && ws.q[i] >= hi) {
                            ws.jac.column_mut(i).fill(0.0);
                            blocked = true;
                        }
                    }
                    if !blocked {
                        break;
                    }
                    ok = dls_step(&ws.jac, &e, lambda, &mut ws.dq);
                    if !ok {
                        break;
                    }
                }
            }
            if ok {
                let largest = ws.dq.iter().fold(0.0_f64, |m, d| m.max(d.abs()));
                let scale = if largest > MAX_JOINT_STEP {
                    MAX_JOINT_STEP / largest
                } else {
                    1.0
                };
                for i in 0..n {
                    let (lo, hi) = self.joint_limits[i];
                    ws.q_trial[i] = (ws.q[i] + scale * ws.dq[i]).clamp(lo, hi);
                }
                self.forward(&ws.q_trial, &mut ws.frames_trial);
                let trial = goal.error(ws.frames_trial.ee());
                if trial.cost < err.cost {
                    if err.cost - trial.cost <= STALL_RELATIVE_GAIN * err.cost {
                        slow_steps += 1;
                    } else {
                        slow_steps = 0;
                    }
                    std::mem::swap(&mut ws.q, &mut ws.q_trial);
                    std::mem::swap(&mut ws.frames, &mut ws.frames_trial);
                    err = trial;
                    lambda = (lambda * 0.5).max(LAMBDA_MIN);
                    if slow_steps >= STALL_STEPS {
                        break;
                    }
                    continue;
                }
            }
            lambda *= 4.0;
            if lambda > LAMBDA_MAX {
                break;
            }
        }
        IkOutcome {
            converged: err.converged(opts),
            iterations,
            cost: err.cost,
            position_error: err.position.norm(),
            orientation_error: err.angle,
        }
    }
}

pub(crate) fn validate_options(opts: &IkOptions) -> Result<()> {
    check_positive("position_tolerance", opts.position_tolerance)?;
    check_positive("orientation_tolerance", opts.orientation_tolerance)?;
    check_positive("orientation_weight", opts.orientation_weight)?;
    crate::limits::at_most(
        "max_iterations",
        opts.max_iterations,
        crate::limits::MAX_ITERATIONS,
    )?;
    if !(opts.damping.is_finite() && opts.damping >= 0.0) {
        return Err(Error::Value {
            arg: "damping",
            problem: format!("must be non-negative and finite, got {}", Num(opts.damping)),
        });
    }
    Ok(())
}

/// Solve `dq = J^T (J J^T + lambda^2 I)^-1 e`. Returns false if the system
/// could not be factorised.
fn dls_step(jac: &Matrix6xX<f64>, e: &Vector6<f64>, lambda: f64, dq: &mut [f64]) -> bool {
    let mut a: Matrix6<f64> = Matrix6::zeros();
    for c in 0..jac.ncols() {
        let col = jac.fixed_view::<6, 1>(0, c);
        a += col * col.transpose();
    }
    for i in 0..6 {
        a[(i, i)] += lambda * lambda;
    }
    let Some(chol) = a.cholesky() else {
        return false;
    };
    let y = chol.solve(e);
    for (i, d) in dq.iter_mut().enumerate() {
        *d = jac.column(i).dot(&y);
    }
    dq.iter().all(|d| d.is_finite())
}

/// What [`Robot::ik`] drives the end effector to.
pub(crate) struct Goal {
    position: Vector3<f64>,
    orientation: Option<UnitQuaternion<f64>>,
    weight: f64,
}

struct TaskError {
    position: Vector3<f64>,
    /// World-frame rotation vector `log(R_target R_ee^T)`.
    rotation: Vector3<f64>,
    angle: f64,
    /// `|e_p|^2 + (weight * |e_o|)^2`, the quantity minimised.
    cost: f64,
}

impl Goal {
    pub(crate) fn new(position: Vector3<f64>, orientation: Option<UnitQuaternion<f64>>, weight: f64) -> Self {
        Goal {
            position,
            orientation,
            weight,
        }
    }

    fn error(&self, ee: &Isometry3<f64>) -> TaskError {
        let position = self.position - ee.translation.vector;
        let (rotation, angle) = match &self.orientation {
            Some(target) => {
                let r = target * ee.rotation.inverse();
                (r.scaled_axis(), r.angle())
            }
            None => (Vector3::zeros(), 0.0),
        };
        let cost = position.norm_squared() + (self.weight * angle).powi(2);
        TaskError {
            position,
            rotation,
            angle,
            cost,
        }
    }
}

impl TaskError {
    fn converged(&self, opts: &IkOptions) -> bool {
        self.position.norm() < opts.position_tolerance && self.angle < opts.orientation_tolerance
    }

    /// The error one step aims to remove: weighted and capped in size.
    fn step_target(&self, goal: &Goal) -> Vector6<f64> {
        let cap = |v: Vector3<f64>, max: f64| {
            let n = v.norm();
            if n > max {
                v * (max / n)
            } else {
                v
            }
        };
        let p = cap(self.position, MAX_POSITION_STEP);
        let r = if goal.orientation.is_some() {
            cap(self.rotation, MAX_ROTATION_STEP) * goal.weight
        } else {
            Vector3::zeros()
        };
        Vector6::new(p.x, p.y, p.z, r.x, r.y, r.z)
    }
}

/// How an IK attempt (or a whole solve, over its attempts) ended.
#[derive(Debug, Clone, Copy)]
pub(crate) struct IkOutcome {
    pub(crate) converged: bool,
    pub(crate) iterations: usize,
    pub(crate) cost: f64,
    pub(crate) position_error: f64,
    pub(crate) orientation_error: f64,
}

/// Storage of [`Robot::ik_in`], allocated once and reused across solves.
pub(crate) struct IkWorkspace {
    /// Forward kinematics of `q`.
    pub(crate) frames: Frames,
    frames_trial: Frames,
    jac: Matrix6xX<f64>,
    /// The current (after a solve, the final) iterate.
    pub(crate) q: Vec<f64>,
    q_trial: Vec<f64>,
    dq: Vec<f64>,
    seed: Vec<f64>,
    start: Vec<f64>,
    /// The final iterate of the best failed attempt so far.
    best: Vec<f64>,
}

impl IkWorkspace {
    pub(crate) fn new(robot: &Robot) -> Self {
        let n = robot.dof();
        IkWorkspace {
            frames: robot.new_frames(),
            frames_trial: robot.new_frames(),
            jac: Matrix6xX::zeros(n),
            q: vec![0.0; n],
            q_trial: vec![0.0; n],
            dq: vec![0.0; n],
            seed: vec![0.0; n],
            start: vec![0.0; n],
            best: vec![0.0; n],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::*;
    use rand::rngs::StdRng;
    use rand::{Rng, SeedableRng};
    use std::f64::consts::PI;

    fn ik_round_trips(robot: &Robot, with_orientation: bool, seed: u64) {
        let mut rng = StdRng::seed_from_u64(seed);
        let opts = IkOptions::default();
        let trials = 60;
        let mut total_iterations = 0;
        for _ in 0..trials {
            let q_true = random_q(robot, &mut rng);
            let pose = robot.ee_pose(&q_true).unwrap();
            let target = pose.translation.vector;
            let rot = pose.rotation.to_rotation_matrix();
            let seed_q: Vec<f64> = q_true.iter().map(|v| v + rng.random_range(-0.3..0.3)).collect();
            let sol = robot
                .ik(&target, with_orientation.then_some(&rot), &seed_q, &opts)
                .unwrap_or_else(|e| panic!("IK failed from {seed_q:?} to {q_true:?}: {e}"));
            total_iterations += sol.iterations;
            for (v, &(lo, hi)) in sol.q.iter().zip(robot.joint_limits()) {
                assert!(*v >= lo && *v <= hi, "solution outside limits");
            }
            // Independent check through FK.
            let reached = robot.ee_pose(&sol.q).unwrap();
            let pos_err = (reached.translation.vector - target).norm();
            assert!(pos_err < opts.position_tolerance, "position error {pos_err}");
            assert!((pos_err - sol.position_error).abs() < 1e-12);
            if with_orientation {
                let ang = reached.rotation.angle_to(&pose.rotation);
                assert!(ang < opts.orientation_tolerance, "orientation error {ang}");
            }
        }
        assert!(total_iterations > 0);
    }

    #[test]
    fn ik_round_trip_position_panda() {
        ik_round_trips(&panda(), false, 10);
    }

    #[test]
    fn ik_round_trip_pose_panda() {
        ik_round_trips(&panda(), true, 11);
    }

    #[test]
    fn ik_round_trip_position_kuka() {
        ik_round_trips(&kuka(), false, 12);
    }

    #[test]
    fn ik_round_trip_pose_kuka() {
        ik_round_trips(&kuka(), true, 13);
    }

    #[test]
    fn ik_unreachable_target() {
        let robot = panda();
        let target = Vector3::new(5.0, 0.0, 0.5);
        let seed = [0.0, -0.5, 0.0, -2.0, 0.0, 1.5, 0.8];
        let err = robot.ik(&target, None, &seed, &IkOptions::default()).unwrap_err();
        match &err {
            Error::Unreachable(msg) => {
                assert!(msg.contains("position error"), "{msg}");
                assert!(msg.contains("5.0000"), "{msg}");
            }
            other => panic!("expected Unreachable, got {other:?}"),
        }
        // And with an orientation.
        let rot = Rotation3::identity();
        let err = robot
            .ik(&target, Some(&rot), &seed, &IkOptions::default())
            .unwrap_err();
        assert!(matches!(err, Error::Unreachable(_)), "{err:?}");
    }

    #[test]
    fn ik_validates_inputs_and_clamps_seed() {
        let robot = panda();
        let opts = IkOptions::default();
        let target = Vector3::new(0.4, 0.1, 0.4);
        let err = robot.ik(&target, None, &[0.0; 6], &opts).unwrap_err();
        assert!(matches!(err, Error::Shape { arg: "seed", .. }), "{err:?}");
        let mut bad = [0.0; 7];
        bad[2] = f64::NAN;
        let err = robot.ik(&target, None, &bad, &opts).unwrap_err();
        assert!(matches!(err, Error::NonFinite { arg: "seed" }), "{err:?}");
        let nan_target = Vector3::new(0.4, f64::INFINITY, 0.4);
        let err = robot.ik(&nan_target, None, &[0.0; 7], &opts).unwrap_err();
        assert!(matches!(err, Error::NonFinite { arg: "target" }), "{err:?}");
        let bad_opts = IkOptions {
            position_tolerance: 0.0,
            ..IkOptions::default()
        };
        let err = robot.ik(&target, None, &[0.0; 7], &bad_opts).unwrap_err();
        assert!(matches!(err, Error::Value { .. }), "{err:?}");

        // A seed far outside the limits is clamped, and IK still succeeds.
        let seed = [10.0, -10.0, 10.0, 10.0, -10.0, 10.0, -10.0];
        let sol = robot.ik(&target, None, &seed, &opts).unwrap();
        let reached = robot.ee_pose(&sol.q).unwrap().translation.vector;
        assert!((reached - target).norm() < opts.position_tolerance);
        for (v, &(lo, hi)) in sol.q.iter().zip(robot.joint_limits()) {
            assert!(*v >= lo && *v <= hi);
        }
    }

    const PLANAR: &str = r#"<robot name="planar">
        <link name="base"/><link name="upper"/><link name="fore"/><link name="tip"/>
        <joint name="shoulder" type="revolute">
          <parent link="base"/><child link="upper"/>
          <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="0 0 1"/>
          <limit lower="-3" upper="3" effort="1" velocity="1"/>
        </joint>
        <joint name="elbow" type="revolute">
          <parent link="upper"/><child link="fore"/>
          <origin xyz="0.7 0 0" rpy="0 0 0"/><axis xyz="0 0 1"/>
          <limit lower="-2.5" upper="2.5" effort="1" velocity="1"/>
        </joint>
        <joint name="tool" type="fixed">
          <parent link="fore"/><child link="tip"/>
          <origin xyz="0.4 0 0" rpy="0 0 0"/>
        </joint>
    </robot>"#;

    #[test]
    fn planar_two_link_closed_form() {
        let robot = Robot::from_urdf_str(PLANAR, "tip").unwrap();
        assert_eq!(robot.dof(), 2);
        assert_eq!(robot.joint_names(), ["shoulder", "elbow"]);
        assert_eq!(robot.joint_limits(), [(-3.0, 3.0), (-2.5, 2.5)]);
        assert_eq!(robot.link_names(), ["base", "upper", "fore", "tip"]);
        let (l1, l2) = (0.7, 0.4);
        let mut rng = StdRng::seed_from_u64(5);
        for _ in 0..100 {
            let q = random_q(&robot, &mut rng);
            let (q1, q2) = (q[0], q[1]);
            let x = l1 * q1.cos() + l2 * (q1 + q2).cos();
            let y = l1 * q1.sin() + l2 * (q1 + q2).sin();
            let ee = robot.ee_pose(&q).unwrap();
            assert!((ee.translation.vector - Vector3::new(x, y, 0.0)).norm() < 1e-12);
            let heading = (ee.rotation * Vector3::x())
                .y
                .atan2((ee.rotation * Vector3::x()).x);
            let diff = (heading - (q1 + q2) + PI).rem_euclid(2.0 * PI) - PI;
            assert!(diff.abs() < 1e-12);
            let p = robot.link_positions(&q).unwrap();
            assert!((p[2] - Vector3::new(l1 * q1.cos(), l1 * q1.sin(), 0.0)).norm() < 1e-12);
            // Closed-form Jacobian.
            let j = robot.jacobian(&q).unwrap();
            let expected = nalgebra::Matrix6x2::new(
                -y,
                -l2 * (q1 + q2).sin(),
                x,
                l2 * (q1 + q2).cos(),
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
                1.0,
                1.0,
            );
            assert!((&j - expected).norm() < 1e-12, "{j} vs {expected}");
        }
        // IK on the planar arm (position only; 2 DOF for a reachable point).
        let target = Vector3::new(0.5, 0.6, 0.0);
        let sol = robot
            .ik(&target, None, &[0.3, 0.5], &IkOptions::default())
            .unwrap();
        let reached = robot.ee_pose(&sol.q).unwrap().translation.vector;
        assert!((reached - target).norm() < 1e-5);
        // Beyond reach (l1 + l2 = 1.1).
        let far = Vector3::new(1.5, 0.0, 0.0);
        assert!(matches!(
            robot.ik(&far, None, &[0.3, 0.5], &IkOptions::default()),
            Err(Error::Unreachable(_))
        ));
    }

    #[test]
    fn an_orientation_that_is_not_a_rotation_is_refused() {
        let robot = Robot::from_urdf_str(PLANAR, "tip").unwrap();
        let target = Vector3::new(0.5, 0.5, 0.0);
        for m in [
            nalgebra::Matrix3::from_diagonal(&Vector3::new(2.0, 1.0, 1.0)),
            nalgebra::Matrix3::from_diagonal(&Vector3::new(-1.0, 1.0, 1.0)),
            nalgebra::Matrix3::from_element(f64::NAN),
        ] {
            let r = Rotation3::from_matrix_unchecked(m);
            let got = robot.ik(&target, Some(&r), &[0.1, 0.2], &IkOptions::default());
            assert!(
                matches!(
                    got,
                    Err(Error::Value {
                        arg: "orientation",
                        ..
                    }) | Err(Error::NonFinite { .. })
                ),
                "{got:?}"
            );
        }
    }
}
