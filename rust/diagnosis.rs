//! Algorithm 2 of the paper, the diagnosis half: which of the robot's features
//! would explain a correction if they had moved with an object.
//!
//! An object stood at `o` while the robot learned and stands at `o~` now;
//! `Delta = o - o~` (training minus now). The robot shifts its trajectory and
//! the human's deformed one by `Delta` (every end-effector position moves by
//! `Delta`, its orientation stays), so that they pass the object where the
//! features learned it, and asks for each feature alone (Assumption 1: one
//! feature at a time) the smallest correction of the shifted trajectory that
//! changes the feature as the human's did (eq. 13):
//!
//! ```text
//! u*_Delta,i = argmin ||u||^2  s.t.  Phi_i(xi_R + Delta + mu A^-1 u) = Phi_i(xi_H + Delta)
//! beta_Delta,i = k / (2 lambda (||u_H||^2 - ||u*_Delta,i||^2))        (eq. 12)
//! ```
//!
//! A large `beta_Delta,i` says feature i is a function of the moved object.
//! [`realign`] then moves the feature with the object (eq. 14).
//!
//! The shift is computed by inverse kinematics per waypoint; see
//! [`shift_trajectory`] for the seeding rule and for what happens when a
//! shifted pose is out of reach.

use crate::confidence::{confidence, ConfidenceKind, ConfidenceOptions};
use crate::correction::{optimal_correction, Correction, CorrectionOptions, Status};
use crate::deformation::Deformation;
use crate::error::{check_finite, Error, Num, Result};
use crate::features::{Feature, FeatureSet};
use crate::kinematics::{Goal, IkOptions, IkWorkspace, Robot};
use crate::trajectory::Trajectory;
use nalgebra::{Isometry3, Vector3, Vector6};

/// A trajectory moved by `Delta` in the end-effector's position.
#[derive(Debug, Clone)]
pub struct Shifted {
    /// The shifted trajectory. Waypoints listed in `unreachable` hold the
    /// best iterate found, which does NOT reach its target pose.
    pub xi: Trajectory,
    /// Waypoints whose shifted pose inverse kinematics could not reach
    /// (ascending). Empty when every waypoint was reached to the IK tolerances.
    pub unreachable: Vec<usize>,
    /// Largest distance, over all waypoints, between the end effector of the
    /// shifted waypoint and its target (original position + Delta), in metres,
    /// measured by forward kinematics.
    pub max_position_error: f64,
    /// Largest rotation angle, over all waypoints, between the end-effector
    /// orientation of the shifted waypoint and the original one, in radians.
    pub max_orientation_error: f64,
    /// (position, orientation) error of each waypoint, as above.
    errors: Vec<(f64, f64)>,
}

impl Shifted {
    /// True when every waypoint reached its shifted pose.
    pub fn reachable(&self) -> bool {
        self.unreachable.is_empty()
    }
}

/// Largest accepted |Delta|, in metres (positions elsewhere in the crate are
/// limited to 1 km as well).
const MAX_DELTA: f64 = 1e3;

fn check_delta(delta: &Vector3<f64>) -> Result<()> {
    check_finite("delta", delta.as_slice())?;
    if delta.norm() > MAX_DELTA {
        return Err(Error::Value {
            arg: "delta",
            problem: format!("|delta| = {:e} m is beyond 1 km", delta.norm()),
        });
    }
    Ok(())
}

fn check_dof(robot: &Robot, xi: &Trajectory, arg: &'static str) -> Result<()> {
    if xi.dof() != robot.dof() {
        return Err(Error::Shape {
            arg,
            expected: format!("{} columns (one per joint)", robot.dof()),
            got: format!("{}", xi.dof()),
        });
    }
    Ok(())
}

/// `xi + Delta`: every waypoint moved so that its end-effector position moves
/// by `delta` while its orientation stays, by inverse kinematics (position and
/// orientation, within the joint limits, to the tolerances of `opts`).
///
/// Seeding, for continuity: waypoint 0 is seeded with itself. Every later
/// waypoint has two candidate seeds, the waypoint itself and the previous
/// *shifted* waypoint advanced by the original joint step
/// (`s_{t-1} + q_t - q_{t-1}`); IK starts from the one whose end-effector pose
/// is closer to the target (position error squared plus
/// `(orientation_weight * angle)^2`, the cost IK minimises), and from the
/// other if that fails. For a shift larger than a waypoint step this follows
/// the previous shifted waypoint, so consecutive shifted waypoints stay on the
/// same inverse-kinematics branch (the arm is redundant: IK from the
/// unshifted waypoint could land anywhere on its self-motion manifold).
///
/// A waypoint that IK cannot reach from either seed is listed in
/// [`Shifted::unreachable`]; the trajectory then holds the best iterate
/// `Robot::ik` found from either seed and its restarts (the same IK, not a
/// second descent), so that the trajectory is complete, but it must not be
/// taken for `xi + Delta` there: check [`Shifted::reachable`].
///
/// # Errors
/// [`Error::Shape`] if `xi` does not have one column per joint,
/// [`Error::NonFinite`] or [`Error::Value`] for a non-finite `delta` or one
/// beyond 1 km, [`Error::Value`] for invalid IK options.
pub fn shift_trajectory(
    robot: &Robot,
    xi: &Trajectory,
    delta: &Vector3<f64>,
    opts: &IkOptions,
) -> Result<Shifted> {
    check_dof(robot, xi, "xi")?;
    check_delta(delta)?;
    shift(robot, xi, delta, opts, None, None)
}

