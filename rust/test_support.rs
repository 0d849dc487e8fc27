//! Shared helpers for unit tests: the arms shipped in pybullet_data.

use crate::kinematics::Robot;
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
