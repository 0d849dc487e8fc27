//! Serial-chain kinematics for a robot arm described by a URDF.
//!
//! `urdf-rs` is used only to parse the XML; the chain extraction, forward
//! kinematics, geometric Jacobian and inverse kinematics are implemented here.
//!
//! Conventions (the URDF ones):
//! * the frame of a joint's child link is `T_parent * Trans(xyz) * R(rpy) * motion(q)`,
//!   with `R(rpy) = Rz(yaw) * Ry(pitch) * Rx(roll)`;
//! * the joint axis is expressed in the joint frame (after the origin transform);
//! * every pose reported here is the pose of a *link frame* (not of a centre of
//!   mass or a visual), expressed in the frame of the root link of the URDF tree.
//!
//! The inner loop (`Robot::forward` followed by `Frames::jacobian_into`)
//! performs no heap allocation: all storage lives in a [`Frames`] workspace
//! created once with [`Robot::new_frames`].

use std::collections::HashMap;
use std::f64::consts::PI;
use std::path::Path;

use nalgebra::{
    Isometry3, Matrix6, Matrix6xX, Rotation3, Translation3, Unit, UnitQuaternion, Vector3, Vector6,
};

use crate::error::{check_finite, check_len, check_positive, Error, Num, Result};
use crate::interrupt;
use crate::limits::{MAX_JOINTS, MAX_URDF_BYTES, MAX_URDF_DEPTH};
use crate::trajectory::MAX_JOINT_VALUE;

/// The kind of a movable joint in the chain. Continuous joints are
/// `Revolute` with limits `(-inf, inf)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JointKind {
    Revolute,
    Prismatic,
}

/// What a chain step does after its fixed origin transform.
#[derive(Debug, Clone, Copy)]
enum Motion {
    Fixed,
    Revolute(Unit<Vector3<f64>>),
    /// Revolute about the joint frame's z axis (`sign` 1) or its negative
    /// (`sign` -1), as every Panda and iiwa joint is: the same rotation as
    /// `Revolute(sign * z)`, applied with the zero terms of the products left out.
    RevoluteZ {
        sign: f64,
    },
    Prismatic(Unit<Vector3<f64>>),
}

impl Motion {
    /// `RevoluteZ` for an axis that is exactly +z or -z, else `Revolute`.
    fn revolute(axis: Unit<Vector3<f64>>) -> Motion {
        if axis.x == 0.0 && axis.y == 0.0 && axis.z.abs() == 1.0 {
            Motion::RevoluteZ { sign: axis.z }
        } else {
            Motion::Revolute(axis)
        }
    }
}

/// One URDF joint on the path from the root link to the end-effector link.
#[derive(Debug, Clone)]
struct Step {
    /// `Trans(xyz) * R(rpy)` of the joint's `<origin>`.
    origin: Isometry3<f64>,
    /// Which components of `origin` are exactly zero, so that composing
    /// with it can leave their terms out.
    sparsity: Sparsity,
    motion: Motion,
}

