//! The link model from the URDF: each link's `<collision>` geometry (mesh
//! vertices, primitives) bounded by one capsule along its principal axis.

use super::*;
use crate::error::{Error, Result};
use crate::kinematics::{parse_urdf, Robot};
use crate::limits::MAX_URDF_BYTES;
use nalgebra::{Isometry3, Matrix3, Point3, SymmetricEigen, Translation3, UnitQuaternion, Vector3};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

fn pose_of(xyz: [f64; 3], rpy: [f64; 3], what: &str) -> Result<Isometry3<f64>> {
    if !xyz.iter().chain(&rpy).all(|v| v.is_finite()) || xyz.iter().any(|v| v.abs() > MAX_LENGTH) {
        return Err(Error::Urdf(format!("{what} has a non-finite or huge origin")));
    }
    Ok(Isometry3::from_parts(
        Translation3::new(xyz[0], xyz[1], xyz[2]),
        UnitQuaternion::from_euler_angles(rpy[0], rpy[1], rpy[2]),
    ))
}

/// The bounding capsules of every link with collision geometry that the
/// chain of `robot` carries (see the module doc).
pub fn fit_capsules(robot: &Robot, urdf: &Path) -> Result<Vec<LinkCapsule>> {
    let cannot = |e: std::io::Error| Error::Urdf(format!("cannot read URDF file '{}': {e}", urdf.display()));
    let file = std::fs::File::open(urdf).map_err(cannot)?;
    let mut xml = String::new();
    std::io::Read::read_to_string(
        &mut std::io::Read::take(file, MAX_URDF_BYTES as u64 + 1),
        &mut xml,
    )
    .map_err(cannot)?;
    let model = parse_urdf(&xml).map_err(|e| Error::Urdf(format!("URDF file '{}': {e}", urdf.display())))?;
    let dir = urdf.parent().unwrap_or(Path::new(".")).to_path_buf();
    let chain: HashMap<&str, usize> = robot
        .link_names()
        .iter()
        .enumerate()
        .map(|(i, n)| (n.as_str(), i))
        .collect();
    let parent: HashMap<&str, &urdf_rs::Joint> =
        model.joints.iter().map(|j| (j.child.link.as_str(), j)).collect();
    let mut out = Vec::new();
    // Links with collision geometry that reach none of the robot's links.
    let mut off_chain = 0;
    for link in &model.links {
        if link.collision.is_empty() {
            continue;
        }
        // Up to the chain: the link's pose in the chain link's frame.
        let mut t = Isometry3::identity();
        let mut cur = link.name.as_str();
        let mut hops = 0;
        let on = loop {
            if let Some(&i) = chain.get(cur) {
                break Some(i);
            }
            let Some(j) = parent.get(cur) else { break None };
            hops += 1;
            if hops > model.joints.len() {
                break None;
            }
            let origin = pose_of(j.origin.xyz.0, j.origin.rpy.0, &format!("joint '{}'", j.name))?;
            let axis = Vector3::from(j.axis.xyz.0);
            let held = 0.0f64.clamp(j.limit.lower.min(j.limit.upper), j.limit.upper.max(j.limit.lower));
            let motion = match j.joint_type {
                urdf_rs::JointType::Revolute | urdf_rs::JointType::Continuous if axis.norm() > 1e-9 => {
                    let a = nalgebra::Unit::new_normalize(axis);
                    let v = if j.joint_type == urdf_rs::JointType::Continuous {
                        0.0
                    } else {
                        held
                    };
                    Isometry3::from_parts(Translation3::identity(), UnitQuaternion::from_axis_angle(&a, v))
                }
                urdf_rs::JointType::Prismatic if axis.norm() > 1e-9 => Isometry3::from_parts(
                    Translation3::from(axis.normalize() * held),
                    UnitQuaternion::identity(),
                ),
                _ => Isometry3::identity(),
            };
            t = origin * motion * t;
            cur = j.parent.link.as_str();
        };
        let Some(chain_link) = on else {
            off_chain += 1;
            continue;
        };
        let mut points: Vec<(Vector3<f64>, f64)> = Vec::new();
        for c in &link.collision {
            let what = format!("link '{}' collision", link.name);
            let frame = t * pose_of(c.origin.xyz.0, c.origin.rpy.0, &what)?;
            let local: Vec<(Vector3<f64>, f64)> = match &c.geometry {
                urdf_rs::Geometry::Box { size } => {
                    let h = Vector3::from(size.0) / 2.0;
                    (0..8)
                        .map(|k| {
                            let s = |b: usize| if k >> b & 1 == 1 { 1.0 } else { -1.0 };
                            (Vector3::new(s(0) * h.x, s(1) * h.y, s(2) * h.z), 0.0)
                        })
                        .collect()
                }
                urdf_rs::Geometry::Cylinder { radius, length }
                | urdf_rs::Geometry::Capsule { radius, length } => {
                    let z = Vector3::z() * (length / 2.0);
                    vec![(z, *radius), (-z, *radius)]
                }
                urdf_rs::Geometry::Sphere { radius } => vec![(Vector3::zeros(), *radius)],
                urdf_rs::Geometry::Mesh { filename, scale } => {
                    let s = scale.map(|v| Vector3::from(v.0)).unwrap_or(Vector3::repeat(1.0));
                    read_mesh_vertices(&resolve_mesh(&dir, filename)?)?
                        .into_iter()
                        .map(|v| (v.component_mul(&s), 0.0))
                        .collect()
                }
            };
            for (p, pad) in local {
                if !(p.iter().all(|v| v.is_finite())
                    && pad.is_finite()
                    && pad >= 0.0
                    && p.norm() <= MAX_LENGTH)
                {
                    return Err(Error::Urdf(format!("{what}: a non-finite or huge size")));
                }
                points.push(((frame * Point3::from(p)).coords, pad));
            }
        }
        if let Some((a, b, radius)) = bounding_capsule(&points) {
            out.push(LinkCapsule {
                link: chain_link,
                source: link.name.clone(),
                a,
                b,
                radius,
            });
        }
    }
    // Geometry on links of another robot only: a scene from it would check
    // nothing and pass every plan.
    if out.is_empty() && off_chain > 0 {
        return Err(Error::Urdf(format!(
            "URDF file '{}': its collision geometry ({off_chain} links) is on none of the robot's \
             links ({}): is it the robot's own URDF?",
            urdf.display(),
            robot.link_names().join(", ")
        )));
    }
    Ok(out)
}

