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
//!
//! Stage 6 of the pipeline: `shift` builds the shifted trajectories, this
//! file computes beta_Delta per feature, [`realign`] moves the diagnosed
//! features (training a missing one is [`crate::training`]).

mod realign;
mod shift;

pub use realign::realign;
use shift::{check_delta, shift};
pub use shift::{shift_trajectory, Shifted};

use crate::confidence::{confidence, ConfidenceKind, ConfidenceOptions};
use crate::correction::{optimal_correction_from, Correction, CorrectionOptions, Status};
use crate::deformation::Deformation;
use crate::error::{Error, Num, Result};
use crate::features::FeatureSet;
use crate::kinematics::IkOptions;
use crate::trajectory::Trajectory;
use nalgebra::{Isometry3, Vector3};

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
    // The push is also every u*_Delta solve's start: checked under its own name.
    crate::error::check_len("u_h", u_h, fs.robot().dof())?;
    crate::limits::check_magnitude("u_h", u_h)?;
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
            // From the human's push: the shifted pair is xi_R's and xi_H's
            // poses moved by Delta, so u_H nearly meets the shifted target
            // and the restoration is short (from 0 it took 40 iterations for
            // the criterion scene's first feature).
            optimal_correction_from(
                fs,
                &shifted_r.xi,
                &[phi_hs[i]],
                deformation,
                index,
                &[i],
                &opts.correction,
                Some(u_h),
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::correction::optimal_correction;
    use crate::features::Feature;
    use crate::kinematics::Robot;
    use crate::test_support::{panda, PANDA_HOME};
    use nalgebra::Rotation3;

    /// The gripper pointing straight down (Panda grasp frame).
    pub(super) fn down() -> Rotation3<f64> {
        Rotation3::from_matrix_unchecked(nalgebra::Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, -1.0)))
    }

    pub(super) const T: usize = 20;
    pub(super) const LAPTOP_TRAIN: [f64; 3] = [0.55, 0.0, 0.10];
    pub(super) const LAPTOP_TEST: [f64; 3] = [0.46, 0.40, 0.10];
    pub(super) const VASE: [f64; 3] = [0.30, -0.35, 0.16];

    pub(super) fn delta() -> Vector3<f64> {
        Vector3::from(LAPTOP_TRAIN) - Vector3::from(LAPTOP_TEST)
    }

    /// The laptop-moved scenario: the joint-space line between IK solutions of
    /// two poses over the table, gripper down, passing over the laptop's new
    /// position; the robot's features were learned with the laptop at
    /// LAPTOP_TRAIN.
    pub(super) fn scenario(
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
    pub(super) fn push(robot: &Robot, q: &[f64], force: Vector3<f64>) -> Vec<f64> {
        let j = robot.jacobian(q).unwrap();
        (0..robot.dof())
            .map(|c| j[(0, c)] * force.x + j[(1, c)] * force.y + j[(2, c)] * force.z)
            .collect()
    }

    /// A push "away from `o`": u_H = J_v^T F at `index`, F of `newtons` along the
    /// direction from `o` to the end effector averaged over the waypoints the
    /// push moves (weighted by the deformation's shape).
    pub(super) fn away_push(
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

    pub(super) fn closest(robot: &Robot, xi: &Trajectory, o: [f64; 3], last: usize) -> usize {
        let o = Vector3::from(o);
        (1..=last)
            .min_by(|&a, &b| {
                let da = (robot.ee_pose(xi.waypoint(a)).unwrap().translation.vector - o).norm();
                let db = (robot.ee_pose(xi.waypoint(b)).unwrap().translation.vector - o).norm();
                da.total_cmp(&db)
            })
            .unwrap()
    }

    pub(super) fn norm(v: &[f64]) -> f64 {
        v.iter().map(|x| x * x).sum::<f64>().sqrt()
    }

    /// beta-hat of Algorithm 1 over all features that changed (as
    /// `corrigible.loop.Learner.detect` does).
    pub(super) fn beta_hat(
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
}
