//! What the arm must not touch: a sphere model of its links, static obstacles
//! (the table and the scene's objects) and the signed distances between them,
//! with their gradients in joint space, for the planner's collision
//! constraints (`planner::plan_with_collisions`) and for checking any
//! trajectory (the human's deformed one included).
//!
//! The link model is fitted from the URDF's own `<collision>` geometry: for
//! every link with collision geometry, the points that bound it (the mesh
//! vertices, a box's corners, a cylinder's or capsule's axis ends and a
//! sphere's centre with their radius) go into one bounding capsule (its
//! axis the points' principal direction, its radius the largest distance of a
//! point from that axis, its ends pulled in as far as the points allow). Each
//! capsule is then covered by spheres spaced at most `SPACING` times its
//! radius apart along its axis, each of radius sqrt(r^2 + (s/2)^2), which
//! contains the capsule. The model therefore contains the collision geometry
//! (PyBullet uses the convex hull of a mesh, and a capsule that holds the
//! vertices holds their hull), so its distances are never larger than the
//! real ones: a plan that keeps the model's spheres a margin away keeps the
//! real links at least that far. Links below the chain (the Panda's fingers)
//! ride on the chain link they hang from, with their own joints held where
//! the simulator holds them (0 clipped into their limits). Links that no
//! joint moves (the base) are left out: no plan changes their distances.
//!
//! Obstacles are axis-aligned: boxes (half-extents), upright cylinders
//! (radius, full height) and spheres, as `corrigible.sim.SceneObject`
//! describes them. The distance of a sphere of radius R centred at p is the
//! exact signed distance of p to the shape minus R (negative inside).

use crate::error::{check_finite, Error, Num, Result};
use crate::kinematics::{parse_urdf, Frames, JointKind, Robot};
use crate::limits::{MAX_OBJECTS, MAX_URDF_BYTES};
use crate::trajectory::Trajectory;
use nalgebra::{DMatrix, Isometry3, Matrix3, Point3, SymmetricEigen, Translation3, UnitQuaternion, Vector3};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Largest spacing of the spheres along a capsule, in units of its radius:
/// the spheres then exceed the capsule by at most sqrt(1 + 1/16) - 1 = 3 % of
/// its radius (about 2 mm on the Panda).
pub const SPACING: f64 = 0.5;
/// Largest mesh file read (bytes).
const MAX_MESH_BYTES: u64 = 64 << 20;
/// Largest size of an obstacle, margin or offset accepted (m): beyond it a
/// number is a typo, not a room.
const MAX_LENGTH: f64 = 100.0;

/// An obstacle's shape (axis-aligned, centred on its position).
#[derive(Debug, Clone, PartialEq)]
pub enum Shape {
    /// Half-extents along x, y, z.
    Box {
        half: [f64; 3],
    },
    /// Upright: radius and full height along z.
    Cylinder {
        radius: f64,
        height: f64,
    },
    Sphere {
        radius: f64,
    },
}

impl Shape {
    /// A shape from its name and sizes as `corrigible.sim.SceneObject` gives
    /// them: box (hx, hy, hz), cylinder (radius, height), sphere (radius,);
    /// further entries are ignored.
    pub fn from_name(shape: &str, size: &[f64]) -> Result<Shape> {
        let need = match shape {
            "box" => 3,
            "cylinder" => 2,
            "sphere" => 1,
            other => {
                return Err(Error::Value {
                    arg: "shape",
                    problem: format!("unknown shape '{other}' (known: box, cylinder, sphere)"),
                })
            }
        };
        if size.len() < need {
            return Err(Error::Shape {
                arg: "size",
                expected: format!("at least {need} values for a {shape}"),
                got: format!("{}", size.len()),
            });
        }
        let s = &size[..need];
        check_finite("size", s)?;
        if let Some(v) = s.iter().find(|v| !(**v > 0.0 && **v <= MAX_LENGTH)) {
            return Err(Error::Value {
                arg: "size",
                problem: format!(
                    "a {shape}'s sizes must be in (0, {MAX_LENGTH}] m, got {}",
                    Num(*v)
                ),
            });
        }
        Ok(match shape {
            "box" => Shape::Box {
                half: [s[0], s[1], s[2]],
            },
            "cylinder" => Shape::Cylinder {
                radius: s[0],
                height: s[1],
            },
            _ => Shape::Sphere { radius: s[0] },
        })
    }

