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
//!
//! This file holds the shapes, obstacles and the scene's types; `scene`
//! builds the sphere model and computes distances, gradients and clearance,
//! `fit` fits the capsules from the URDF's collision geometry.

mod fit;
mod scene;

pub use fit::fit_capsules;

use crate::error::{check_finite, Error, Num, Result};
use nalgebra::{Point3, Vector3};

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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::{lcg, panda, pybullet_data};

    pub(super) fn panda_scene(obstacles: Vec<Obstacle>) -> CollisionScene {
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
}