/// The exact zeros of a step's origin: its translation is zero or along x,
/// y or z only, its rotation is the identity or about x or z only. Composing with a
/// sparse origin leaves out the products with those zeros, in the order of
/// nalgebra's general products, so the result is the same to the last bit
/// (up to the sign of a zero).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Sparsity {
    translation: TranslationKind,
    rotation: RotationKind,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum TranslationKind {
    Zero,
    AlongX,
    AlongY,
    AlongZ,
    General,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum RotationKind {
    Identity,
    AboutX,
    AboutZ,
    General,
}

impl Sparsity {
    #[cfg(test)]
    const GENERAL: Sparsity = Sparsity {
        translation: TranslationKind::General,
        rotation: RotationKind::General,
    };

    fn of(origin: &Isometry3<f64>) -> Sparsity {
        let v = origin.translation.vector;
        let r = origin.rotation;
        let translation = match (v.x == 0.0, v.y == 0.0, v.z == 0.0) {
            (true, true, true) => TranslationKind::Zero,
            (false, true, true) => TranslationKind::AlongX,
            (true, false, true) => TranslationKind::AlongY,
            (true, true, false) => TranslationKind::AlongZ,
            _ => TranslationKind::General,
        };
        let rotation = match (r.i == 0.0, r.j == 0.0, r.k == 0.0) {
            (true, true, true) if r.w == 1.0 => RotationKind::Identity,
            (false, true, true) => RotationKind::AboutX,
            (true, true, false) => RotationKind::AboutZ,
            _ => RotationKind::General,
        };
        Sparsity {
            translation,
            rotation,
        }
    }
}

/// A serial kinematic chain from the root link of a URDF to a chosen
/// end-effector link.
#[derive(Debug, Clone)]
pub struct Robot {
    /// Every joint on the chain (fixed ones included), root to tip.
    steps: Vec<Step>,
    joint_names: Vec<String>,
    joint_kinds: Vec<JointKind>,
    joint_limits: Vec<(f64, f64)>,
    link_names: Vec<String>,
}

/// Preallocated workspace filled by [`Robot::forward`].
///
/// Holds, in the root-link frame: the pose of each movable joint's frame
/// (after its origin transform, i.e. the frame in which its axis is given,
/// before the joint's own motion), the unit axis of each movable joint, and the
/// pose of every link on the chain (root first, end-effector last).
#[derive(Debug, Clone)]
pub struct Frames {
    joint_frames: Vec<Isometry3<f64>>,
    joint_axes: Vec<Vector3<f64>>,
    link_poses: Vec<Isometry3<f64>>,
}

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
    /// Load the chain from the root link of the URDF file at `path` to `ee_link`.
    pub fn from_urdf_file(path: &Path, ee_link: &str) -> Result<Robot> {
        let cannot_read =
            |e: std::io::Error| Error::Urdf(format!("cannot read URDF file '{}': {e}", path.display()));
        let file = std::fs::File::open(path).map_err(cannot_read)?;
        // Read at most one byte past the bound, so a huge file is refused
        // without reading it whole.
        let mut xml = String::new();
        std::io::Read::read_to_string(
            &mut std::io::Read::take(file, MAX_URDF_BYTES as u64 + 1),
            &mut xml,
        )
        .map_err(cannot_read)?;
        let model =
            parse_urdf(&xml).map_err(|e| Error::Urdf(format!("URDF file '{}': {e}", path.display())))?;
        Robot::from_model(&model, ee_link)
    }

    /// Load the chain from the root link of the URDF in `xml` to `ee_link`.
    pub fn from_urdf_str(xml: &str, ee_link: &str) -> Result<Robot> {
        let model = parse_urdf(xml).map_err(Error::Urdf)?;
        Robot::from_model(&model, ee_link)
    }

    fn from_model(model: &urdf_rs::Robot, ee_link: &str) -> Result<Robot> {
        check_unique("link", model.links.iter().map(|l| l.name.as_str()))?;
        check_unique("joint", model.joints.iter().map(|j| j.name.as_str()))?;
        if !model.links.iter().any(|l| l.name == ee_link) {
            return Err(Error::UnknownName {
                kind: "link",
                name: ee_link.to_string(),
                hint: link_hint(model),
            });
        }
        let known = |name: &str| model.links.iter().any(|l| l.name == name);

        // The joint above each link.
        let mut parent_joint: HashMap<&str, usize> = HashMap::new();
        for (i, joint) in model.joints.iter().enumerate() {
            for link in [&joint.parent.link, &joint.child.link] {
                if !known(link) {
                    return Err(Error::Urdf(format!(
                        "joint '{}' refers to link '{link}', which is not defined",
                        joint.name
                    )));
                }
            }
            if let Some(other) = parent_joint.insert(&joint.child.link, i) {
                return Err(Error::Urdf(format!(
                    "link '{}' is the child of two joints ('{}' and '{}'); a URDF must be a tree",
                    joint.child.link, model.joints[other].name, joint.name
                )));
            }
        }
        let roots: Vec<&str> = model
            .links
            .iter()
            .map(|l| l.name.as_str())
            .filter(|name| !parent_joint.contains_key(name))
            .collect();
        if roots.is_empty() {
            return Err(Error::Urdf(
                "the URDF has no root link (every link is some joint's child)".to_string(),
            ));
        }

        // Walk up from the end-effector to its root.
        let mut chain = Vec::new();
        let mut link = ee_link;
        while let Some(&j) = parent_joint.get(link) {
            if chain.len() > model.joints.len() {
                return Err(Error::Urdf(format!(
                    "no path from the root link '{}' to link '{ee_link}': the joints above it form a cycle",
                    roots[0]
                )));
            }
            chain.push(j);
            link = &model.joints[j].parent.link;
        }
        if roots.len() > 1 {
            return Err(Error::Urdf(format!(
                "the URDF has {} root links ({}), so it is not a single tree; \
                 link '{ee_link}' hangs from '{link}'",
                roots.len(),
                roots.join(", ")
            )));
        }
        chain.reverse();

        let mut robot = Robot {
            steps: Vec::with_capacity(chain.len()),
            joint_names: Vec::new(),
            joint_kinds: Vec::new(),
            joint_limits: Vec::new(),
            link_names: vec![link.to_string()],
        };
        for &j in &chain {
            let joint = &model.joints[j];
            let origin = origin_of(joint)?;
            let motion = match joint.joint_type {
                urdf_rs::JointType::Fixed => Motion::Fixed,
                urdf_rs::JointType::Revolute => {
                    robot.push_movable(joint, JointKind::Revolute, limits_of(joint)?);
                    Motion::revolute(axis_of(joint)?)
                }
                urdf_rs::JointType::Continuous => {
                    let unlimited = (f64::NEG_INFINITY, f64::INFINITY);
                    robot.push_movable(joint, JointKind::Revolute, unlimited);
                    Motion::revolute(axis_of(joint)?)
                }
                urdf_rs::JointType::Prismatic => {
                    robot.push_movable(joint, JointKind::Prismatic, limits_of(joint)?);
                    Motion::Prismatic(axis_of(joint)?)
                }
                ref other => {
                    return Err(Error::Urdf(format!(
                        "joint '{}' on the chain to '{ee_link}' is of type {other:?}; only \
                         revolute, continuous, prismatic and fixed joints are supported",
                        joint.name
                    )));
                }
            };
            robot.steps.push(Step {
                origin,
                sparsity: Sparsity::of(&origin),
                motion,
            });
            robot.link_names.push(joint.child.link.clone());
        }
        if robot.joint_names.is_empty() {
            return Err(Error::Urdf(format!(
                "the chain from '{}' to '{ee_link}' has no movable joint: there is nothing to correct",
                robot.link_names[0]
            )));
        }
        if robot.joint_names.len() > MAX_JOINTS {
            return Err(Error::Urdf(format!(
                "the chain to '{ee_link}' has {} movable joints; at most {MAX_JOINTS} are supported",
                robot.joint_names.len()
            )));
        }
        Ok(robot)
    }

    fn push_movable(&mut self, joint: &urdf_rs::Joint, kind: JointKind, limits: (f64, f64)) {
        self.joint_names.push(joint.name.clone());
        self.joint_kinds.push(kind);
        self.joint_limits.push(limits);
    }

    /// Number of movable joints in the chain.
    pub fn dof(&self) -> usize {
        self.joint_names.len()
    }

    /// Names of the movable joints, base to tip.
    pub fn joint_names(&self) -> &[String] {
        &self.joint_names
    }

    /// Kind of each movable joint, base to tip.
    pub fn joint_kinds(&self) -> &[JointKind] {
        &self.joint_kinds
    }

    /// `(lower, upper)` of each movable joint; `(-inf, inf)` for continuous joints.
    pub fn joint_limits(&self) -> &[(f64, f64)] {
        &self.joint_limits
    }

    /// Every link on the chain, root first and end-effector last (links
    /// attached by fixed joints included).
    pub fn link_names(&self) -> &[String] {
        &self.link_names
    }

    /// The root link of the URDF, whose frame is the world frame here.
    pub fn base_link(&self) -> &str {
        &self.link_names[0]
    }

    /// The end-effector link.
    pub fn ee_link(&self) -> &str {
        &self.link_names[self.link_names.len() - 1]
    }

    /// Check that `q` has one finite value per movable joint.
    pub fn check_q(&self, q: &[f64]) -> Result<()> {
        check_len("q", q, self.dof())?;
        check_finite("q", q)
    }

    /// Clamp `q` into the joint limits, in place.
    pub fn clamp_to_limits(&self, q: &mut [f64]) {
        for (v, &(lo, hi)) in q.iter_mut().zip(&self.joint_limits) {
            *v = v.clamp(lo, hi);
        }
    }

    /// A workspace sized for this robot.
    pub fn new_frames(&self) -> Frames {
        Frames {
            joint_frames: vec![Isometry3::identity(); self.dof()],
            joint_axes: vec![Vector3::zeros(); self.dof()],
            link_poses: vec![Isometry3::identity(); self.link_names.len()],
        }
    }

    /// Forward kinematics into `frames` (no allocation). `q` must hold
    /// `dof()` values (see [`Robot::check_q`]) and `frames` must come from
    /// this robot's [`Robot::new_frames`].
    pub fn forward(&self, q: &[f64], frames: &mut Frames) {
        debug_assert_eq!(q.len(), self.dof());
        debug_assert_eq!(frames.joint_frames.len(), self.dof());
        debug_assert_eq!(frames.link_poses.len(), self.link_names.len());
        let mut t = Isometry3::identity();
        frames.link_poses[0] = t;
        let mut k = 0;
        for (s, step) in self.steps.iter().enumerate() {
            compose_origin(&mut t, step);
            match step.motion {
                Motion::Fixed => {}
                Motion::Revolute(axis) => {
                    frames.joint_frames[k] = t;
                    frames.joint_axes[k] = t.rotation * axis.into_inner();
                    t.rotation *= UnitQuaternion::from_axis_angle(&axis, q[k]);
                    k += 1;
                }
                Motion::RevoluteZ { sign } => {
                    frames.joint_frames[k] = t;
                    frames.joint_axes[k] = rotate_z(&t.rotation, sign);
                    let (s, c) = (q[k] / 2.0).sin_cos();
                    t.rotation = times_z_rotation(&t.rotation, sign * s, c);
                    k += 1;
                }
                Motion::Prismatic(axis) => {
                    frames.joint_frames[k] = t;
                    let world_axis = t.rotation * axis.into_inner();
                    frames.joint_axes[k] = world_axis;
                    t.translation.vector += world_axis * q[k];
                    k += 1;
                }
            }
            frames.link_poses[s + 1] = t;
        }
    }

    /// Pose of the end-effector link frame in the root-link frame.
    pub fn ee_pose(&self, q: &[f64]) -> Result<Isometry3<f64>> {
        self.check_q(q)?;
        let mut frames = self.new_frames();
        self.forward(q, &mut frames);
        Ok(*frames.ee())
    }

    /// Origin of every link frame on the chain, in `link_names()` order.
    pub fn link_positions(&self, q: &[f64]) -> Result<Vec<Vector3<f64>>> {
        self.check_q(q)?;
        let mut frames = self.new_frames();
        self.forward(q, &mut frames);
        Ok(frames.link_poses.iter().map(|p| p.translation.vector).collect())
    }

    /// Geometric Jacobian of the end-effector origin in the root-link frame:
    /// rows 0..3 linear velocity, rows 3..6 angular velocity.
    pub fn jacobian(&self, q: &[f64]) -> Result<Matrix6xX<f64>> {
        self.check_q(q)?;
        let mut frames = self.new_frames();
        self.forward(q, &mut frames);
        let mut jac = Matrix6xX::zeros(self.dof());
        frames.jacobian_into(self, &mut jac);
        Ok(jac)
    }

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

impl Frames {
    /// Pose of the end-effector link frame.
    pub fn ee(&self) -> &Isometry3<f64> {
        &self.link_poses[self.link_poses.len() - 1]
    }

    /// Pose of each movable joint's frame (where its axis lives, before its
    /// own motion), base to tip.
    pub fn joint_frames(&self) -> &[Isometry3<f64>] {
        &self.joint_frames
    }

    /// Unit axis of each movable joint in the root-link frame.
    pub fn joint_axes(&self) -> &[Vector3<f64>] {
        &self.joint_axes
    }

    /// Pose of every link frame on the chain, in `Robot::link_names()` order.
    pub fn link_poses(&self) -> &[Isometry3<f64>] {
        &self.link_poses
    }

    /// Geometric Jacobian of the end-effector origin from the stored frames
    /// (no allocation). `out` must have `robot.dof()` columns. Column `i` is
    /// `[z_i x (p_e - p_i); z_i]` for a revolute joint and `[z_i; 0]` for a
    /// prismatic one.
    pub fn jacobian_into(&self, robot: &Robot, out: &mut Matrix6xX<f64>) {
        assert_eq!(
            out.ncols(),
            robot.dof(),
            "jacobian_into: output has the wrong number of columns"
        );
        debug_assert_eq!(self.joint_axes.len(), robot.dof());
        let pe = self.ee().translation.vector;
        for (i, kind) in robot.joint_kinds.iter().enumerate() {
            let z = self.joint_axes[i];
            let (linear, angular) = match kind {
                JointKind::Revolute => (z.cross(&(pe - self.joint_frames[i].translation.vector)), z),
                JointKind::Prismatic => (z, Vector3::zeros()),
            };
            out.fixed_view_mut::<3, 1>(0, i).copy_from(&linear);
            out.fixed_view_mut::<3, 1>(3, i).copy_from(&angular);
        }
    }
}

/// `t *= step.origin`, leaving out the terms that multiply the origin's
/// exact zeros (see [`Sparsity`]).
#[inline]
fn compose_origin(t: &mut Isometry3<f64>, step: &Step) {
    let o = &step.origin;
    match step.sparsity.translation {
        TranslationKind::Zero => {}
        TranslationKind::AlongX => t.translation.vector += rotate_x(&t.rotation, o.translation.vector.x),
        TranslationKind::AlongY => t.translation.vector += rotate_y(&t.rotation, o.translation.vector.y),
        TranslationKind::AlongZ => t.translation.vector += rotate_z(&t.rotation, o.translation.vector.z),
        TranslationKind::General => t.translation.vector += t.rotation * o.translation.vector,
    }
    t.rotation = match step.sparsity.rotation {
        RotationKind::Identity => t.rotation,
        RotationKind::AboutX => times_x_rotation(&t.rotation, o.rotation.i, o.rotation.w),
        RotationKind::AboutZ => times_z_rotation(&t.rotation, o.rotation.k, o.rotation.w),
        RotationKind::General => t.rotation * o.rotation,
    };
}

/// `r * (0, 0, d)`: the same operations, in the same order, as nalgebra's
/// `UnitQuaternion * Vector3` with the terms that multiply a zero left out,
/// so the result is the same to the last bit (up to the sign of a zero).
#[inline]
fn rotate_z(r: &UnitQuaternion<f64>, d: f64) -> Vector3<f64> {
    let [x, y, z, w] = [r.i, r.j, r.k, r.w];
    // t = 2 (u x v) with v = (0, 0, d), then u x t, then t w + (u x t) + v.
    let (t0, t1) = ((y * d) * 2.0, -(x * d) * 2.0);
    Vector3::new(t0 * w - z * t1, t1 * w + z * t0, (x * t1 - y * t0) + d)
}

/// `r * (d, 0, 0)`, like [`rotate_z`].
#[inline]
fn rotate_x(r: &UnitQuaternion<f64>, d: f64) -> Vector3<f64> {
    let [x, y, z, w] = [r.i, r.j, r.k, r.w];
    let (t1, t2) = ((z * d) * 2.0, -(y * d) * 2.0);
    Vector3::new((y * t2 - z * t1) + d, t1 * w - x * t2, t2 * w + x * t1)
}

/// `r * (0, d, 0)`, like [`rotate_z`].
#[inline]
fn rotate_y(r: &UnitQuaternion<f64>, d: f64) -> Vector3<f64> {
    let [x, y, z, w] = [r.i, r.j, r.k, r.w];
    let (t0, t2) = (-(z * d) * 2.0, (x * d) * 2.0);
    Vector3::new(t0 * w + y * t2, (z * t0 - x * t2) + d, t2 * w - y * t0)
}

/// `r * (c + s i)`, like [`times_z_rotation`] for a rotation about x.
#[inline]
fn times_x_rotation(r: &UnitQuaternion<f64>, s: f64, c: f64) -> UnitQuaternion<f64> {
    let [x, y, z, w] = [r.i, r.j, r.k, r.w];
    UnitQuaternion::new_unchecked(nalgebra::Quaternion::new(
        w * c - x * s,
        w * s + x * c,
        y * c + z * s,
        z * c - y * s,
    ))
}

/// `r * (cos(a/2) + sin(a/2) k)` given `s` = sin(a/2) (times the axis sign)
/// and `c` = cos(a/2): nalgebra's quaternion product with the zero terms of
/// the right factor left out, in the same order, so the same to the last bit
/// (up to the sign of a zero).
#[inline]
fn times_z_rotation(r: &UnitQuaternion<f64>, s: f64, c: f64) -> UnitQuaternion<f64> {
    let [x, y, z, w] = [r.i, r.j, r.k, r.w];
    UnitQuaternion::new_unchecked(nalgebra::Quaternion::new(
        w * c - z * s,
        x * c + y * s,
        y * c - x * s,
        w * s + z * c,
    ))
}

fn link_hint(model: &urdf_rs::Robot) -> String {
    const SHOWN: usize = 8;
    let names: Vec<&str> = model.links.iter().take(SHOWN).map(|l| l.name.as_str()).collect();
    if names.is_empty() {
        return " (the URDF defines no links)".to_string();
    }
    let more = if model.links.len() > SHOWN {
        format!(", ... ({} links in total)", model.links.len())
    } else {
        String::new()
    };
    format!(" (available links: {}{more})", names.join(", "))
}

/// Parse a URDF document after checking its size and nesting depth, which
/// the XML parser would otherwise follow into a stack overflow.
pub(crate) fn parse_urdf(xml: &str) -> std::result::Result<urdf_rs::Robot, String> {
    if xml.len() > MAX_URDF_BYTES {
        return Err(format!("larger than {MAX_URDF_BYTES} bytes"));
    }
    let depth = xml_depth(xml.as_bytes());
    if depth > MAX_URDF_DEPTH {
        return Err(format!("elements nest more than {MAX_URDF_DEPTH} deep"));
    }
    urdf_rs::read_from_string(xml).map_err(|e| format!("cannot parse: {e}"))
}

/// The deepest element nesting of an XML document, from a scan that skips
/// comments, CDATA, processing instructions, declarations and quoted
/// attribute values. It stops counting once the depth passes the bound.
fn xml_depth(xml: &[u8]) -> usize {
    let find = |from: usize, pat: &[u8]| {
        xml[from.min(xml.len())..]
            .windows(pat.len())
            .position(|w| w == pat)
            .map_or(xml.len(), |p| from + p + pat.len())
    };
    let (mut i, mut depth, mut deepest) = (0, 0usize, 0usize);
    while i < xml.len() && deepest <= MAX_URDF_DEPTH {
        if xml[i] != b'<' {
            i += 1;
            continue;
        }
        let rest = &xml[i..];
        if rest.starts_with(b"<!--") {
            i = find(i + 4, b"-->");
        } else if rest.starts_with(b"<![CDATA[") {
            i = find(i + 9, b"]]>");
        } else if rest.starts_with(b"<?") {
            i = find(i + 2, b"?>");
        } else if rest.starts_with(b"<!") {
            i = find(i + 2, b">");
        } else if rest.starts_with(b"</") {
            depth = depth.saturating_sub(1);
            i = find(i + 2, b">");
        } else {
            // An opening tag: find its end outside quotes; `/>` closes it.
            let mut j = i + 1;
            let mut quote = None;
            while j < xml.len() {
                match (quote, xml[j]) {
                    (None, b'"' | b'\'') => quote = Some(xml[j]),
                    (Some(q), c) if c == q => quote = None,
                    (None, b'>') => break,
                    _ => {}
                }
                j += 1;
            }
            if j >= xml.len() || xml[j - 1] != b'/' {
                depth += 1;
                deepest = deepest.max(depth);
            }
            i = j + 1;
        }
    }
    deepest
}

/// Fail if two links (or two joints) share a name: the chain would be ambiguous.
fn check_unique<'a>(kind: &str, names: impl Iterator<Item = &'a str>) -> Result<()> {
    let mut seen = std::collections::HashSet::new();
    for name in names {
        if !seen.insert(name) {
            return Err(Error::Urdf(format!(
                "two {kind}s are named '{name}'; {kind} names must be unique"
            )));
        }
    }
    Ok(())
}