    /// Signed distance of `p` (relative to the shape's centre) and its gradient.
    pub fn signed_distance(&self, p: &Vector3<f64>) -> (f64, Vector3<f64>) {
        let sign = |v: f64| if v < 0.0 { -1.0 } else { 1.0 };
        match *self {
            Shape::Sphere { radius } => {
                let n = p.norm();
                let g = if n > 0.0 { p / n } else { Vector3::z() };
                (n - radius, g)
            }
            Shape::Box { half } => {
                let q = Vector3::new(p.x.abs() - half[0], p.y.abs() - half[1], p.z.abs() - half[2]);
                let out = q.map(|v| v.max(0.0));
                let on = out.norm();
                if on > 0.0 {
                    let g = Vector3::new(
                        sign(p.x) * out.x / on,
                        sign(p.y) * out.y / on,
                        sign(p.z) * out.z / on,
                    );
                    (on, g)
                } else {
                    let k = q.imax();
                    let mut g = Vector3::zeros();
                    g[k] = sign(p[k]);
                    (q[k], g)
                }
            }
            Shape::Cylinder { radius, height } => {
                let r = p.x.hypot(p.y);
                let u = if r > 0.0 {
                    Vector3::new(p.x / r, p.y / r, 0.0)
                } else {
                    Vector3::x()
                };
                let (qr, qz) = (r - radius, p.z.abs() - height / 2.0);
                let (or, oz) = (qr.max(0.0), qz.max(0.0));
                let on = or.hypot(oz);
                let ez = Vector3::z() * sign(p.z);
                if on > 0.0 {
                    (on, u * (or / on) + ez * (oz / on))
                } else if qr > qz {
                    (qr, u)
                } else {
                    (qz, ez)
                }
            }
        }
    }
}

/// A named static obstacle.
#[derive(Debug, Clone, PartialEq)]
pub struct Obstacle {
    pub name: String,
    pub shape: Shape,
    pub center: [f64; 3],
}

impl Obstacle {
    pub fn new(name: &str, shape: Shape, center: [f64; 3]) -> Result<Obstacle> {
        check_finite("center", &center)?;
        if center.iter().any(|v| v.abs() > MAX_LENGTH) {
            return Err(Error::Value {
                arg: "center",
                problem: format!("obstacle '{name}' is more than {MAX_LENGTH} m from the base"),
            });
        }
        Ok(Obstacle {
            name: name.to_string(),
            shape,
            center,
        })
    }

    fn distance(&self, p: &Vector3<f64>) -> (f64, Vector3<f64>) {
        self.shape.signed_distance(&(p - Vector3::from(self.center)))
    }
}

/// A capsule bounding one URDF link's collision geometry, in the frame of
/// the chain link it rides on.
#[derive(Debug, Clone, PartialEq)]
pub struct LinkCapsule {
    /// Index into `Robot::link_names()` of the chain link that carries it.
    pub link: usize,
    /// The URDF link whose geometry it bounds (a finger, say, for the hand).
    pub source: String,
    pub a: Vector3<f64>,
    pub b: Vector3<f64>,
    pub radius: f64,
}

#[derive(Debug, Clone)]
struct BodySphere {
    link: usize,
    capsule: usize,
    center: Point3<f64>,
    radius: f64,
}

/// The arm's sphere model, the obstacles, and the margins to keep.
#[derive(Debug, Clone)]
pub struct CollisionScene {
    link_names: Vec<String>,
    /// Movable joints above each chain link (the joints that move it).
    joints_above: Vec<usize>,
    capsules: Vec<LinkCapsule>,
    spheres: Vec<BodySphere>,
    obstacles: Vec<Obstacle>,
    margin: f64,
    joint_margin: f64,
}

/// Where a trajectory comes closest to an obstacle (model distance).
#[derive(Debug, Clone, PartialEq)]
pub struct Clearance {
    /// Smallest signed distance (m) between a link sphere and an obstacle.
    pub distance: f64,
    /// Where along the trajectory: waypoint index, fractional between waypoints.
    pub at: f64,
    /// The URDF link (capsule source) and the obstacle.
    pub link: String,
    pub obstacle: String,
}

