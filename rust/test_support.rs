//! Shared helpers for unit tests: the arms shipped in pybullet_data.

use crate::features::{Feature, FeatureSet};
use crate::kinematics::Robot;
use crate::trajectory::Trajectory;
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

/// A Panda configuration well inside the limits with the gripper over the table.
pub const PANDA_HOME: [f64; 7] = [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8];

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