/// No arm has a link this long; a larger origin is a typo or an attack, and
/// its products would overflow in the kinematics.
const MAX_LINK_OFFSET: f64 = 100.0;

fn origin_of(joint: &urdf_rs::Joint) -> Result<Isometry3<f64>> {
    let [x, y, z] = joint.origin.xyz.0;
    let [roll, pitch, yaw] = joint.origin.rpy.0;
    if ![x, y, z, roll, pitch, yaw].iter().all(|v| v.is_finite()) {
        return Err(Error::Urdf(format!(
            "joint '{}' has a non-finite origin",
            joint.name
        )));
    }
    if [x, y, z].iter().any(|v| v.abs() > MAX_LINK_OFFSET) {
        return Err(Error::Urdf(format!(
            "joint '{}' has an origin offset of {} m from its parent link; at most {MAX_LINK_OFFSET} m is accepted",
            joint.name,
            Num(x.abs().max(y.abs()).max(z.abs()))
        )));
    }
    Ok(Isometry3::from_parts(
        Translation3::new(x, y, z),
        UnitQuaternion::from_euler_angles(roll, pitch, yaw),
    ))
}

fn axis_of(joint: &urdf_rs::Joint) -> Result<Unit<Vector3<f64>>> {
    let axis = Vector3::from(joint.axis.xyz.0);
    let norm = axis.norm();
    if !norm.is_finite() || norm < 1e-9 {
        return Err(Error::Urdf(format!(
            "joint '{}' has an invalid axis {:?}",
            joint.name, joint.axis.xyz.0
        )));
    }
    Ok(Unit::new_unchecked(axis / norm))
}