impl CollisionScene {
    /// Fit the link model from the URDF at `urdf` (the file `robot` was read
    /// from) and keep `margin` (m) from every obstacle and `joint_margin`
    /// (rad or m) inside every joint limit.
    pub fn from_urdf(
        robot: &Robot,
        urdf: &Path,
        obstacles: Vec<Obstacle>,
        margin: f64,
        joint_margin: f64,
    ) -> Result<CollisionScene> {
        let capsules = fit_capsules(robot, urdf)?;
        CollisionScene::new(robot, capsules, obstacles, margin, joint_margin)
    }

    /// A scene from given capsules (see `LinkCapsule`).
    pub fn new(
        robot: &Robot,
        capsules: Vec<LinkCapsule>,
        obstacles: Vec<Obstacle>,
        margin: f64,
        joint_margin: f64,
    ) -> Result<CollisionScene> {
        for (arg, v) in [("margin", margin), ("joint_margin", joint_margin)] {
            if !(v.is_finite() && (0.0..=MAX_LENGTH).contains(&v)) {
                return Err(Error::Value {
                    arg,
                    problem: format!("must be in [0, {MAX_LENGTH}], got {}", Num(v)),
                });
            }
        }
        if obstacles.len() > MAX_OBJECTS {
            return Err(Error::Value {
                arg: "obstacles",
                problem: format!("at most {MAX_OBJECTS}, got {}", obstacles.len()),
            });
        }
        let mut names = std::collections::HashSet::new();
        for o in &obstacles {
            if !names.insert(o.name.as_str()) {
                return Err(Error::Value {
                    arg: "obstacles",
                    problem: format!("two obstacles are named '{}'", o.name),
                });
            }
        }
        let joints_above = joints_above(robot);
        let mut spheres = Vec::new();
        for (k, c) in capsules.iter().enumerate() {
            if c.link >= robot.link_names().len() {
                return Err(Error::Value {
                    arg: "capsules",
                    problem: format!(
                        "capsule '{}' names link {} of {}",
                        c.source,
                        c.link,
                        robot.link_names().len()
                    ),
                });
            }
            let vals = [c.a.as_slice(), c.b.as_slice(), &[c.radius]].concat();
            check_finite("capsules", &vals)?;
            if c.radius <= 0.0 || vals.iter().any(|v| v.abs() > MAX_LENGTH) {
                return Err(Error::Value {
                    arg: "capsules",
                    problem: format!(
                        "capsule '{}' has radius {} or a point beyond {MAX_LENGTH} m",
                        c.source,
                        Num(c.radius)
                    ),
                });
            }
            if joints_above[c.link] == 0 {
                continue; // nothing moves it
            }
            let len = (c.b - c.a).norm();
            let n = if len > 1e-9 {
                (len / (SPACING * c.radius)).ceil().max(1.0) as usize
            } else {
                0
            };
            let s = if n > 0 { len / n as f64 } else { 0.0 };
            let radius = (c.radius * c.radius + s * s / 4.0).sqrt();
            for i in 0..=n {
                let f = if n > 0 { i as f64 / n as f64 } else { 0.0 };
                spheres.push(BodySphere {
                    link: c.link,
                    capsule: k,
                    center: Point3::from(c.a + (c.b - c.a) * f),
                    radius,
                });
            }
        }
        Ok(CollisionScene {
            link_names: robot.link_names().to_vec(),
            joints_above,
            capsules,
            spheres,
            obstacles,
            margin,
            joint_margin,
        })
    }

    pub fn margin(&self) -> f64 {
        self.margin
    }
    pub fn joint_margin(&self) -> f64 {
        self.joint_margin
    }
    pub fn obstacles(&self) -> &[Obstacle] {
        &self.obstacles
    }
    pub fn capsules(&self) -> &[LinkCapsule] {
        &self.capsules
    }
    pub fn n_spheres(&self) -> usize {
        self.spheres.len()
    }
    /// The capsule (index into `capsules()`) each sphere belongs to, in the
    /// sphere order of `distances_into`.
    pub fn sphere_capsules(&self) -> Vec<usize> {
        self.spheres.iter().map(|s| s.capsule).collect()
    }
    /// Sphere-obstacle pairs evaluated per configuration.
    pub fn n_pairs(&self) -> usize {
        self.spheres.len() * self.obstacles.len()
    }

