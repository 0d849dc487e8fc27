//! The shifted trajectories of Algorithm 2: every end-effector position
//! moved by Delta through the one IK descent (`Robot::ik_in`), seeded by
//! continuation along the trajectory.

use crate::error::{check_finite, Error, Result};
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

pub(super) fn check_delta(delta: &Vector3<f64>) -> Result<()> {
    check_finite("delta", delta.as_slice())?;
    if delta.norm() > MAX_DELTA {
        return Err(Error::Value {
            arg: "delta",
            problem: format!("|delta| = {:e} m is beyond 1 km", delta.norm()),
        });
    }
    Ok(())
}

pub(super) fn check_dof(robot: &Robot, xi: &Trajectory, arg: &'static str) -> Result<()> {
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
pub(super) fn shift(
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::diagnosis::tests::*;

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
}
