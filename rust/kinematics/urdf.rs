//! The chain from a URDF: parsing (with size and depth checks), validation
//! of joints, origins, axes and limits, and extraction of the root-to-tip chain.

use std::collections::HashMap;
use std::path::Path;

use nalgebra::{Isometry3, Translation3, Unit, UnitQuaternion, Vector3};

use super::*;
use crate::error::{Error, Num, Result};
use crate::limits::{MAX_JOINTS, MAX_URDF_BYTES, MAX_URDF_DEPTH};
use crate::trajectory::MAX_JOINT_VALUE;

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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::*;
    use nalgebra::Vector6;
    use rand::rngs::StdRng;
    use rand::{Rng, SeedableRng};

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
}