/// A capsule (a, b, r) holding every ball (point, pad) (see the module doc).
fn bounding_capsule(points: &[(Vector3<f64>, f64)]) -> Option<(Vector3<f64>, Vector3<f64>, f64)> {
    if points.is_empty() {
        return None;
    }
    let n = points.len() as f64;
    let m = points.iter().map(|(p, _)| p).sum::<Vector3<f64>>() / n;
    let mut cov = Matrix3::zeros();
    for (p, _) in points {
        let d = p - m;
        cov += d * d.transpose();
    }
    let eig = SymmetricEigen::new(cov);
    let u: Vector3<f64> = eig.eigenvectors.column(eig.eigenvalues.imax()).into_owned();
    let u = if u.norm() > 0.0 {
        u.normalize()
    } else {
        Vector3::x()
    };
    let split = |p: &Vector3<f64>| {
        let t = (p - m).dot(&u);
        (t, (p - m - u * t).norm())
    };
    // A floor so a degenerate (point-like, no-pad) geometry still has a radius.
    let r = points
        .iter()
        .map(|(p, pad)| split(p).1 + pad)
        .fold(1e-6, f64::max);
    let (mut t0, mut t1) = (f64::INFINITY, f64::NEG_INFINITY);
    for (p, pad) in points {
        let (t, d) = split(p);
        let reach = ((r - pad).powi(2) - d * d).max(0.0).sqrt();
        t0 = t0.min(t + reach);
        t1 = t1.max(t - reach);
    }
    if t0 <= t1 {
        return Some((m + u * t0, m + u * t1, r));
    }
    let c = m + u * ((t0 + t1) / 2.0);
    let r = points
        .iter()
        .map(|(p, pad)| (p - c).norm() + pad)
        .fold(1e-6, f64::max);
    Some((c, c, r))
}

/// A mesh file named in a URDF: `package://` and `file://` prefixes dropped,
/// relative to the URDF's folder (also without the package's name, the way
/// PyBullet looks it up).
fn resolve_mesh(dir: &Path, filename: &str) -> Result<PathBuf> {
    let rest = filename
        .strip_prefix("package://")
        .or_else(|| filename.strip_prefix("file://"))
        .unwrap_or(filename);
    let mut tries = vec![dir.join(rest)];
    if let Some((_, tail)) = rest.split_once('/') {
        tries.push(dir.join(tail));
    }
    tries.iter().find(|p| p.is_file()).cloned().ok_or_else(|| {
        Error::Urdf(format!(
            "collision mesh '{filename}' not found (looked in {tries:?})"
        ))
    })
}