    /// Fail unless `robot` is the chain this scene was made for.
    pub fn check_robot(&self, robot: &Robot) -> Result<()> {
        if robot.link_names() != self.link_names.as_slice() {
            return Err(Error::Value {
                arg: "collision",
                problem: format!(
                    "the collision scene was made for the chain {:?}, not {:?}",
                    self.link_names,
                    robot.link_names()
                ),
            });
        }
        Ok(())
    }

    /// The joint limits pulled in by `joint_margin` (at most a quarter of
    /// each range, so a narrow joint keeps half its range).
    pub fn joint_limits(&self, robot: &Robot) -> Vec<(f64, f64)> {
        robot
            .joint_limits()
            .iter()
            .map(|&(lo, hi)| {
                let m = self.joint_margin.min((hi - lo) / 4.0);
                (lo + m, hi - m)
            })
            .collect()
    }

    /// The signed distance of every sphere-obstacle pair (sphere-major) at
    /// the configuration whose kinematics are in `frames`, and with `grad`
    /// (n_pairs x dof, row-major) its gradient in joint space.
    pub fn distances_into(
        &self,
        robot: &Robot,
        frames: &Frames,
        d: &mut [f64],
        mut grad: Option<&mut [f64]>,
    ) {
        let dof = robot.dof();
        let no = self.obstacles.len();
        debug_assert_eq!(d.len(), self.n_pairs());
        for (s, sp) in self.spheres.iter().enumerate() {
            let p = (frames.link_poses()[sp.link] * sp.center).coords;
            for (k, o) in self.obstacles.iter().enumerate() {
                let r = s * no + k;
                let (dist, n) = o.distance(&p);
                d[r] = dist - sp.radius;
                if let Some(g) = grad.as_deref_mut() {
                    let row = &mut g[r * dof..(r + 1) * dof];
                    row.fill(0.0);
                    for (i, v) in row.iter_mut().enumerate().take(self.joints_above[sp.link]) {
                        let z = frames.joint_axes()[i];
                        *v = match robot.joint_kinds()[i] {
                            JointKind::Revolute => {
                                n.dot(&z.cross(&(p - frames.joint_frames()[i].translation.vector)))
                            }
                            JointKind::Prismatic => n.dot(&z),
                        };
                    }
                }
            }
        }
    }

    /// The joint-space gradient (dof values) of pair `r`'s distance (the
    /// sphere-major index of `distances_into`) at the kinematics in `frames`.
    pub fn pair_gradient(&self, robot: &Robot, frames: &Frames, r: usize, out: &mut [f64]) {
        let no = self.obstacles.len();
        let sp = &self.spheres[r / no];
        let p = (frames.link_poses()[sp.link] * sp.center).coords;
        let (_, n) = self.obstacles[r % no].distance(&p);
        out.fill(0.0);
        for (i, v) in out.iter_mut().enumerate().take(self.joints_above[sp.link]) {
            let z = frames.joint_axes()[i];
            *v = match robot.joint_kinds()[i] {
                JointKind::Revolute => n.dot(&z.cross(&(p - frames.joint_frames()[i].translation.vector))),
                JointKind::Prismatic => n.dot(&z),
            };
        }
    }

    /// The smallest model distance between each capsule's spheres and each
    /// obstacle at `q`: (capsules x obstacles). Capsules of links no joint
    /// moves are +inf.
    pub fn link_distances(&self, robot: &Robot, q: &[f64]) -> Result<DMatrix<f64>> {
        self.check_robot(robot)?;
        robot.check_q(q)?;
        let mut frames = robot.new_frames();
        robot.forward(q, &mut frames);
        let mut d = vec![0.0; self.n_pairs()];
        self.distances_into(robot, &frames, &mut d, None);
        let no = self.obstacles.len();
        let mut out = DMatrix::from_element(self.capsules.len(), no, f64::INFINITY);
        for (s, sp) in self.spheres.iter().enumerate() {
            for k in 0..no {
                out[(sp.capsule, k)] = out[(sp.capsule, k)].min(d[s * no + k]);
            }
        }
        Ok(out)
    }