/// The shift of `xi`, optionally relative to an already shifted reference
/// trajectory `(xi_ref, shifted_ref)` with the same number of waypoints:
/// waypoints equal to the reference's are copied from its shift (so they map
/// to exactly the same shifted waypoint, and inherit its reachability), and
/// the others' continuation seed is `shifted_ref_t + (q_t - xi_ref_t)`.
/// `ee`, if given, holds the end-effector pose of each waypoint of `xi`
/// (from `Robot::forward`), which then need not be computed again for the
/// targets; entries of waypoints copied from the reference are not read.
fn shift(
    robot: &Robot,
    xi: &Trajectory,
    delta: &Vector3<f64>,
    opts: &IkOptions,
    reference: Option<(&Trajectory, &Shifted)>,
    ee: Option<&[Isometry3<f64>]>,
) -> Result<Shifted> {
    crate::kinematics::validate_options(opts)?;
    let n = xi.n_waypoints();
    let dof = robot.dof();
    let mut out = xi.clone();
    let mut unreachable = Vec::new();
    let mut frames = robot.new_frames();
    // One IK workspace for every waypoint: no allocation per solve.
    let mut ws = IkWorkspace::new(robot);
    let mut predicted = vec![0.0; dof];
    let mut best = vec![0.0; dof];
    let mut errors = Vec::with_capacity(n);

    for t in 0..n {
        let q = xi.waypoint(t);
        // The continuation seed, if there is one.
        let have_prediction = match reference {
            Some((xr, sr)) => {
                if xr.waypoint(t) == q {
                    out.waypoint_mut(t).copy_from_slice(sr.xi.waypoint(t));
                    if sr.unreachable.contains(&t) {
                        unreachable.push(t);
                    }
                    // The same shifted waypoint for the same target: the
                    // reference measured its errors.
                    errors.push(sr.errors[t]);
                    continue;
                }
                for (((p, s), a), b) in predicted
                    .iter_mut()
                    .zip(sr.xi.waypoint(t))
                    .zip(q)
                    .zip(xr.waypoint(t))
                {
                    *p = s + (a - b);
                }
                true
            }
            None if t > 0 => {
                for (((p, s), a), b) in predicted
                    .iter_mut()
                    .zip(out.waypoint(t - 1))
                    .zip(q)
                    .zip(xi.waypoint(t - 1))
                {
                    *p = s + (a - b);
                }
                true
            }
            None => false,
        };
        let mut target = match ee {
            Some(poses) => poses[t],
            None => {
                robot.forward(q, &mut frames);
                *frames.ee()
            }
        };
        target.translation.vector += delta;
        let goal = Goal::new(
            target.translation.vector,
            Some(target.rotation),
            opts.orientation_weight,
        );

        // The waypoint itself is |Delta| from its target with the right
        // orientation, so its cost needs no forward kinematics. The
        // continuation seed's forward kinematics go into the IK workspace,
        // where IK reuses them when it starts there.
        let mut seeds: [Option<&[f64]>; 2] = [Some(q), None];
        let mut first_forwarded = false;
        if have_prediction {
            robot.clamp_to_limits(&mut predicted);
            let own = delta.norm_squared();
            robot.forward(&predicted, &mut ws.frames);
            let cont = pose_error(ws.frames.ee(), &target, opts.orientation_weight).1;
            if cont < own {
                seeds = [Some(&predicted), Some(q)];
                first_forwarded = true;
            } else {
                seeds[1] = Some(&predicted);
            }
        }

        // Each seed in turn (IK restarts near it and across the joint ranges
        // when it stalls); if none reaches the pose, the waypoint keeps the
        // best iterate IK found from any of them.
        let mut solved = false;
        let mut best_cost = f64::INFINITY;
        for (k, seed) in seeds.iter().flatten().enumerate() {
            let outcome = robot.ik_in(&goal, seed, opts, &mut ws, k == 0 && first_forwarded);
            if outcome.converged {
                solved = true;
                break;
            }
            if outcome.cost < best_cost {
                best_cost = outcome.cost;
                best.copy_from_slice(&ws.q);
            }
        }
        let ee = if solved {
            out.waypoint_mut(t).copy_from_slice(&ws.q);
            ws.frames.ee()
        } else {
            unreachable.push(t);
            out.waypoint_mut(t).copy_from_slice(&best);
            robot.forward(&best, &mut frames);
            frames.ee()
        };
        // Errors of the returned waypoint, from its forward kinematics.
        errors.push((
            (ee.translation.vector - target.translation.vector).norm(),
            ee.rotation.angle_to(&target.rotation),
        ));
    }

    Ok(Shifted {
        xi: out,
        unreachable,
        max_position_error: errors.iter().fold(0.0, |m, e| m.max(e.0)),
        max_orientation_error: errors.iter().fold(0.0, |m, e| m.max(e.1)),
        errors,
    })
}

/// The weighted task-space error (position; w * rotation vector) from `ee` to
/// `target`, and its squared norm, the cost `Robot::ik` minimises.
fn pose_error(ee: &Isometry3<f64>, target: &Isometry3<f64>, w: f64) -> (Vector6<f64>, f64) {
    let p = target.translation.vector - ee.translation.vector;
    let r = (target.rotation * ee.rotation.inverse()).scaled_axis() * w;
    let e = Vector6::new(p.x, p.y, p.z, r.x, r.y, r.z);
    (e, e.norm_squared())
}

/// Options of [`diagnose`].
#[derive(Debug, Clone)]
pub struct DiagnosisOptions {
    /// lambda, k and beta_max of eq. (12), as for beta-hat.
    pub confidence: ConfidenceOptions,
    /// The u* solver (eq. 13).
    pub correction: CorrectionOptions,
    /// The inverse kinematics of the shifts.
    pub ik: IkOptions,
    /// A feature whose shifted value changes by at most this much
    /// (`|Phi_i(xi_H + Delta) - Phi_i(xi_R + Delta)|`) counts as unchanged: its
    /// u* is 0 without a solve, so that a 1e-12 wobble of a far-away feature is
    /// not chased along its vanishing gradient. Default 1e-3.
    pub feature_tolerance: f64,
}

impl Default for DiagnosisOptions {
    fn default() -> Self {
        Self {
            confidence: ConfidenceOptions::default(),
            correction: CorrectionOptions::default(),
            ik: IkOptions::default(),
            feature_tolerance: 1e-3,
        }
    }
}

