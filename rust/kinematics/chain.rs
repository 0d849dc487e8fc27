//! Forward kinematics and the geometric Jacobian along the chain: the
//! allocation-free inner loop every feature, plan and correction runs on.

use nalgebra::{Isometry3, Matrix6xX, UnitQuaternion, Vector3};

use super::*;
use crate::error::{check_finite, check_len, Result};

impl Robot {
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::Error;
    use crate::test_support::*;
    use rand::rngs::StdRng;
    use rand::SeedableRng;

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
}