    /// The closest approach of `xi` to any obstacle, at the waypoints and at
    /// `substeps - 1` evenly spaced points of the straight joint-space segment
    /// between each pair (substeps >= 1). None without obstacles or spheres.
    pub fn clearance(&self, robot: &Robot, xi: &Trajectory, substeps: usize) -> Result<Option<Clearance>> {
        self.check_robot(robot)?;
        if xi.dof() != robot.dof() {
            return Err(Error::Shape {
                arg: "xi",
                expected: format!("{} columns (one per joint)", robot.dof()),
                got: format!("{}", xi.dof()),
            });
        }
        if substeps == 0 || substeps > 1000 {
            return Err(Error::Value {
                arg: "substeps",
                problem: format!("must be in [1, 1000], got {substeps}"),
            });
        }
        if self.n_pairs() == 0 {
            return Ok(None);
        }
        let mut frames = robot.new_frames();
        let mut d = vec![0.0; self.n_pairs()];
        let mut q = vec![0.0; robot.dof()];
        let mut best: Option<(f64, f64, usize)> = None;
        let n = xi.n_waypoints();
        for t in 0..n {
            let steps = if t + 1 < n { substeps } else { 1 };
            for s in 0..steps {
                let f = s as f64 / substeps as f64;
                for (j, v) in q.iter_mut().enumerate() {
                    let a = xi.waypoint(t)[j];
                    *v = if s == 0 {
                        a
                    } else {
                        a + f * (xi.waypoint(t + 1)[j] - a)
                    };
                }
                robot.forward(&q, &mut frames);
                self.distances_into(robot, &frames, &mut d, None);
                for (r, &v) in d.iter().enumerate() {
                    if best.is_none_or(|b| v < b.0) {
                        best = Some((v, t as f64 + f, r));
                    }
                }
            }
        }
        Ok(best.map(|(distance, at, r)| {
            let no = self.obstacles.len();
            Clearance {
                distance,
                at,
                link: self.capsules[self.spheres[r / no].capsule].source.clone(),
                obstacle: self.obstacles[r % no].name.clone(),
            }
        }))
    }
}