/// The diagnosis of one feature.
#[derive(Debug, Clone)]
pub struct FeatureDiagnosis {
    pub name: String,
    /// Phi_i(xi_R) and Phi_i(xi_H), where the trajectories are.
    pub phi_r: f64,
    pub phi_h: f64,
    /// Phi_i(xi_R + Delta) and Phi_i(xi_H + Delta).
    pub phi_r_shifted: f64,
    pub phi_h_shifted: f64,
    /// u*_Delta,i of eq. (13) on the base xi_R + Delta, with its status. For a
    /// feature that changed by at most `feature_tolerance`, u = 0 (converged,
    /// 0 iterations, residual = the change).
    pub u_star: Correction,
    /// beta_Delta,i of eq. (12). 0.0 when u* did not converge: an unsolved u*
    /// is no explanation, and the status stays visible in `u_star`.
    pub beta: f64,
    /// The branch of the confidence convention that gave `beta`; `None` when
    /// u* did not converge (and `beta` is 0).
    pub beta_kind: Option<ConfidenceKind>,
}

/// The result of [`diagnose`].
#[derive(Debug, Clone)]
pub struct Diagnosis {
    pub delta: Vector3<f64>,
    /// One entry per feature of the set, in its order.
    pub features: Vec<FeatureDiagnosis>,
    /// xi_R + Delta and xi_H + Delta as used.
    pub xi_r_shifted: Trajectory,
    pub xi_h_shifted: Trajectory,
    /// Waypoints of xi_R + Delta and xi_H + Delta that IK could not reach.
    /// When not empty, the shifted trajectories (and so every phi_*_shifted,
    /// u* and beta) are computed on best-effort waypoints that are not at
    /// their shifted poses: see [`Diagnosis::reachable`].
    pub unreachable_r: Vec<usize>,
    pub unreachable_h: Vec<usize>,
    /// Largest end-effector position error of either shift, in metres.
    pub max_position_error: f64,
}

impl Diagnosis {
    /// True when both shifted trajectories reached every shifted pose.
    pub fn reachable(&self) -> bool {
        self.unreachable_r.is_empty() && self.unreachable_h.is_empty()
    }

    /// The diagnosis of the feature named `name`.
    pub fn feature(&self, name: &str) -> Option<&FeatureDiagnosis> {
        self.features.iter().find(|f| f.name == name)
    }
}

/// Algorithm 2's "diagnose misalignment" box for one push `u_h` at waypoint
/// `index` of `xi_r` and one object shift `delta` (training minus now).
///
/// xi_H = deform(xi_R, u_H, index); both are shifted by `delta`. xi_H + Delta
/// is shifted relative to xi_R + Delta: the waypoints the push did not move
/// map to exactly the same shifted waypoints, and the moved ones are seeded
/// from their xi_R + Delta counterparts plus the push's joint offset. The
/// deformation of the shifted problem acts on xi_R + Delta; because shifting is
/// nonlinear, xi_H + Delta is not exactly (xi_R + Delta) deformed by u_H, and
/// `||u*_Delta||` may exceed `||u_H||` (the confidence's `Excess` branch).
///
/// # Errors
/// Shape errors for a trajectory or push of the wrong size, NonFinite or
/// Value errors for `delta`, a zero push, a negative `feature_tolerance`, or
/// invalid options; those of [`optimal_correction`] and
/// [`crate::confidence::confidence`].
pub fn diagnose(
    fs: &FeatureSet,
    xi_r: &Trajectory,
    u_h: &[f64],
    deformation: &Deformation,
    index: usize,
    delta: &Vector3<f64>,
    opts: &DiagnosisOptions,
) -> Result<Diagnosis> {
    fs.check_trajectory(xi_r)?;
    check_delta(delta)?;
    if !(opts.feature_tolerance.is_finite() && opts.feature_tolerance >= 0.0) {
        return Err(Error::Value {
            arg: "feature_tolerance",
            problem: format!("must be finite and >= 0, got {}", Num(opts.feature_tolerance)),
        });
    }
    let xi_h = deformation.apply(xi_r, u_h, index)?;
    if u_h.iter().all(|v| *v == 0.0) {
        return Err(Error::Value {
            arg: "u_h",
            problem: "is the zero vector: there is no correction to explain".into(),
        });
    }
    let robot = fs.robot();
    // Phi of xi_R and xi_H first: its forward kinematics give the shifts'
    // targets.
    let mut ee_r = vec![Isometry3::identity(); xi_r.n_waypoints()];
    let mut ee_h = ee_r.clone();
    let (phi_r, phi_h) = phi_pair(fs, xi_r, &xi_h, Some((&mut ee_r, &mut ee_h)))?;
    let shifted_r = shift(robot, xi_r, delta, &opts.ik, None, Some(&ee_r))?;
    let shifted_h = shift(
        robot,
        &xi_h,
        delta,
        &opts.ik,
        Some((xi_r, &shifted_r)),
        Some(&ee_h),
    )?;
    let (phi_rs, phi_hs) = phi_pair(fs, &shifted_r.xi, &shifted_h.xi, None)?;

    let mut features = Vec::with_capacity(fs.len());
    for (i, f) in fs.features().iter().enumerate() {
        let change = phi_hs[i] - phi_rs[i];
        let u_star = if change.abs() <= opts.feature_tolerance {
            Correction {
                u: vec![0.0; robot.dof()],
                status: Status::Converged,
                iterations: 0,
                residual: change.abs(),
            }
        } else {
            optimal_correction(
                fs,
                &shifted_r.xi,
                &[phi_hs[i]],
                deformation,
                index,
                &[i],
                &opts.correction,
            )?
        };
        let (beta, beta_kind) = if u_star.converged() {
            let c = confidence(u_h, &u_star.u, &opts.confidence)?;
            (c.beta, Some(c.kind))
        } else {
            (0.0, None)
        };
        features.push(FeatureDiagnosis {
            name: f.name.clone(),
            phi_r: phi_r[i],
            phi_h: phi_h[i],
            phi_r_shifted: phi_rs[i],
            phi_h_shifted: phi_hs[i],
            u_star,
            beta,
            beta_kind,
        });
    }
    Ok(Diagnosis {
        delta: *delta,
        features,
        max_position_error: shifted_r.max_position_error.max(shifted_h.max_position_error),
        xi_r_shifted: shifted_r.xi,
        xi_h_shifted: shifted_h.xi,
        unreachable_r: shifted_r.unreachable,
        unreachable_h: shifted_h.unreachable,
    })
}

