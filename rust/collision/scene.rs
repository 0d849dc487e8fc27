//! The collision scene at work: the link spheres from the fitted capsules,
//! sphere-obstacle distances and their joint-space gradients, and the
//! clearance of a trajectory.

use super::*;
use crate::error::{check_finite, Error, Num, Result};
use crate::kinematics::{Frames, JointKind, Robot};
use crate::limits::MAX_OBJECTS;
use crate::trajectory::Trajectory;
use nalgebra::{DMatrix, Isometry3, Point3};
use std::path::Path;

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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::collision::tests::*;
    use crate::test_support::{lcg, panda, PANDA_HOME};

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