/// Movable joints above each link of the chain.
fn joints_above(robot: &Robot) -> Vec<usize> {
    // A link's pose depends on joint i iff moving joint i moves it; the chain
    // order gives this directly: joint frames sit between links.
    let mut frames = robot.new_frames();
    let dof = robot.dof();
    let mut q = vec![0.0; dof];
    for (v, &(lo, hi)) in q.iter_mut().zip(robot.joint_limits()) {
        *v = if lo.is_finite() && hi.is_finite() {
            (lo + hi) / 2.0
        } else {
            0.0
        };
    }
    robot.forward(&q, &mut frames);
    let base: Vec<Isometry3<f64>> = frames.link_poses().to_vec();
    let mut above = vec![0; base.len()];
    for j in 0..dof {
        let mut moved = q.clone();
        moved[j] += 0.5;
        robot.forward(&moved, &mut frames);
        for (l, (a, b)) in base.iter().zip(frames.link_poses()).enumerate() {
            let dt = (a.translation.vector - b.translation.vector).norm();
            let dr = a.rotation.angle_to(&b.rotation);
            if dt > 1e-12 || dr > 1e-12 {
                above[l] = above[l].max(j + 1);
            }
        }
    }
    above
}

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
        let Some(chain_link) = on else { continue };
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
    use crate::test_support::{lcg, panda, pybullet_data, PANDA_HOME};

    fn panda_scene(obstacles: Vec<Obstacle>) -> CollisionScene {
        let robot = panda();
        CollisionScene::from_urdf(
            &robot,
            &pybullet_data().join("franka_panda/panda.urdf"),
            obstacles,
            0.02,
            0.05,
        )
        .unwrap()
    }

    #[test]
    fn shapes_have_their_exact_distances_and_gradients() {
        let shapes = [
            Shape::Box {
                half: [0.2, 0.1, 0.05],
            },
            Shape::Cylinder {
                radius: 0.1,
                height: 0.3,
            },
            Shape::Sphere { radius: 0.07 },
        ];
        // Known values.
        let b = &shapes[0];
        assert!((b.signed_distance(&Vector3::new(0.0, 0.0, 0.15)).0 - 0.1).abs() < 1e-15);
        assert!((b.signed_distance(&Vector3::new(0.3, 0.2, 0.05)).0 - 0.02f64.sqrt()).abs() < 1e-15);
        assert!((b.signed_distance(&Vector3::new(0.1, 0.0, 0.0)).0 + 0.05).abs() < 1e-15);
        let c = &shapes[1];
        assert!((c.signed_distance(&Vector3::new(0.3, 0.0, 0.0)).0 - 0.2).abs() < 1e-15);
        assert!((c.signed_distance(&Vector3::new(0.0, 0.0, 0.25)).0 - 0.1).abs() < 1e-15);
        assert!((c.signed_distance(&Vector3::new(0.0, 0.0, 0.0)).0 + 0.1).abs() < 1e-15);
        // Gradients against central differences, away from the kinks.
        let mut seed = 3;
        for s in &shapes {
            for _ in 0..200 {
                let p = Vector3::from_fn(|_, _| lcg(&mut seed) - 0.5);
                let (_, g) = s.signed_distance(&p);
                for k in 0..3 {
                    let h = 1e-7;
                    let mut a = p;
                    a[k] += h;
                    let mut b = p;
                    b[k] -= h;
                    let fd = (s.signed_distance(&a).0 - s.signed_distance(&b).0) / (2.0 * h);
                    assert!((fd - g[k]).abs() < 1e-5, "{s:?} at {p:?}: {fd} vs {}", g[k]);
                }
            }
        }
    }

    #[test]
    fn bad_shapes_are_errors() {
        assert!(matches!(
            Shape::from_name("cone", &[1.0]),
            Err(Error::Value { arg: "shape", .. })
        ));
        assert!(matches!(
            Shape::from_name("box", &[1.0, 1.0]),
            Err(Error::Shape { .. })
        ));
        assert!(matches!(
            Shape::from_name("sphere", &[f64::NAN]),
            Err(Error::NonFinite { .. })
        ));
        assert!(matches!(
            Shape::from_name("cylinder", &[0.1, -1.0]),
            Err(Error::Value { .. })
        ));
        assert!(Obstacle::new("o", Shape::Sphere { radius: 1.0 }, [f64::INFINITY, 0.0, 0.0]).is_err());
        let robot = panda();
        let o = || Obstacle::new("o", Shape::Sphere { radius: 0.1 }, [0.5, 0.0, 0.0]).unwrap();
        assert!(CollisionScene::new(&robot, vec![], vec![o(), o()], 0.02, 0.0).is_err());
        assert!(CollisionScene::new(&robot, vec![], vec![o()], f64::NAN, 0.0).is_err());
        assert!(CollisionScene::new(&robot, vec![], vec![o()], 0.02, -1.0).is_err());
    }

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

    #[test]
    fn joint_gradients_match_finite_differences() {
        let table = Obstacle::new(
            "table",
            Shape::Box {
                half: [0.45, 0.8, 0.025],
            },
            [0.65, 0.0, -0.025],
        )
        .unwrap();
        let vase = Obstacle::new(
            "vase",
            Shape::Cylinder {
                radius: 0.04,
                height: 0.15,
            },
            [0.5, 0.2, 0.1],
        )
        .unwrap();
        let s = panda_scene(vec![table, vase]);
        let robot = panda();
        let dof = robot.dof();
        let mut frames = robot.new_frames();
        let n = s.n_pairs();
        let (mut d, mut g) = (vec![0.0; n], vec![0.0; n * dof]);
        let (mut dp, mut dm) = (vec![0.0; n], vec![0.0; n]);
        let mut seed = 11;
        for _ in 0..20 {
            let q: Vec<f64> = PANDA_HOME
                .iter()
                .map(|v| v + 0.6 * (lcg(&mut seed) - 0.5))
                .collect();
            robot.forward(&q, &mut frames);
            s.distances_into(&robot, &frames, &mut d, Some(&mut g));
            for j in 0..dof {
                let h = 1e-6;
                let mut a = q.clone();
                a[j] += h;
                robot.forward(&a, &mut frames);
                s.distances_into(&robot, &frames, &mut dp, None);
                a[j] -= 2.0 * h;
                robot.forward(&a, &mut frames);
                s.distances_into(&robot, &frames, &mut dm, None);
                for r in 0..n {
                    let fd = (dp[r] - dm[r]) / (2.0 * h);
                    assert!(
                        (fd - g[r * dof + j]).abs() < 1e-5,
                        "pair {r} joint {j}: {fd} vs {}",
                        g[r * dof + j]
                    );
                }
            }
        }
    }
}