/// Where [`phi_pair`] writes the end-effector poses of its two trajectories.
type PosesOut<'a> = (&'a mut [Isometry3<f64>], &'a mut [Isometry3<f64>]);

/// Phi of two trajectories of the same length that share most waypoints (a
/// push moves only a window): the terms of the shared waypoints and segments
/// are evaluated once. Equal to `(fs.phi(a), fs.phi(b))` up to the order of
/// the sums. With `ee`, also writes the end-effector pose of every waypoint
/// of `a` and of `b` into it (from the same forward kinematics).
fn phi_pair(
    fs: &FeatureSet,
    a: &Trajectory,
    b: &Trajectory,
    mut ee: Option<PosesOut>,
) -> Result<(Vec<f64>, Vec<f64>)> {
    fs.check_trajectory(a)?;
    fs.check_trajectory(b)?;
    let all: Vec<usize> = (0..fs.len()).collect();
    let mut ws = fs.new_workspace();
    // add_waypoint runs no forward kinematics when every feature is a segment one.
    let point_features = fs.features().iter().any(|f| !f.is_segment());
    let pose_of = |q: &[f64], ws: &mut crate::features::Workspace| -> Isometry3<f64> {
        if !point_features {
            fs.robot().forward(q, ws.frames_mut());
        }
        *ws.frames_mut().ee()
    };
    let (mut shared, mut pa, mut pb) = (vec![0.0; fs.len()], vec![0.0; fs.len()], vec![0.0; fs.len()]);
    let same = |t: usize| a.waypoint(t) == b.waypoint(t);
    for t in 0..a.n_waypoints() {
        if same(t) {
            fs.add_waypoint(a.waypoint(t), &all, &mut ws, &mut shared, None);
            if let Some((ea, eb)) = ee.as_mut() {
                ea[t] = pose_of(a.waypoint(t), &mut ws);
                eb[t] = ea[t];
            }
        } else {
            fs.add_waypoint(a.waypoint(t), &all, &mut ws, &mut pa, None);
            if let Some((ea, _)) = ee.as_mut() {
                ea[t] = pose_of(a.waypoint(t), &mut ws);
            }
            fs.add_waypoint(b.waypoint(t), &all, &mut ws, &mut pb, None);
            if let Some((_, eb)) = ee.as_mut() {
                eb[t] = pose_of(b.waypoint(t), &mut ws);
            }
        }
    }
    if fs.has_segment(&all) {
        for t in 0..a.n_waypoints() - 1 {
            let (qa, qa1, qb, qb1) = (a.waypoint(t), a.waypoint(t + 1), b.waypoint(t), b.waypoint(t + 1));
            if same(t) && same(t + 1) {
                fs.add_segment(qa, qa1, &all, &mut shared, None);
            } else {
                fs.add_segment(qa, qa1, &all, &mut pa, None);
                fs.add_segment(qb, qb1, &all, &mut pb, None);
            }
        }
    }
    for ((s, x), y) in shared.iter().zip(&mut pa).zip(&mut pb) {
        *x += s;
        *y += s;
    }
    Ok((pa, pb))
}