/// The vertices of an OBJ or STL (ASCII or binary) mesh.
fn read_mesh_vertices(path: &Path) -> Result<Vec<Vector3<f64>>> {
    let cannot = |e: String| Error::Urdf(format!("collision mesh '{}': {e}", path.display()));
    let size = std::fs::metadata(path).map_err(|e| cannot(e.to_string()))?.len();
    if size > MAX_MESH_BYTES {
        return Err(cannot(format!("larger than {MAX_MESH_BYTES} bytes")));
    }
    let bytes = std::fs::read(path).map_err(|e| cannot(e.to_string()))?;
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    let parse3 = |it: &mut dyn Iterator<Item = &str>| -> Option<Vector3<f64>> {
        let v: Vec<f64> = it.take(3).filter_map(|s| s.parse().ok()).collect();
        (v.len() == 3).then(|| Vector3::new(v[0], v[1], v[2]))
    };
    let text_vertices = |prefix: &str| -> Vec<Vector3<f64>> {
        String::from_utf8_lossy(&bytes)
            .lines()
            .filter_map(|l| {
                let mut it = l.split_whitespace();
                (it.next() == Some(prefix)).then(|| parse3(&mut it)).flatten()
            })
            .collect()
    };
    let vertices = match ext.as_str() {
        "obj" => text_vertices("v"),
        "stl" => {
            let ascii = bytes.starts_with(b"solid") && bytes.windows(5).any(|w| w == b"facet");
            if ascii {
                text_vertices("vertex")
            } else {
                if bytes.len() < 84 {
                    return Err(cannot("a binary STL shorter than its header".into()));
                }
                let n = u32::from_le_bytes([bytes[80], bytes[81], bytes[82], bytes[83]]) as usize;
                if bytes.len() < 84 + 50 * n {
                    return Err(cannot(format!("{n} triangles announced, fewer present")));
                }
                let f = |o: usize| {
                    f32::from_le_bytes([bytes[o], bytes[o + 1], bytes[o + 2], bytes[o + 3]]) as f64
                };
                (0..n)
                    .flat_map(|t| (0..3).map(move |k| 84 + 50 * t + 12 + 12 * k))
                    .map(|o| Vector3::new(f(o), f(o + 4), f(o + 8)))
                    .collect()
            }
        }
        other => {
            return Err(cannot(format!(
                "unsupported mesh format '.{other}' (OBJ and STL are read)"
            )))
        }
    };
    if vertices.is_empty() {
        return Err(cannot("no vertices".into()));
    }
    Ok(vertices)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::collision::tests::*;
    use crate::test_support::pybullet_data;

    #[test]
    fn the_panda_model_bounds_its_meshes() {
        let s = panda_scene(vec![]);
        let names: Vec<&str> = s.capsules().iter().map(|c| c.source.as_str()).collect();
        for want in [
            "panda_link1",
            "panda_link7",
            "panda_hand",
            "panda_leftfinger",
            "panda_rightfinger",
        ] {
            assert!(names.contains(&want), "{names:?}");
        }
        // Every mesh vertex lies inside its capsule.
        let dir = pybullet_data().join("franka_panda/meshes/collision");
        let files = (1..=7).map(|i| (format!("panda_link{i}"), format!("link{i}.obj")));
        for (link, file) in files.chain([("panda_hand".to_string(), "hand.obj".to_string())]) {
            let c = s.capsules().iter().find(|c| c.source == link).unwrap();
            // These links' collision origins are the identity in the Panda's URDF.
            for v in read_mesh_vertices(&dir.join(&file)).unwrap() {
                let ab = c.b - c.a;
                let t = if ab.norm() > 0.0 {
                    ((v - c.a).dot(&ab) / ab.norm_squared()).clamp(0.0, 1.0)
                } else {
                    0.0
                };
                let d = (v - (c.a + ab * t)).norm();
                assert!(
                    d <= c.radius + 1e-12,
                    "{link}: vertex {v:?} at {d} > {}",
                    c.radius
                );
            }
            assert!(c.radius < 0.12, "{link}: radius {}", c.radius);
        }
    }
}
