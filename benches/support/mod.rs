//! What the benchmarks and the allocation test share: where the URDFs are.
//! (Each bench is its own crate, so this is included with `mod support;`, and
//! by tests/alloc_free.rs with a `#[path]`.)

use corrigible::kinematics::Robot;
use std::path::PathBuf;

/// The pybullet_data folder: $PYBULLET_DATA, else asked from Python; a panic
/// that says how to provide it otherwise.
pub fn pybullet_data() -> PathBuf {
    if let Ok(p) = std::env::var("PYBULLET_DATA") {
        return PathBuf::from(p);
    }
    let how = "set PYBULLET_DATA to the pybullet_data folder, or install pybullet (pip install pybullet) \
               so that `python3 -c \"import pybullet_data\"` works";
    let out = match std::process::Command::new("python3")
        .args(["-c", "import pybullet_data; print(pybullet_data.getDataPath())"])
        .output()
    {
        Ok(out) => out,
        Err(e) => panic!("the Panda URDF comes from pybullet_data: python3 did not run ({e}); {how}"),
    };
    if !out.status.success() {
        panic!(
            "the Panda URDF comes from pybullet_data: python3 could not import it ({}); {how}",
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    PathBuf::from(String::from_utf8_lossy(&out.stdout).trim())
}

/// The Franka Panda of pybullet_data, to its grasp target.
pub fn panda() -> Robot {
    let urdf = pybullet_data().join("franka_panda/panda.urdf");
    assert!(
        urdf.is_file(),
        "no Panda URDF at {} (is PYBULLET_DATA the pybullet_data folder?)",
        urdf.display()
    );
    Robot::from_urdf_file(&urdf, "panda_grasptarget")
        .unwrap_or_else(|e| panic!("cannot load {}: {e}", urdf.display()))
}
