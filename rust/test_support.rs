//! Shared helpers for unit tests: the arms shipped in pybullet_data, random
//! configurations and rotations.

use crate::features::{Feature, FeatureSet};
use crate::kinematics::Robot;
use crate::trajectory::Trajectory;
use nalgebra::{Matrix3, Matrix6xX};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use std::f64::consts::PI;
use std::path::PathBuf;

/// The pybullet_data folder: $PYBULLET_DATA, else asked from Python. Panics
/// (failing the test) when neither is available: these tests need the URDFs.
pub fn pybullet_data() -> PathBuf {
    if let Ok(p) = std::env::var("PYBULLET_DATA") {
        return PathBuf::from(p);
    }
    let out = std::process::Command::new("python3")
        .args(["-c", "import pybullet_data; print(pybullet_data.getDataPath())"])
        .output()
        .expect("python3 must run to locate pybullet_data (or set PYBULLET_DATA)");
    assert!(
        out.status.success(),
        "pybullet is needed for these tests (pip install pybullet) or set PYBULLET_DATA"
    );
    PathBuf::from(String::from_utf8(out.stdout).unwrap().trim())
}

pub fn panda() -> Robot {
    Robot::from_urdf_file(
        &pybullet_data().join("franka_panda/panda.urdf"),
        "panda_grasptarget",
    )
    .unwrap()
}

pub fn kuka() -> Robot {
    Robot::from_urdf_file(&pybullet_data().join("kuka_iiwa/model.urdf"), "lbr_iiwa_link_7").unwrap()
}

/// Random configuration within the limits (unlimited joints in [-pi, pi]).
pub fn random_q(robot: &Robot, rng: &mut StdRng) -> Vec<f64> {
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

pub fn rot_x(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(1.0, 0.0, 0.0, 0.0, c, -s, 0.0, s, c)
}

pub fn rot_y(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c)
}

pub fn rot_z(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
}

/// `Robot::jacobian` and `Frames::jacobian_into` agree exactly and match
/// central differences of `Robot::ee_pose` at `configs` random configurations.
pub fn check_jacobian_fd(robot: &Robot, configs: usize, seed: u64) {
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

/// A Panda configuration well inside the limits with the gripper over the table.
pub const PANDA_HOME: [f64; 7] = [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8];

/// |a - b| <= tol relative to b (absolute when b = 0).
pub fn rel_close(a: f64, b: f64, tol: f64) -> bool {
    if b == 0.0 {
        a.abs() <= tol
    } else {
        ((a - b) / b).abs() <= tol
    }
}

/// A tiny deterministic generator for test inputs: uniform in [0, 1).
pub fn lcg(seed: &mut u64) -> f64 {
    *seed = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    ((*seed >> 11) as f64) / ((1u64 << 53) as f64)
}

/// The Panda moving across the table past a laptop and a vase (next to
/// waypoint 8) with the given extra features and objects appended.
pub fn crossing_scene(
    extra: Vec<Feature>,
    extra_objects: Vec<(String, [f64; 3])>,
) -> (FeatureSet, Trajectory) {
    let robot = panda();
    let mut goal = PANDA_HOME;
    goal[0] += 1.0;
    goal[1] += 0.3;
    let xi = Trajectory::straight_line(&PANDA_HOME, &goal, 20).unwrap();
    let p = robot.ee_pose(xi.waypoint(8)).unwrap().translation.vector;
    let mut features = vec![
        Feature::proximity("laptop", "laptop", 0.15, false),
        Feature::proximity("vase", "vase", 0.2, false),
    ];
    features.extend(extra);
    let mut objects = vec![
        ("laptop".to_string(), [p.x + 0.05, p.y - 0.05, p.z - 0.05]),
        ("vase".to_string(), [p.x - 0.1, p.y + 0.15, p.z]),
    ];
    objects.extend(extra_objects);
    (FeatureSet::new(robot, features, objects).unwrap(), xi)
}