fn limits_of(joint: &urdf_rs::Joint) -> Result<(f64, f64)> {
    let (lo, hi) = (joint.limit.lower, joint.limit.upper);
    if !(lo.is_finite() && hi.is_finite()) || lo > hi || lo.abs().max(hi.abs()) > MAX_JOINT_VALUE {
        return Err(Error::Urdf(format!(
            "joint '{}' has invalid limits [{lo:e}, {hi:e}] (finite, lower <= upper, within +-{MAX_JOINT_VALUE:e})",
            joint.name
        )));
    }
    // urdf-rs reads a missing <limit> as [0, 0]: a joint that cannot move.
    if lo == hi {
        return Err(Error::Urdf(format!(
            "joint '{}' ({:?}) has no range: lower = upper = {lo} (is its <limit> missing? \
             use type=\"continuous\" for a revolute joint without limits)",
            joint.name, joint.joint_type
        )));
    }
    Ok((lo, hi))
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

/// Small deterministic generator for the IK restarts (so results are
/// reproducible and the crate needs no `rand` at run time).
struct SplitMix64(u64);

impl SplitMix64 {
    fn next_f64(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^= z >> 31;
        (z >> 11) as f64 / (1u64 << 53) as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::rngs::StdRng;
    use rand::{Rng, SeedableRng};
    use std::f64::consts::PI;
    use std::path::PathBuf;

    /// The pybullet_data directory: `$PYBULLET_DATA`, else asked from Python.
    /// Panics (fails the test) if neither works.
    fn pybullet_data() -> PathBuf {
        if let Ok(dir) = std::env::var("PYBULLET_DATA") {
            if !dir.is_empty() {
                return PathBuf::from(dir);
            }
        }
        let out = std::process::Command::new("python3")
            .args(["-c", "import pybullet_data; print(pybullet_data.getDataPath())"])
            .output();
        match out {
            Ok(o) if o.status.success() => {
                let dir = String::from_utf8_lossy(&o.stdout).trim().to_string();
                assert!(!dir.is_empty(), "python3 printed no pybullet_data path");
                PathBuf::from(dir)
            }
            Ok(o) => panic!(
                "cannot locate pybullet_data: set PYBULLET_DATA or install pybullet \
                 (python3 failed: {})",
                String::from_utf8_lossy(&o.stderr)
            ),
            Err(e) => panic!(
                "cannot locate pybullet_data: set PYBULLET_DATA or install pybullet \
                 (could not run python3: {e})"
            ),
        }
    }

    fn panda() -> Robot {
        let path = pybullet_data().join("franka_panda/panda.urdf");
        Robot::from_urdf_file(&path, "panda_grasptarget").expect("load Panda")
    }

    fn kuka() -> Robot {
        let path = pybullet_data().join("kuka_iiwa/model.urdf");
        Robot::from_urdf_file(&path, "lbr_iiwa_link_7").expect("load KUKA iiwa")
    }

    /// Random configuration within the limits (unlimited joints in [-pi, pi]).
    fn random_q(robot: &Robot, rng: &mut StdRng) -> Vec<f64> {
        robot
            .joint_limits()
            .iter()
            .map(|&(lo, hi)| {
                let lo = if lo.is_finite() { lo } else { -PI };
                let hi = if hi.is_finite() { hi } else { PI };
                if hi > lo {
                    rng.random_range(lo..hi)
                } else {
                    lo
                }
            })
            .collect()
    }

    fn rot_x(a: f64) -> nalgebra::Matrix3<f64> {
        let (s, c) = a.sin_cos();
        nalgebra::Matrix3::new(1.0, 0.0, 0.0, 0.0, c, -s, 0.0, s, c)
    }
    fn rot_y(a: f64) -> nalgebra::Matrix3<f64> {
        let (s, c) = a.sin_cos();
        nalgebra::Matrix3::new(c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c)
    }
    fn rot_z(a: f64) -> nalgebra::Matrix3<f64> {
        let (s, c) = a.sin_cos();
        nalgebra::Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
    }

    /// The z-axis joints and sparse origins through the specialised products
    /// give the same frames, to the last bit, as through nalgebra's general ones.
    #[test]
    fn z_axis_joints_match_the_general_products_exactly() {
        for (robot, seed) in [(panda(), 21), (kuka(), 22)] {
            if seed == 21 {
                let kinds: Vec<Sparsity> = robot.steps.iter().map(|s| s.sparsity).collect();
                for t in [
                    TranslationKind::Zero,
                    TranslationKind::AlongX,
                    TranslationKind::AlongY,
                    TranslationKind::AlongZ,
                    TranslationKind::General,
                ] {
                    assert!(
                        kinds.iter().any(|k| k.translation == t),
                        "no {t:?} origin on the Panda"
                    );
                }
                for r in [RotationKind::Identity, RotationKind::AboutX, RotationKind::AboutZ] {
                    assert!(
                        kinds.iter().any(|k| k.rotation == r),
                        "no {r:?} origin on the Panda"
                    );
                }
            }
            let mut general = robot.clone();
            let mut specialised = 0;
            for step in &mut general.steps {
                step.sparsity = Sparsity::GENERAL;
                if let Motion::RevoluteZ { sign } = step.motion {
                    step.motion = Motion::Revolute(Unit::new_unchecked(Vector3::z() * sign));
                    specialised += 1;
                }
            }
            assert_eq!(
                specialised,
                robot.dof(),
                "every joint of these arms turns about z"
            );
            let (mut fa, mut fb) = (robot.new_frames(), general.new_frames());
            let mut rng = StdRng::seed_from_u64(seed);
            for _ in 0..200 {
                let q: Vec<f64> = random_q(&robot, &mut rng).iter().map(|v| v * 1.7).collect();
                robot.forward(&q, &mut fa);
                general.forward(&q, &mut fb);
                assert_eq!(fa.link_poses, fb.link_poses);
                assert_eq!(fa.joint_frames, fb.joint_frames);
                assert_eq!(fa.joint_axes, fb.joint_axes);
            }
        }
    }

    fn check_jacobian_fd(robot: &Robot, configs: usize, seed: u64) {
        let mut rng = StdRng::seed_from_u64(seed);
        let h = 1e-6;
        let mut frames = robot.new_frames();
        let mut jac_into = Matrix6xX::zeros(robot.dof());
        let mut worst: f64 = 0.0;
        for _ in 0..configs {
            let q = random_q(robot, &mut rng);
            let jac = robot.jacobian(&q).unwrap();
            robot.forward(&q, &mut frames);
            frames.jacobian_into(robot, &mut jac_into);
            assert_eq!(jac, jac_into);
            for i in 0..robot.dof() {
                let mut qp = q.clone();
                let mut qm = q.clone();
                qp[i] += h;
                qm[i] -= h;
                let tp = robot.ee_pose(&qp).unwrap();
                let tm = robot.ee_pose(&qm).unwrap();
                let lin = (tp.translation.vector - tm.translation.vector) / (2.0 * h);
                let ang = (tp.rotation * tm.rotation.inverse()).scaled_axis() / (2.0 * h);
                let col = jac.column(i);
                for r in 0..3 {
                    worst = worst.max((col[r] - lin[r]).abs());
                    worst = worst.max((col[r + 3] - ang[r]).abs());
                }
            }
        }
        assert!(
            worst < 1e-6,
            "Jacobian vs finite differences: max error {worst:e}"
        );
    }

    #[test]
    fn panda_structure_and_zero_pose() {
        let robot = panda();
        assert_eq!(robot.dof(), 7);
        let names: Vec<String> = (1..=7).map(|i| format!("panda_joint{i}")).collect();
        assert_eq!(robot.joint_names(), names.as_slice());
        assert_eq!(robot.joint_kinds(), &[JointKind::Revolute; 7]);
        // The URDF's rounded value, not pi.
        #[allow(clippy::approx_constant)]
        let joint4_lower = -3.1416;
        assert_eq!(robot.joint_limits()[3], (joint4_lower, 0.0));
        assert_eq!(robot.joint_limits()[5], (-0.0873, 3.8223));
        let links: Vec<&str> = robot.link_names().iter().map(|s| s.as_str()).collect();
        assert_eq!(
            links,
            [
                "panda_link0",
                "panda_link1",
                "panda_link2",
                "panda_link3",
                "panda_link4",
                "panda_link5",
                "panda_link6",
                "panda_link7",
                "panda_link8",
                "panda_hand",
                "panda_grasptarget"
            ]
        );
        assert_eq!(robot.base_link(), "panda_link0");
        assert_eq!(robot.ee_link(), "panda_grasptarget");

        // Hand-computed from the URDF origins at q = 0: the flange (link8)
        // is at x = 0.0825 - 0.0825 + 0.088, z = 0.333 + 0.316 + 0.384 - 0.107,
        // pointing down; the grasp target is 0.105 further along the flange z.
        let q = [0.0; 7];
        let p = robot.link_positions(&q).unwrap();
        assert_eq!(p.len(), 11);
        let close = |a: &Vector3<f64>, b: [f64; 3]| (a - Vector3::from(b)).norm() < 1e-9;
        assert!(close(&p[1], [0.0, 0.0, 0.333]), "{:?}", p[1]);
        assert!(close(&p[3], [0.0, 0.0, 0.649]), "{:?}", p[3]);
        assert!(close(&p[4], [0.0825, 0.0, 0.649]), "{:?}", p[4]);
        assert!(close(&p[5], [0.0, 0.0, 1.033]), "{:?}", p[5]);
        assert!(close(&p[8], [0.088, 0.0, 0.926]), "{:?}", p[8]);
        assert!(close(&p[10], [0.088, 0.0, 0.821]), "{:?}", p[10]);
        let ee = robot.ee_pose(&q).unwrap();
        assert!(close(&ee.translation.vector, [0.088, 0.0, 0.821]));
        // The six +-pi/2 joint-origin rolls compose to Rx(pi), so the flange
        // has x = world x and z = -world z; the hand's yaw of -pi/4 about the
        // flange z then sends the hand x to Rx(pi) (s, -s, 0) = (s, s, 0).
        let z = ee.rotation * Vector3::z();
        assert!((z - Vector3::new(0.0, 0.0, -1.0)).norm() < 1e-9, "{z:?}");
        let x = ee.rotation * Vector3::x();
        let s = std::f64::consts::FRAC_1_SQRT_2;
        assert!((x - Vector3::new(s, s, 0.0)).norm() < 1e-9, "{x:?}");
    }

    #[test]
    fn kuka_structure_and_zero_pose() {
        let robot = kuka();
        assert_eq!(robot.dof(), 7);
        assert_eq!(robot.link_names().len(), 8);
        assert_eq!(robot.base_link(), "lbr_iiwa_link_0");
        // Straight up at q = 0: 0.1575 + 0.2025 + 0.2045 + 0.2155 + 0.1845 + 0.2155 + 0.081.
        let ee = robot.ee_pose(&[0.0; 7]).unwrap();
        let expected = Vector3::new(0.0, 0.0, 1.261);
        assert!((ee.translation.vector - expected).norm() < 1e-9, "{ee:?}");
    }

    #[test]
    fn panda_jacobian_matches_finite_differences() {
        check_jacobian_fd(&panda(), 300, 1);
    }

    #[test]
    fn kuka_jacobian_matches_finite_differences() {
        check_jacobian_fd(&kuka(), 300, 2);
    }

    #[test]
    fn frames_are_consistent() {
        let robot = panda();
        let mut rng = StdRng::seed_from_u64(3);
        let q = random_q(&robot, &mut rng);
        let mut frames = robot.new_frames();
        robot.forward(&q, &mut frames);
        assert_eq!(frames.link_poses().len(), robot.link_names().len());
        assert_eq!(frames.joint_frames().len(), 7);
        assert_eq!(*frames.ee(), robot.ee_pose(&q).unwrap());
        // Panda axes are the local z of each joint frame; the joint frame's
        // origin coincides with its child link frame (revolute motion only
        // rotates about the origin).
        for i in 0..7 {
            let z = frames.joint_frames()[i].rotation * Vector3::z();
            assert!((z - frames.joint_axes()[i]).norm() < 1e-12);
            let child = frames.link_poses()[i + 1].translation.vector;
            assert!((child - frames.joint_frames()[i].translation.vector).norm() < 1e-12);
        }
    }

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

    #[test]
    fn check_q_rejects_bad_input() {
        let robot = panda();
        assert!(robot.check_q(&[0.0; 7]).is_ok());
        assert!(matches!(
            robot.check_q(&[0.0; 8]),
            Err(Error::Shape { arg: "q", .. })
        ));
        assert!(matches!(
            robot.check_q(&[0.0, 0.0, 0.0, f64::NAN, 0.0, 0.0, 0.0]),
            Err(Error::NonFinite { arg: "q" })
        ));
        assert!(robot.ee_pose(&[0.0; 3]).is_err());
        assert!(robot.jacobian(&[0.0; 3]).is_err());
        assert!(robot.link_positions(&[0.0; 3]).is_err());
    }

    #[test]
    fn load_errors() {
        let missing = Path::new("/definitely/not/here/robot.urdf");
        match Robot::from_urdf_file(missing, "tip") {
            Err(Error::Urdf(msg)) => {
                assert!(msg.contains("/definitely/not/here/robot.urdf"), "{msg}")
            }
            other => panic!("expected Urdf error, got {other:?}"),
        }
        match Robot::from_urdf_str("<robot name='x'><link name='a'></robot", "a") {
            Err(Error::Urdf(_)) => {}
            other => panic!("expected Urdf error, got {other:?}"),
        }
        match Robot::from_urdf_str("this is not xml", "a") {
            Err(Error::Urdf(_)) => {}
            other => panic!("expected Urdf error, got {other:?}"),
        }
        let path = pybullet_data().join("franka_panda/panda.urdf");
        match Robot::from_urdf_file(&path, "panda_gripper") {
            Err(Error::UnknownName { kind, name, hint }) => {
                assert_eq!(kind, "link");
                assert_eq!(name, "panda_gripper");
                assert!(hint.contains("panda_link0"), "{hint}");
                let msg = Error::UnknownName { kind, name, hint }.to_string();
                assert!(msg.contains("panda_gripper"), "{msg}");
            }
            other => panic!("expected UnknownName, got {other:?}"),
        }
    }

    #[test]
    fn chain_errors() {
        // Two trees: 'c' is not reachable from the first root.
        let two_roots = r#"<robot name="r">
            <link name="a"/><link name="b"/><link name="c"/><link name="d"/>
            <joint name="j1" type="revolute"><parent link="a"/><child link="b"/>
              <axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
            <joint name="j2" type="fixed"><parent link="d"/><child link="c"/></joint>
        </robot>"#;
        match Robot::from_urdf_str(two_roots, "c") {
            Err(Error::Urdf(msg)) => assert!(msg.contains("root"), "{msg}"),
            other => panic!("expected Urdf error, got {other:?}"),
        }
        // A cycle above the EE, away from the root.
        let cycle = r#"<robot name="r">
            <link name="a"/><link name="b"/><link name="c"/>
            <joint name="j1" type="fixed"><parent link="b"/><child link="c"/></joint>
            <joint name="j2" type="fixed"><parent link="c"/><child link="b"/></joint>
        </robot>"#;
        match Robot::from_urdf_str(cycle, "c") {
            Err(Error::Urdf(msg)) => assert!(msg.contains("no path"), "{msg}"),
            other => panic!("expected Urdf error, got {other:?}"),
        }
        for kind in ["floating", "planar"] {
            let xml = format!(
                r#"<robot name="r"><link name="a"/><link name="b"/>
                <joint name="free" type="{kind}"><parent link="a"/><child link="b"/></joint>
                </robot>"#
            );
            match Robot::from_urdf_str(&xml, "b") {
                Err(Error::Urdf(msg)) => assert!(msg.contains("free"), "{msg}"),
                other => panic!("expected Urdf error for {kind}, got {other:?}"),
            }
            // Not on the chain, but then the chain to 'a' has no joint at all.
            match Robot::from_urdf_str(&xml, "a") {
                Err(Error::Urdf(msg)) => assert!(msg.contains("no movable joint"), "{msg}"),
                other => panic!("expected Urdf error for a 0-joint chain, got {other:?}"),
            }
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
    fn prismatic_continuous_and_rpy() {
        // A vertical slider, then a continuous joint about z offset by 0.3 in
        // x, then a tool offset of 0.2 along the rotating x axis, then a fixed
        // joint with a general rpy and an unnormalised axis below it.
        let xml = r#"<robot name="mixed">
            <link name="base"/><link name="carriage"/><link name="arm"/><link name="tool"/><link name="tip"/>
            <joint name="lift" type="prismatic">
              <parent link="base"/><child link="carriage"/>
              <origin xyz="0 0 0.1"/><axis xyz="0 0 2"/>
              <limit lower="0" upper="0.5" effort="1" velocity="1"/>
            </joint>
            <joint name="spin" type="continuous">
              <parent link="carriage"/><child link="arm"/>
              <origin xyz="0.3 0 0"/><axis xyz="0 0 1"/>
            </joint>
            <joint name="mount" type="fixed">
              <parent link="arm"/><child link="tool"/>
              <origin xyz="0.2 0 0" rpy="0.1 0.2 0.3"/>
            </joint>
            <joint name="wrist" type="revolute">
              <parent link="tool"/><child link="tip"/>
              <origin xyz="0 0 0.05"/>
              <limit lower="-1" upper="1" effort="1" velocity="1"/>
            </joint>
        </robot>"#;
        let robot = Robot::from_urdf_str(xml, "tip").unwrap();
        assert_eq!(robot.dof(), 3);
        assert_eq!(robot.joint_names(), ["lift", "spin", "wrist"]);
        assert_eq!(
            robot.joint_kinds(),
            [JointKind::Prismatic, JointKind::Revolute, JointKind::Revolute]
        );
        assert_eq!(
            robot.joint_limits(),
            [(0.0, 0.5), (f64::NEG_INFINITY, f64::INFINITY), (-1.0, 1.0)]
        );
        assert_eq!(robot.link_names(), ["base", "carriage", "arm", "tool", "tip"]);

        let mut rng = StdRng::seed_from_u64(6);
        for _ in 0..50 {
            let q = [
                rng.random_range(0.0..0.5),
                rng.random_range(-10.0..10.0),
                rng.random_range(-1.0..1.0),
            ];
            let (d, th, w) = (q[0], q[1], q[2]);
            // Independent composition with explicit matrices.
            let r_arm = rot_z(th);
            let p_arm = Vector3::new(0.3, 0.0, 0.1 + d);
            let r_tool = r_arm * rot_z(0.3) * rot_y(0.2) * rot_x(0.1);
            let p_tool = p_arm + r_arm * Vector3::new(0.2, 0.0, 0.0);
            // Default axis is x.
            let r_tip = r_tool * rot_x(w);
            let p_tip = p_tool + r_tool * Vector3::new(0.0, 0.0, 0.05);

            let p = robot.link_positions(&q).unwrap();
            assert!((p[1] - Vector3::new(0.0, 0.0, 0.1 + d)).norm() < 1e-12);
            assert!((p[2] - p_arm).norm() < 1e-12);
            assert!((p[3] - p_tool).norm() < 1e-12);
            assert!((p[4] - p_tip).norm() < 1e-12);
            let ee = robot.ee_pose(&q).unwrap();
            let r = ee.rotation.to_rotation_matrix();
            assert!((r.matrix() - r_tip).norm() < 1e-12);

            let j = robot.jacobian(&q).unwrap();
            // Slider: pure translation along world z.
            assert!((j.column(0) - Vector6::new(0.0, 0.0, 1.0, 0.0, 0.0, 0.0)).norm() < 1e-12);
            // Wrist: axis = tool x.
            let wx = r_tool * Vector3::x();
            assert!((j.fixed_view::<3, 1>(3, 2) - wx).norm() < 1e-12);
        }
        check_jacobian_fd(&robot, 50, 7);

        // IK with a prismatic joint (position only).
        let q_true = [0.25, 1.0, 0.4];
        let target = robot.ee_pose(&q_true).unwrap().translation.vector;
        let sol = robot
            .ik(&target, None, &[0.1, 0.7, 0.0], &IkOptions::default())
            .unwrap();
        let reached = robot.ee_pose(&sol.q).unwrap().translation.vector;
        assert!((reached - target).norm() < 1e-5);
        assert!(sol.q[0] >= 0.0 && sol.q[0] <= 0.5);
    }

    #[test]
    fn zero_axis_on_movable_joint_is_an_error() {
        let xml = r#"<robot name="r"><link name="a"/><link name="b"/>
            <joint name="j" type="revolute"><parent link="a"/><child link="b"/>
              <axis xyz="0 0 0"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
            </robot>"#;
        assert!(matches!(Robot::from_urdf_str(xml, "b"), Err(Error::Urdf(_))));
    }

    fn urdf_error(xml: &str, ee: &str) -> String {
        match Robot::from_urdf_str(xml, ee) {
            Err(Error::Urdf(msg)) => msg,
            other => panic!("expected a URDF error, got {other:?}"),
        }
    }

    fn one_joint(joint: &str) -> String {
        format!(r#"<robot name="r"><link name="a"/><link name="b"/>{joint}</robot>"#)
    }

    #[test]
    fn the_depth_scan_skips_comments_quotes_and_empty_elements() {
        assert_eq!(xml_depth(b"<a><b/><c x='>' y=\"/>\"><d></d></c></a>"), 3);
        assert_eq!(
            xml_depth(b"<?xml version='1.0'?><!-- <x><y><z> --><a><![CDATA[<q><r>]]></a>"),
            1
        );
        assert_eq!(xml_depth(b"<!DOCTYPE robot><robot/>"), 0);
        // An unterminated tag still counts and never reads past the end.
        assert_eq!(xml_depth(b"<a><b"), 2);
        let deep = "<a>".repeat(20_000);
        assert_eq!(
            xml_depth(deep.as_bytes()),
            MAX_URDF_DEPTH + 1,
            "the scan stops past the bound"
        );
    }

    #[test]
    fn hostile_urdfs_are_refused_with_a_reason() {
        let deep = format!(
            "<robot name='r'><link name='a'><visual>{}{}</visual></link></robot>",
            "<g>".repeat(20_000),
            "</g>".repeat(20_000)
        );
        assert!(urdf_error(&deep, "a").contains("nest"), "deeply nested elements");
        let huge = format!("<robot name='r'><!--{}--></robot>", " ".repeat(MAX_URDF_BYTES));
        assert!(urdf_error(&huge, "a").contains("bytes"));

        let limit = r#"<limit lower="-1" upper="1" effort="1" velocity="1"/>"#;
        let dup_joints = format!(
            r#"<robot name="r"><link name="a"/><link name="b"/><link name="c"/>
            <joint name="j" type="revolute"><parent link="a"/><child link="b"/><axis xyz="0 0 1"/>{limit}</joint>
            <joint name="j" type="revolute"><parent link="b"/><child link="c"/><axis xyz="0 0 1"/>{limit}</joint>
            </robot>"#
        );
        assert!(urdf_error(&dup_joints, "c").contains("two joints are named 'j'"));
        let dup_links = format!(
            r#"<robot name="r"><link name="a"/><link name="b"/><link name="b"/>
            <joint name="j" type="revolute"><parent link="a"/><child link="b"/><axis xyz="0 0 1"/>{limit}</joint>
            </robot>"#
        );
        assert!(urdf_error(&dup_links, "b").contains("two links are named 'b'"));

        let no_limit = one_joint(
            r#"<joint name="j" type="revolute"><parent link="a"/><child link="b"/><axis xyz="0 0 1"/></joint>"#,
        );
        assert!(urdf_error(&no_limit, "b").contains("continuous"));
        let far = one_joint(&format!(
            r#"<joint name="j" type="revolute"><origin xyz="1e308 0 0"/><parent link="a"/><child link="b"/>
            <axis xyz="0 0 1"/>{limit}</joint>"#
        ));
        assert!(urdf_error(&far, "b").contains("origin"));
        let wide = one_joint(
            r#"<joint name="j" type="prismatic"><parent link="a"/><child link="b"/><axis xyz="0 0 1"/>
            <limit lower="-1e300" upper="1" effort="1" velocity="1"/></joint>"#,
        );
        assert!(urdf_error(&wide, "b").contains("limits"));
        let fixed = one_joint(r#"<joint name="j" type="fixed"><parent link="a"/><child link="b"/></joint>"#);
        assert!(urdf_error(&fixed, "b").contains("no movable joint"));
        // A continuous joint needs no limits and stays unlimited.
        let continuous = one_joint(
            r#"<joint name="j" type="continuous"><parent link="a"/><child link="b"/><axis xyz="0 0 1"/></joint>"#,
        );
        let robot = Robot::from_urdf_str(&continuous, "b").unwrap();
        assert_eq!(robot.joint_limits(), &[(f64::NEG_INFINITY, f64::INFINITY)]);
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