/// Realignment (eq. 14), `phi~_i(R~, o~) = phi_i(R, o - Delta)`: a new
/// FeatureSet (same robot, same objects) in which each feature of `features`
/// (indices into `fs`) is wrapped as `Feature::shifted(old, Delta)` with
/// Delta = (training position of `object`) - `new_position`, i.e. the old
/// feature evaluated with the end effector displaced by Delta. Near the new
/// position the wrapped feature reads what the old one read near the training
/// position, and the old feature stays inside the wrapper. Works for every
/// per-waypoint feature, learned ones included (they read the task state).
///
/// # Errors
/// * [`Error::UnknownName`] if `object` is not an object of `fs`.
/// * [`Error::Value`] if `features` is empty or out of range, or names a
///   trajectory-level feature (efficiency), and the position errors of
///   [`FeatureSet::new`].
pub fn realign(
    fs: &FeatureSet,
    features: &[usize],
    object: &str,
    new_position: [f64; 3],
) -> Result<FeatureSet> {
    let names = fs.object_names();
    let Some(k) = names.iter().position(|n| n == object) else {
        return Err(Error::UnknownName {
            kind: "object",
            name: object.into(),
            hint: format!(" (objects: {names:?})"),
        });
    };
    crate::error::check_finite("new_position", &new_position)?;
    if features.is_empty() {
        return Err(Error::Value {
            arg: "features",
            problem: "at least one feature to realign is needed".into(),
        });
    }
    if let Some(&bad) = features.iter().find(|&&i| i >= fs.len()) {
        return Err(Error::Value {
            arg: "features",
            problem: format!("feature index {bad} out of range for {} features", fs.len()),
        });
    }
    let delta = fs.objects()[k] - Vector3::from(new_position);
    let out: Vec<Feature> = fs
        .features()
        .iter()
        .enumerate()
        .map(|(i, f)| {
            if features.contains(&i) {
                // Realign to where the object is now: replace an earlier shift.
                let trained = match &f.kind {
                    crate::features::FeatureKind::Shifted { inner, .. } => (**inner).clone(),
                    _ => f.clone(),
                };
                Feature::shifted(&f.name, trained, [delta.x, delta.y, delta.z])
            } else {
                f.clone()
            }
        })
        .collect();
    let objects = names
        .iter()
        .zip(fs.objects())
        .map(|(n, p)| (n.clone(), [p.x, p.y, p.z]))
        .collect();
    FeatureSet::new(fs.robot().clone(), out, objects)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::correction::optimal_correction;
    use crate::mlp::Mlp;
    use crate::test_support::{panda, PANDA_HOME};
    use nalgebra::Rotation3;

    /// The gripper pointing straight down (Panda grasp frame).
    fn down() -> Rotation3<f64> {
        Rotation3::from_matrix_unchecked(nalgebra::Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, -1.0)))
    }

    const T: usize = 20;
    const LAPTOP_TRAIN: [f64; 3] = [0.55, 0.0, 0.10];
    const LAPTOP_TEST: [f64; 3] = [0.46, 0.40, 0.10];
    const VASE: [f64; 3] = [0.30, -0.35, 0.16];

    fn delta() -> Vector3<f64> {
        Vector3::from(LAPTOP_TRAIN) - Vector3::from(LAPTOP_TEST)
    }

    /// The laptop-moved scenario: the joint-space line between IK solutions of
    /// two poses over the table, gripper down, passing over the laptop's new
    /// position; the robot's features were learned with the laptop at
    /// LAPTOP_TRAIN.
    fn scenario(
        start: [f64; 3],
        goal: [f64; 3],
        laptop_test: [f64; 3],
    ) -> (FeatureSet, FeatureSet, Trajectory) {
        let robot = panda();
        let o = IkOptions::default();
        let a = robot
            .ik(&Vector3::from(start), Some(&down()), &PANDA_HOME, &o)
            .unwrap()
            .q;
        let b = robot.ik(&Vector3::from(goal), Some(&down()), &a, &o).unwrap().q;
        let xi = Trajectory::straight_line(&a, &b, T).unwrap();
        let features = vec![
            Feature::proximity("laptop", "laptop", 0.15, false),
            Feature::proximity("vase", "vase", 0.10, false),
        ];
        let train = FeatureSet::new(
            robot.clone(),
            features.clone(),
            vec![("laptop".into(), LAPTOP_TRAIN), ("vase".into(), VASE)],
        )
        .unwrap();
        let test = FeatureSet::new(
            robot,
            features,
            vec![("laptop".into(), laptop_test), ("vase".into(), VASE)],
        )
        .unwrap();
        (train, test, xi)
    }

    /// u_H = J_v^T F at `index`.
    fn push(robot: &Robot, q: &[f64], force: Vector3<f64>) -> Vec<f64> {
        let j = robot.jacobian(q).unwrap();
        (0..robot.dof())
            .map(|c| j[(0, c)] * force.x + j[(1, c)] * force.y + j[(2, c)] * force.z)
            .collect()
    }

    /// A push "away from `o`": u_H = J_v^T F at `index`, F of `newtons` along the
    /// direction from `o` to the end effector averaged over the waypoints the
    /// push moves (weighted by the deformation's shape).
    fn away_push(
        robot: &Robot,
        xi: &Trajectory,
        d: &Deformation,
        index: usize,
        o: [f64; 3],
        newtons: f64,
    ) -> Vec<f64> {
        let s = d.shape(index).unwrap();
        let mut dir = Vector3::zeros();
        for (k, w) in s.weights.iter().enumerate() {
            let p = robot
                .ee_pose(xi.waypoint(s.first + k))
                .unwrap()
                .translation
                .vector;
            dir += (p - Vector3::from(o)).normalize() * *w;
        }
        push(robot, xi.waypoint(index), dir.normalize() * newtons)
    }

    fn closest(robot: &Robot, xi: &Trajectory, o: [f64; 3], last: usize) -> usize {
        let o = Vector3::from(o);
        (1..=last)
            .min_by(|&a, &b| {
                let da = (robot.ee_pose(xi.waypoint(a)).unwrap().translation.vector - o).norm();
                let db = (robot.ee_pose(xi.waypoint(b)).unwrap().translation.vector - o).norm();
                da.total_cmp(&db)
            })
            .unwrap()
    }

    fn norm(v: &[f64]) -> f64 {
        v.iter().map(|x| x * x).sum::<f64>().sqrt()
    }

    /// beta-hat of Algorithm 1 over all features that changed (as
    /// `corrigible.loop.Learner.detect` does).
    fn beta_hat(
        fs: &FeatureSet,
        xi: &Trajectory,
        u_h: &[f64],
        d: &Deformation,
        index: usize,
    ) -> (f64, Correction) {
        let xi_h = d.apply(xi, u_h, index).unwrap();
        let (pr, ph) = (fs.phi(xi).unwrap(), fs.phi(&xi_h).unwrap());
        let changed: Vec<usize> = (0..fs.len()).filter(|&i| (ph[i] - pr[i]).abs() > 1e-3).collect();
        let c = if changed.is_empty() {
            optimal_correction(
                fs,
                xi,
                &pr,
                d,
                index,
                &(0..fs.len()).collect::<Vec<_>>(),
                &Default::default(),
            )
            .unwrap()
        } else {
            let target: Vec<f64> = changed.iter().map(|&i| ph[i]).collect();
            optimal_correction(fs, xi, &target, d, index, &changed, &Default::default()).unwrap()
        };
        assert!(c.converged(), "{c:?}");
        (
            confidence(u_h, &c.u, &ConfidenceOptions::default()).unwrap().beta,
            c,
        )
    }

    #[test]
    fn shift_moves_every_end_effector_by_delta_and_keeps_orientation() {
        let (fs, _, xi) = scenario([0.30, 0.45, 0.20], [0.62, 0.40, 0.20], LAPTOP_TEST);
        let robot = fs.robot();
        let o = IkOptions::default();
        for d in [
            delta(),
            Vector3::new(0.0, 0.0, 0.1),
            Vector3::new(-0.05, 0.02, -0.03),
        ] {
            let s = shift_trajectory(robot, &xi, &d, &o).unwrap();
            assert!(s.reachable(), "{:?}", s.unreachable);
            assert_eq!(s.xi.n_waypoints(), T);
            for t in 0..T {
                let before = robot.ee_pose(xi.waypoint(t)).unwrap();
                let after = robot.ee_pose(s.xi.waypoint(t)).unwrap();
                let moved = after.translation.vector - before.translation.vector;
                assert!(
                    (moved - d).norm() < o.position_tolerance,
                    "waypoint {t}: moved {moved}"
                );
                assert!(after.rotation.angle_to(&before.rotation) < o.orientation_tolerance);
                for (v, (lo, hi)) in s.xi.waypoint(t).iter().zip(robot.joint_limits()) {
                    assert!(v >= lo && v <= hi);
                }
            }
            assert!(s.max_position_error < o.position_tolerance);
            assert!(s.max_orientation_error < o.orientation_tolerance);
            // Continuity: consecutive shifted waypoints stay about as close as the originals.
            let step = norm(
                &xi.waypoint(1)
                    .iter()
                    .zip(xi.waypoint(0))
                    .map(|(a, b)| a - b)
                    .collect::<Vec<_>>(),
            );
            for t in 1..T {
                let d: Vec<f64> =
                    s.xi.waypoint(t)
                        .iter()
                        .zip(s.xi.waypoint(t - 1))
                        .map(|(a, b)| a - b)
                        .collect();
                assert!(
                    norm(&d) < 3.0 * step + 0.05,
                    "jump of {} rad at waypoint {t}",
                    norm(&d)
                );
            }
        }
        // A zero shift returns the trajectory (IK converges at its seed).
        let s = shift_trajectory(robot, &xi, &Vector3::zeros(), &o).unwrap();
        assert_eq!(s.xi, xi);
    }

    #[test]
    fn shift_reports_unreachable_waypoints() {
        let (fs, _, xi) = scenario([0.30, 0.45, 0.20], [0.62, 0.40, 0.20], LAPTOP_TEST);
        let robot = fs.robot();
        let s = shift_trajectory(robot, &xi, &Vector3::new(3.0, 0.0, 0.0), &IkOptions::default()).unwrap();
        assert_eq!(s.unreachable, (0..T).collect::<Vec<_>>());
        assert!(!s.reachable());
        // The best iterate reaches toward the target (Panda reach is about 0.85 m).
        assert!(
            s.max_position_error > 2.0 && s.max_position_error < 3.0,
            "{}",
            s.max_position_error
        );
        for q in s.xi.waypoints() {
            for (v, (lo, hi)) in q.iter().zip(robot.joint_limits()) {
                assert!(v >= lo && v <= hi);
            }
        }
        let p0 = robot.ee_pose(xi.waypoint(0)).unwrap().translation.vector;
        let p1 = robot.ee_pose(s.xi.waypoint(0)).unwrap().translation.vector;
        assert!(
            p1.x > p0.x + 0.1,
            "the best iterate did not move toward the target: {p0} -> {p1}"
        );
    }

    #[test]
    fn shift_rejects_bad_input() {
        let (fs, _, xi) = scenario([0.30, 0.45, 0.20], [0.62, 0.40, 0.20], LAPTOP_TEST);
        let robot = fs.robot();
        let o = IkOptions::default();
        let bad = Vector3::new(f64::NAN, 0.0, 0.0);
        assert!(matches!(
            shift_trajectory(robot, &xi, &bad, &o),
            Err(Error::NonFinite { arg: "delta" })
        ));
        let far = Vector3::new(1e4, 0.0, 0.0);
        assert!(matches!(
            shift_trajectory(robot, &xi, &far, &o),
            Err(Error::Value { arg: "delta", .. })
        ));
        let narrow = Trajectory::new(3, 2, vec![0.0; 6]).unwrap();
        assert!(matches!(
            shift_trajectory(robot, &narrow, &delta(), &o),
            Err(Error::Shape { .. })
        ));
        let bad_opts = IkOptions {
            position_tolerance: -1.0,
            ..Default::default()
        };
        assert!(matches!(
            shift_trajectory(robot, &xi, &delta(), &bad_opts),
            Err(Error::Value { .. })
        ));
    }

    /// The paper's experiment: the human pushes the cup away from the laptop's
    /// new position. Without the shift no feature explains it; with Delta the
    /// laptop feature does and the vase feature does not.
    #[test]
    fn the_laptop_feature_explains_the_push_once_shifted() {
        let (fs, test, xi) = scenario([0.30, 0.45, 0.20], [0.62, 0.40, 0.20], LAPTOP_TEST);
        let robot = fs.robot();
        let d = Deformation::windowed(T, 0.05, 5).unwrap();
        let index = closest(robot, &xi, LAPTOP_TEST, d.last_index());
        let u_h = away_push(robot, &xi, &d, index, LAPTOP_TEST, 5.0);

        let (beta_plain, _) = beta_hat(&fs, &xi, &u_h, &d, index);
        let diag = diagnose(&fs, &xi, &u_h, &d, index, &delta(), &DiagnosisOptions::default()).unwrap();
        assert!(
            diag.reachable(),
            "{:?} {:?}",
            diag.unreachable_r,
            diag.unreachable_h
        );
        assert!(diag.max_position_error < 1e-5);
        // The targets taken from Phi's forward kinematics are the ones
        // shift_trajectory computes itself: the same shift, to the last bit.
        let alone = shift_trajectory(robot, &xi, &delta(), &DiagnosisOptions::default().ik).unwrap();
        assert_eq!(alone.xi, diag.xi_r_shifted);
        let laptop = diag.feature("laptop").unwrap();
        let vase = diag.feature("vase").unwrap();
        eprintln!(
            "index {index}, ||u_H|| = {:.3}, beta-hat {beta_plain:.4}\n{laptop:?}\n{vase:?}",
            norm(&u_h)
        );
        // Phi table like the paper's: small where the trajectories are, larger shifted.
        assert!(laptop.phi_r < 0.5 && laptop.phi_r_shifted > 5.0 * laptop.phi_r.max(0.1));
        assert!(
            laptop.phi_h_shifted < laptop.phi_r_shifted,
            "the push moves away from the laptop"
        );
        assert!(vase.phi_r_shifted < 1e-2 && vase.phi_h_shifted < 1e-2);
        assert_eq!(vase.u_star.norm(), 0.0);
        assert!(laptop.u_star.converged() && laptop.u_star.residual < 1e-8);
        assert!(
            laptop.beta > 20.0 * vase.beta,
            "laptop {} vs vase {}",
            laptop.beta,
            vase.beta
        );
        assert!(laptop.beta > 10.0 && vase.beta < 0.5);
        assert!(beta_plain < 0.5, "unshifted beta-hat {beta_plain}");
        // u* of the laptop is nearly the push itself.
        assert!(laptop.u_star.norm() > 0.9 * norm(&u_h));

        // Realign the laptop feature to the laptop's new position: now beta-hat is large.
        let realigned = realign(&fs, &[0], "laptop", LAPTOP_TEST).unwrap();
        assert_eq!(realigned.object_names(), ["laptop", "vase"]);
        let (beta_after, c) = beta_hat(&realigned, &xi, &u_h, &d, index);
        eprintln!("beta-hat after realign {beta_after:.4}, ||u*|| = {:.4}", c.norm());
        assert!(beta_after > 10.0 && beta_after > 20.0 * beta_plain);
        // And the realigned feature is the one the human has (laptop at its test position).
        let (a, b) = (realigned.phi(&xi).unwrap(), test.phi(&xi).unwrap());
        assert!((a[0] - b[0]).abs() < 1e-12 && (a[1] - b[1]).abs() < 1e-12);
    }

    /// A push the features cannot explain even shifted: the laptop beside the
    /// path at the cup's height, and a push straight up (for a height feature
    /// the robot lacks).
    #[test]
    fn a_height_push_is_explained_by_no_feature() {
        let test_pos = [0.47, 0.56, 0.215];
        let (fs, _, xi) = scenario([0.30, 0.45, 0.20], [0.62, 0.40, 0.20], test_pos);
        let robot = fs.robot();
        let d = Deformation::windowed(T, 0.05, 5).unwrap();
        let index = closest(robot, &xi, test_pos, d.last_index());
        let u_h = push(robot, xi.waypoint(index), Vector3::new(0.0, 0.0, 5.0));
        // Trained beside the path's shifted image, at the same height.
        let shift = Vector3::new(0.08, -0.46, 0.0);
        let train_pos: [f64; 3] = (Vector3::from(test_pos) + shift).into();
        let mut fs = fs;
        fs.set_object("laptop", train_pos).unwrap();
        let diag = diagnose(&fs, &xi, &u_h, &d, index, &shift, &DiagnosisOptions::default()).unwrap();
        assert!(diag.reachable());
        for f in &diag.features {
            eprintln!("{f:?}");
            assert!(f.u_star.converged(), "{f:?}");
            assert!(f.beta < 0.5, "{}: beta {}", f.name, f.beta);
        }
        // Realigning the laptop does not help either: the laptop feature cannot explain it.
        let realigned = realign(&fs, &[0], "laptop", test_pos).unwrap();
        let (beta_after, _) = beta_hat(&realigned, &xi, &u_h, &d, index);
        eprintln!("beta-hat after realign {beta_after:.4}");
        assert!(beta_after < 0.5, "{beta_after}");
    }

    #[test]
    fn unconverged_u_star_gives_zero_beta_and_keeps_its_status() {
        let (fs, _, xi) = scenario([0.30, 0.45, 0.20], [0.62, 0.40, 0.20], LAPTOP_TEST);
        let robot = fs.robot();
        let d = Deformation::windowed(T, 0.05, 5).unwrap();
        let index = closest(robot, &xi, LAPTOP_TEST, d.last_index());
        let p = robot.ee_pose(xi.waypoint(index)).unwrap().translation.vector;
        let u_h = push(
            robot,
            xi.waypoint(index),
            (p - Vector3::from(LAPTOP_TEST)).normalize() * 10.0,
        );
        let opts = DiagnosisOptions {
            correction: CorrectionOptions {
                max_iterations: 0,
                ..Default::default()
            },
            ..Default::default()
        };
        let diag = diagnose(&fs, &xi, &u_h, &d, index, &delta(), &opts).unwrap();
        let laptop = diag.feature("laptop").unwrap();
        assert_eq!(laptop.u_star.status, Status::MaxIterations);
        assert_eq!(laptop.beta, 0.0);
        assert_eq!(laptop.beta_kind, None);
        // The vase needed no solve.
        let vase = diag.feature("vase").unwrap();
        assert!(vase.u_star.converged() && vase.beta > 0.0 && vase.beta_kind.is_some());
    }

    #[test]
    fn diagnose_rejects_bad_input() {
        let (fs, _, xi) = scenario([0.30, 0.45, 0.20], [0.62, 0.40, 0.20], LAPTOP_TEST);
        let d = Deformation::windowed(T, 0.05, 5).unwrap();
        let o = DiagnosisOptions::default();
        let u = [1.0; 7];
        assert!(matches!(
            diagnose(&fs, &xi, &[0.0; 7], &d, 6, &delta(), &o),
            Err(Error::Value { arg: "u_h", .. })
        ));
        assert!(matches!(
            diagnose(&fs, &xi, &[1.0; 6], &d, 6, &delta(), &o),
            Err(Error::Shape { .. })
        ));
        assert!(diagnose(&fs, &xi, &u, &d, 19, &delta(), &o).is_err());
        let nan = Vector3::new(0.0, f64::NAN, 0.0);
        assert!(matches!(
            diagnose(&fs, &xi, &u, &d, 6, &nan, &o),
            Err(Error::NonFinite { .. })
        ));
        let bad = DiagnosisOptions {
            feature_tolerance: -1.0,
            ..Default::default()
        };
        assert!(matches!(
            diagnose(&fs, &xi, &u, &d, 6, &delta(), &bad),
            Err(Error::Value {
                arg: "feature_tolerance",
                ..
            })
        ));
        let d10 = Deformation::windowed(10, 0.05, 5).unwrap();
        assert!(matches!(
            diagnose(&fs, &xi, &u, &d10, 1, &delta(), &o),
            Err(Error::Shape { .. })
        ));
    }

    /// phi~(xi) = phi(xi + Delta): the realigned feature where the object
    /// stands now equals the trained one on the shifted trajectory.
    #[test]
    fn realigned_feature_equals_the_old_one_on_the_shifted_trajectory() {
        let robot = panda();
        let (fs, _, xi) = scenario([0.30, 0.45, 0.20], [0.62, 0.40, 0.20], LAPTOP_TEST);
        // A second feature on the laptop, trained with it too, which is not realigned.
        let fs = FeatureSet::new(
            robot.clone(),
            vec![
                fs.features()[0].clone(),
                fs.features()[1].clone(),
                Feature::proximity("laptop_wide", "laptop", 0.3, true),
                Feature::height("height", 0.0, 0.5),
            ],
            vec![("laptop".into(), LAPTOP_TRAIN), ("vase".into(), VASE)],
        )
        .unwrap();
        let realigned = realign(&fs, &[0], "laptop", LAPTOP_TEST).unwrap();
        assert_eq!(realigned.names(), fs.names());
        let shifted = shift_trajectory(&robot, &xi, &delta(), &IkOptions::default()).unwrap();
        assert!(shifted.reachable());
        let new = realigned.waypoint_values(&xi).unwrap();
        let old_shifted = fs.waypoint_values(&shifted.xi).unwrap();
        let old = fs.waypoint_values(&xi).unwrap();
        let m = fs.len();
        for t in 0..T {
            let (a, b) = (new[t * m], old_shifted[t * m]);
            // |d phi / d p| <= 1 / (sigma sqrt(e)) ~ 4 per metre; IK is within 1e-5 m.
            assert!((a - b).abs() < 1e-4, "waypoint {t}: {a} vs {b}");
            for k in 1..m {
                assert_eq!(new[t * m + k], old[t * m + k], "feature {k} must not change");
            }
        }
        // The near-the-new-position value is large, the old one small.
        let phi_new = realigned.phi(&xi).unwrap()[0];
        let phi_old = fs.phi(&xi).unwrap()[0];
        assert!(phi_new > 5.0 * phi_old, "{phi_new} vs {phi_old}");

        // Realigning again replaces the shift: back at the training position
        // the wrapped feature is the trained one.
        let back = realign(&realigned, &[0], "laptop", LAPTOP_TRAIN).unwrap();
        match &back.features()[0].kind {
            crate::features::FeatureKind::Shifted { delta, .. } => assert_eq!(delta.norm(), 0.0),
            other => panic!("{other:?}"),
        }
        assert_eq!(back.phi(&xi).unwrap(), fs.phi(&xi).unwrap());
    }

    /// A learned feature (a network on the task state) realigns the same way.
    #[test]
    fn a_learned_feature_realigns_through_the_wrapper() {
        let robot = panda();
        let (_, _, xi) = scenario([0.30, 0.45, 0.20], [0.62, 0.40, 0.20], LAPTOP_TEST);
        let dim = crate::features::raw_state_dim(1);
        let fs = FeatureSet::new(
            robot.clone(),
            vec![Feature::learned("mlp", Mlp::random(&[dim, 8, 1], 3))],
            vec![("laptop".into(), LAPTOP_TRAIN)],
        )
        .unwrap();
        let realigned = realign(&fs, &[0], "laptop", LAPTOP_TEST).unwrap();
        let shifted = shift_trajectory(&robot, &xi, &delta(), &IkOptions::default()).unwrap();
        assert!(shifted.reachable());
        let new = realigned.waypoint_values(&xi).unwrap();
        let old = fs.waypoint_values(&shifted.xi).unwrap();
        for t in 0..T {
            // The network reads the EE pose: IK keeps it to 1e-5 m and 1e-4 rad.
            assert!(
                (new[t] - old[t]).abs() < 1e-3 * (1.0 + old[t].abs()),
                "waypoint {t}"
            );
        }
    }

    #[test]
    fn realign_errors_are_honest() {
        let robot = panda();
        let (fs, _, _) = scenario([0.30, 0.45, 0.20], [0.62, 0.40, 0.20], LAPTOP_TEST);
        let p = LAPTOP_TEST;
        assert!(matches!(
            realign(&fs, &[0], "desk", p),
            Err(Error::UnknownName { kind: "object", .. })
        ));
        assert!(matches!(
            realign(&fs, &[], "laptop", p),
            Err(Error::Value { arg: "features", .. })
        ));
        assert!(matches!(
            realign(&fs, &[5], "laptop", p),
            Err(Error::Value { arg: "features", .. })
        ));
        assert!(matches!(
            realign(&fs, &[0], "laptop", [f64::NAN, 0.0, 0.0]),
            Err(Error::NonFinite { .. })
        ));
        // A trajectory-level feature has no end effector to shift.
        let eff = FeatureSet::new(
            robot,
            vec![Feature::efficiency("e", 1.0)],
            vec![("laptop".into(), LAPTOP_TRAIN)],
        )
        .unwrap();
        assert!(matches!(
            realign(&eff, &[0], "laptop", p),
            Err(Error::Value { .. })
        ));
    }
}
