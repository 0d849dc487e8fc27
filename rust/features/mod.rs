//! Features: maps from one waypoint's state (end-effector pose, object
//! positions; joint configuration for efficiency) to [0, 1], with the gradient
//! with respect to the joint configuration by the chain rule through the
//! geometric Jacobian.
//!
//! Phi(xi) sums a feature over the waypoints of a trajectory; `efficiency` is
//! the one trajectory-level feature and sums over consecutive pairs instead.
//!
//! Every per-waypoint feature is a function of the end effector's task-space
//! state, so a feature learned for one layout of the room can be realigned to
//! another (the paper's eq. 14) by `Shifted`: the same feature evaluated with
//! the end effector displaced by Delta.
//!
//! Stage 2 of the pipeline: this file holds the kinds, the `FeatureSet` and
//! its workspace; `eval` computes Phi and its gradients, `hessian` the
//! analytic Hessians, `spec` the kinds' descriptions as plain data (saved
//! learners, scenario files, the docs).
//!
//! A new kind: its variant, constructor and checks here, its value and
//! gradient in `eval`, its Hessian in `hessian`, and its entry in
//! `spec::KINDS` with the two arms of `to_value` and `from_value`. Scenarios,
//! saved learners, `Feature.to_dict`/`from_dict` and the scenario reference
//! follow from `spec`; a Python constructor (`corrigible.features`) is a
//! convenience, not a requirement.

mod eval;
mod hessian;
pub mod spec;

use crate::error::{check_finite, Error, Num, Result};
use crate::kinematics::{Frames, Robot};
use crate::mlp::{Mlp, MlpWorkspace};
use crate::trajectory::Trajectory;
use nalgebra::{Matrix3, Matrix6xX, Vector3};

/// What a feature measures. Values are in [0, 1]; larger means "more of it"
/// (closer, higher, more tilted), so a positive weight makes it a cost.
#[derive(Debug, Clone)]
pub enum FeatureKind {
    /// exp(-d^2 / (2 sigma^2)), d the distance from the end effector to the
    /// object's centre (in the xy-plane only when `planar`).
    Proximity {
        object: String,
        sigma: f64,
        planar: bool,
    },
    /// A smooth normalised table distance: the logistic function of
    /// 4 (h / range - 1/2), h = z_ee - table_z, so 0.12 at the table, 1/2 at
    /// half the range, 0.88 at the range. Smooth (unlike a clamp), so a push
    /// down toward the table has an optimum rather than a kink.
    Height { table_z: f64, range: f64 },
    /// (1 - a . z) / 2 where a is `axis` (given in the end-effector frame)
    /// seen in the world: 0 when the cup axis points up, 1 upside down.
    Upright { axis: Vector3<f64> },
    /// 1 - exp(-||q_{t+1} - q_t||^2 / scale) per pair of consecutive waypoints.
    Efficiency { scale: f64 },
    /// exp(-d^2 / (2 sigma^2)), d the distance from the end effector to the
    /// segment between two objects: a feature tied to several objects.
    Between { objects: [String; 2], sigma: f64 },
    /// A small network on the task state [p_ee, R_ee (row-major), objects].
    Learned(Mlp),
    /// `inner` evaluated with the end effector displaced by `delta`:
    /// phi~(x) = phi(x + Delta), the realignment of eq. (14) for an object that
    /// moved by -Delta (Delta = o_train - o_now).
    Shifted {
        inner: Box<Feature>,
        delta: Vector3<f64>,
    },
}

#[derive(Debug, Clone)]
pub struct Feature {
    pub name: String,
    pub kind: FeatureKind,
}

impl Feature {
    pub fn proximity(name: &str, object: &str, sigma: f64, planar: bool) -> Self {
        Self::named(
            name,
            FeatureKind::Proximity {
                object: object.into(),
                sigma,
                planar,
            },
        )
    }
    pub fn height(name: &str, table_z: f64, range: f64) -> Self {
        Self::named(name, FeatureKind::Height { table_z, range })
    }
    pub fn upright(name: &str, axis: [f64; 3]) -> Self {
        Self::named(
            name,
            FeatureKind::Upright {
                axis: Vector3::from(axis),
            },
        )
    }
    pub fn efficiency(name: &str, scale: f64) -> Self {
        Self::named(name, FeatureKind::Efficiency { scale })
    }
    pub fn learned(name: &str, mlp: Mlp) -> Self {
        Self::named(name, FeatureKind::Learned(mlp))
    }
    pub fn between(name: &str, a: &str, b: &str, sigma: f64) -> Self {
        Self::named(
            name,
            FeatureKind::Between {
                objects: [a.into(), b.into()],
                sigma,
            },
        )
    }
    /// `inner` realigned by `delta` (see `FeatureKind::Shifted`); shifting a
    /// shifted feature adds the displacements.
    pub fn shifted(name: &str, inner: Feature, delta: [f64; 3]) -> Self {
        let delta = Vector3::from(delta);
        match inner.kind {
            FeatureKind::Shifted { inner, delta: d0 } => Self::named(
                name,
                FeatureKind::Shifted {
                    inner,
                    delta: d0 + delta,
                },
            ),
            kind => Self::named(
                name,
                FeatureKind::Shifted {
                    inner: Box::new(Feature {
                        name: inner.name,
                        kind,
                    }),
                    delta,
                },
            ),
        }
    }
    fn named(name: &str, kind: FeatureKind) -> Self {
        Self {
            name: name.into(),
            kind,
        }
    }

    /// True for features of a pair of consecutive waypoints (efficiency).
    pub fn is_segment(&self) -> bool {
        matches!(self.kind, FeatureKind::Efficiency { .. })
    }

    /// Fail unless every value is in range (this feature and any it wraps).
    fn validate(&self) -> Result<()> {
        self.check().map_err(|e| match e {
            Error::Value { arg, problem } => Error::Value {
                arg,
                problem: format!("feature '{}': {problem}", self.name),
            },
            other => other,
        })?;
        match &self.kind {
            FeatureKind::Shifted { inner, .. } => inner.validate(),
            _ => Ok(()),
        }
    }

    /// This feature's own values in range, errors naming the field (not the
    /// feature: `validate` and `spec` each say where it is).
    fn check(&self) -> Result<()> {
        // Lengths and scales outside [1e-6, 1e6] would under- or overflow
        // their squares; nothing physical lives there.
        let positive = |arg: &'static str, v: f64| {
            if (1e-6..=1e6).contains(&v) {
                Ok(())
            } else {
                Err(Error::Value {
                    arg,
                    problem: format!("must be between 1e-6 and 1e6, got {}", Num(v)),
                })
            }
        };
        match &self.kind {
            FeatureKind::Proximity { sigma, .. } => positive("sigma", *sigma),
            FeatureKind::Height { table_z, range } => {
                check_position("table_z", &[*table_z])?;
                positive("range", *range)
            }
            FeatureKind::Upright { axis } => positive("axis", axis.norm()),
            FeatureKind::Efficiency { scale } => positive("scale", *scale),
            FeatureKind::Between { objects, sigma } => {
                if objects[0] == objects[1] {
                    return Err(Error::Value {
                        arg: "objects",
                        problem: "needs two different objects".into(),
                    });
                }
                positive("sigma", *sigma)
            }
            FeatureKind::Learned(_) => Ok(()),
            FeatureKind::Shifted { inner, delta } => {
                check_position("delta", delta.as_slice())?;
                if inner.is_segment() {
                    return Err(Error::Value {
                        arg: "inner",
                        problem: format!("a trajectory-level feature ({}) cannot be shifted", inner.name),
                    });
                }
                Ok(())
            }
        }
    }

    /// The object names this feature refers to, in order (learned features
    /// read every object and list none).
    pub fn object_names(&self) -> Vec<&str> {
        match &self.kind {
            FeatureKind::Proximity { object, .. } => vec![object.as_str()],
            FeatureKind::Between { objects, .. } => vec![objects[0].as_str(), objects[1].as_str()],
            FeatureKind::Shifted { inner, .. } => inner.object_names(),
            _ => Vec::new(),
        }
    }

    /// The network inside a learned (or shifted learned) feature.
    fn mlp(&self) -> Option<&Mlp> {
        match &self.kind {
            FeatureKind::Learned(m) => Some(m),
            FeatureKind::Shifted { inner, .. } => inner.mlp(),
            _ => None,
        }
    }
}

/// Positions are metres in the robot's frame: finite and within 1 km.
fn check_position(arg: &'static str, p: &[f64]) -> Result<()> {
    check_finite(arg, p)?;
    if let Some(v) = p.iter().find(|v| v.abs() > 1e3) {
        return Err(Error::Value {
            arg,
            problem: format!("position {v:e} m is beyond 1 km from the robot"),
        });
    }
    Ok(())
}

/// Length of the task state a learned feature reads: EE position, EE
/// rotation (row-major), then each object's position.
pub fn raw_state_dim(n_objects: usize) -> usize {
    3 + 9 + 3 * n_objects
}

/// A robot, its features and the objects they refer to: evaluates Phi and its
/// Jacobian. Object names are resolved once, here.
#[derive(Debug, Clone)]
pub struct FeatureSet {
    robot: Robot,
    features: Vec<Feature>,
    object_names: Vec<String>,
    objects: Vec<Vector3<f64>>,
    /// For each feature, the indices of the objects it refers to.
    object_of: Vec<Vec<usize>>,
}

/// Preallocated buffers for evaluation; one per thread.
pub struct Workspace {
    frames: Frames,
    jac: Matrix6xX<f64>,
    state: Vec<f64>,
    state_grad: Vec<f64>,
    mlp: Vec<Option<MlpWorkspace>>,
    /// One waypoint's |S| x dof gradient rows and a segment's second half,
    /// kept so `phi_subset_into` allocates nothing per call.
    grad: Vec<f64>,
    grad_b: Vec<f64>,
}

/// The end effector's position, rotation and 6 x dof Jacobian at one
/// configuration: all that a per-waypoint feature's Hessian needs.
#[derive(Clone, Debug)]
pub struct EePose {
    pub position: Vector3<f64>,
    pub rotation: Matrix3<f64>,
    pub jacobian: Matrix6xX<f64>,
}

impl Workspace {
    /// The end-effector pose of the last waypoint `FeatureSet::add_waypoint`
    /// evaluated, kept so its Hessian can be added later without a second
    /// kinematics pass.
    pub fn ee_pose(&self) -> EePose {
        let ee = self.frames.ee();
        EePose {
            position: ee.translation.vector,
            rotation: *ee.rotation.to_rotation_matrix().matrix(),
            jacobian: self.jac.clone(),
        }
    }

    /// [`Workspace::ee_pose`] into `out`, reusing its Jacobian's storage.
    pub fn ee_pose_into(&self, out: &mut EePose) {
        let ee = self.frames.ee();
        out.position = ee.translation.vector;
        out.rotation = *ee.rotation.to_rotation_matrix().matrix();
        out.jacobian.copy_from(&self.jac);
    }

    /// The forward kinematics of the last waypoint `FeatureSet::add_waypoint`
    /// evaluated (it evaluates none when every feature is a segment one).
    pub(crate) fn frames_mut(&mut self) -> &mut Frames {
        &mut self.frames
    }
}

impl FeatureSet {
    pub fn new(robot: Robot, features: Vec<Feature>, objects: Vec<(String, [f64; 3])>) -> Result<Self> {
        crate::limits::at_most("features (count)", features.len(), crate::limits::MAX_FEATURES)?;
        crate::limits::at_most("objects (count)", objects.len(), crate::limits::MAX_OBJECTS)?;
        let mut object_names = Vec::with_capacity(objects.len());
        let mut positions = Vec::with_capacity(objects.len());
        for (name, p) in objects {
            check_position("objects", &p)?;
            if object_names.contains(&name) {
                return Err(Error::Value {
                    arg: "objects",
                    problem: format!("object '{name}' is given twice"),
                });
            }
            object_names.push(name);
            positions.push(Vector3::from(p));
        }
        let mut seen: Vec<&str> = Vec::new();
        let mut object_of = Vec::with_capacity(features.len());
        for f in &features {
            f.validate()?;
            if seen.contains(&f.name.as_str()) {
                return Err(Error::Value {
                    arg: "features",
                    problem: format!("feature name '{}' is used twice", f.name),
                });
            }
            seen.push(&f.name);
            let mut indices = Vec::new();
            for object in f.object_names() {
                indices.push(object_names.iter().position(|n| n == object).ok_or_else(|| {
                    Error::UnknownName {
                        kind: "object",
                        name: object.into(),
                        hint: format!(" (feature '{}'; objects: {:?})", f.name, object_names),
                    }
                })?);
            }
            object_of.push(indices);
            if let Some(mlp) = f.mlp() {
                let want = raw_state_dim(object_names.len());
                if mlp.input_dim() != want {
                    return Err(Error::Shape {
                        arg: "features",
                        expected: format!("learned feature '{}' to take the {want}-value task state", f.name),
                        got: format!("{} inputs", mlp.input_dim()),
                    });
                }
            }
        }
        Ok(Self {
            robot,
            features,
            object_names,
            objects: positions,
            object_of,
        })
    }

    pub fn robot(&self) -> &Robot {
        &self.robot
    }
    pub fn len(&self) -> usize {
        self.features.len()
    }
    pub fn is_empty(&self) -> bool {
        self.features.is_empty()
    }
    pub fn features(&self) -> &[Feature] {
        &self.features
    }
    pub fn names(&self) -> Vec<String> {
        self.features.iter().map(|f| f.name.clone()).collect()
    }
    pub fn object_names(&self) -> &[String] {
        &self.object_names
    }
    pub fn objects(&self) -> &[Vector3<f64>] {
        &self.objects
    }

    pub fn index_of(&self, name: &str) -> Result<usize> {
        self.features
            .iter()
            .position(|f| f.name == name)
            .ok_or_else(|| Error::UnknownName {
                kind: "feature",
                name: name.into(),
                hint: format!(" (features: {:?})", self.names()),
            })
    }

    /// Move an object (the features that refer to it follow).
    pub fn set_object(&mut self, name: &str, position: [f64; 3]) -> Result<()> {
        check_position("position", &position)?;
        let i = self
            .object_names
            .iter()
            .position(|n| n == name)
            .ok_or_else(|| Error::UnknownName {
                kind: "object",
                name: name.into(),
                hint: format!(" (objects: {:?})", self.object_names),
            })?;
        self.objects[i] = Vector3::from(position);
        Ok(())
    }

    pub fn new_workspace(&self) -> Workspace {
        let dof = self.robot.dof();
        let n_state = raw_state_dim(self.objects.len());
        Workspace {
            frames: self.robot.new_frames(),
            jac: Matrix6xX::zeros(dof),
            state: vec![0.0; n_state],
            state_grad: vec![0.0; n_state],
            mlp: self
                .features
                .iter()
                .map(|f| f.mlp().map(Mlp::new_workspace))
                .collect(),
            // Sized by the first call that asks for a Jacobian.
            grad: Vec::new(),
            grad_b: Vec::new(),
        }
    }

    /// Fail unless `xi` has one column per joint of the robot.
    pub fn check_trajectory(&self, xi: &Trajectory) -> Result<()> {
        if xi.dof() != self.robot.dof() {
            return Err(Error::Shape {
                arg: "xi",
                expected: format!("{} columns (one per joint)", self.robot.dof()),
                got: format!("{}", xi.dof()),
            });
        }
        Ok(())
    }
}

// Geometry shared by the values, gradients and Hessians.

fn linear(jac: &Matrix6xX<f64>, j: usize) -> Vector3<f64> {
    Vector3::new(jac[(0, j)], jac[(1, j)], jac[(2, j)])
}

fn angular(jac: &Matrix6xX<f64>, j: usize) -> Vector3<f64> {
    Vector3::new(jac[(3, j)], jac[(4, j)], jac[(5, j)])
}

/// p - c for the closest point c of the segment [a, b], and the projector P
/// with Hess_p |p - c|^2 = 2 P (I - u u^T) inside the segment, I at its ends.
fn to_segment(p: &Vector3<f64>, a: &Vector3<f64>, b: &Vector3<f64>) -> (Vector3<f64>, Matrix3<f64>) {
    let ab = b - a;
    let len2 = ab.norm_squared();
    let t = if len2 > 0.0 { (p - a).dot(&ab) / len2 } else { 0.0 };
    if t <= 0.0 {
        (p - a, Matrix3::identity())
    } else if t >= 1.0 {
        (p - b, Matrix3::identity())
    } else {
        let u = ab / len2.sqrt();
        (p - (a + ab * t), Matrix3::identity() - u * u.transpose())
    }
}

/// Gradient in p of exp(-|d|^2 / 2 s^2) where d = p - c(p) has Jacobian P.
fn gaussian_gradient(d: &Vector3<f64>, sigma: f64) -> Vector3<f64> {
    let s2 = sigma * sigma;
    d * (-(-d.norm_squared() / (2.0 * s2)).exp() / s2)
}

/// Its Hessian in p: phi (d d^T / s^4 - P / s^2).
fn gaussian_hessian(d: &Vector3<f64>, projector: &Matrix3<f64>, sigma: f64) -> Matrix3<f64> {
    let s2 = sigma * sigma;
    let value = (-d.norm_squared() / (2.0 * s2)).exp();
    (d * d.transpose()) * (value / (s2 * s2)) - projector * (value / s2)
}

/// row = Jv^T dp: a Cartesian gradient pulled back to the joints.
fn linear_chain(jac: &Matrix6xX<f64>, dp: &Vector3<f64>, row: &mut [f64]) {
    for (j, r) in row.iter_mut().enumerate() {
        *r = jac[(0, j)] * dp.x + jac[(1, j)] * dp.y + jac[(2, j)] * dp.z;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::{lcg, panda, PANDA_HOME};

    pub(super) fn random_q(robot: &Robot, seed: &mut u64) -> Vec<f64> {
        robot
            .joint_limits()
            .iter()
            .map(|(lo, hi)| lo + (hi - lo) * (0.1 + 0.8 * lcg(seed)))
            .collect()
    }

    /// Every kind: indices 0-5 as listed, then a multi-object feature and
    /// shifted (realigned) copies of an analytic and a learned feature.
    pub(crate) fn all_kinds(robot: &Robot) -> FeatureSet {
        let mlp = Mlp::random(&[raw_state_dim(2), 16, 8, 1], 7);
        let shift = [0.05, -0.1, 0.02];
        FeatureSet::new(
            robot.clone(),
            vec![
                Feature::proximity("laptop", "laptop", 0.15, false),
                Feature::proximity("vase_xy", "vase", 0.3, true),
                Feature::height("table", -0.2, 1.5),
                Feature::upright("cup", [1.0, 0.0, 0.0]),
                Feature::efficiency("efficiency", 0.5),
                Feature::learned("learned", mlp.clone()),
                Feature::between("between", "laptop", "vase", 0.2),
                Feature::shifted(
                    "laptop_moved",
                    Feature::proximity("p", "laptop", 0.15, false),
                    shift,
                ),
                Feature::shifted("learned_moved", Feature::learned("l", mlp), shift),
            ],
            vec![
                ("laptop".into(), [0.45, 0.1, 0.2]),
                ("vase".into(), [0.3, -0.3, 0.1]),
            ],
        )
        .unwrap()
    }

    #[test]
    fn shifted_and_between_match_their_closed_forms() {
        let robot = panda();
        let fs = all_kinds(&robot);
        let mut ws = fs.new_workspace();
        let p = robot.ee_pose(&PANDA_HOME).unwrap().translation.vector;
        let mut phi = [0.0; 3];
        fs.add_waypoint(&PANDA_HOME, &[6, 7, 0], &mut ws, &mut phi, None);
        // Shifted: the proximity evaluated with the end effector moved by the shift.
        let laptop = Vector3::new(0.45, 0.1, 0.2);
        let shifted = p + Vector3::new(0.05, -0.1, 0.02);
        assert!((phi[1] - (-(shifted - laptop).norm_squared() / (2.0 * 0.15 * 0.15)).exp()).abs() < 1e-14);
        // Between: distance to the segment laptop-vase.
        let vase = Vector3::new(0.3, -0.3, 0.1);
        let ab = vase - laptop;
        let t = ((p - laptop).dot(&ab) / ab.norm_squared()).clamp(0.0, 1.0);
        let d2 = (p - (laptop + ab * t)).norm_squared();
        assert!((phi[0] - (-d2 / (2.0 * 0.04)).exp()).abs() < 1e-14);
        // Wrapping a wrapper adds the shifts; a segment feature cannot be shifted.
        let twice = Feature::shifted(
            "x",
            Feature::shifted("y", Feature::height("h", 0.0, 1.0), [0.1, 0.0, 0.0]),
            [0.0, 0.2, 0.0],
        );
        match twice.kind {
            FeatureKind::Shifted { delta, .. } => assert_eq!(delta, Vector3::new(0.1, 0.2, 0.0)),
            other => panic!("{other:?}"),
        }
        let bad = FeatureSet::new(
            robot,
            vec![Feature::shifted(
                "e",
                Feature::efficiency("e", 1.0),
                [0.1, 0.0, 0.0],
            )],
            vec![],
        );
        assert!(matches!(bad, Err(Error::Value { .. })));
    }

    #[test]
    fn proximity_matches_its_closed_form() {
        let robot = panda();
        let fs = all_kinds(&robot);
        let mut ws = fs.new_workspace();
        let mut phi = [0.0];
        fs.add_waypoint(&PANDA_HOME, &[0], &mut ws, &mut phi, None);
        let p = robot.ee_pose(&PANDA_HOME).unwrap().translation.vector;
        let d2 = (p - Vector3::new(0.45, 0.1, 0.2)).norm_squared();
        assert!((phi[0] - (-d2 / (2.0 * 0.15 * 0.15)).exp()).abs() < 1e-14);
        let mut phi = [0.0];
        fs.add_waypoint(&PANDA_HOME, &[1], &mut ws, &mut phi, None);
        let dxy = (p.x - 0.3).powi(2) + (p.y + 0.3).powi(2);
        assert!((phi[0] - (-dxy / (2.0 * 0.09)).exp()).abs() < 1e-14);
    }

    #[test]
    fn waypoint_values_sum_to_phi() {
        let robot = panda();
        let fs = all_kinds(&robot);
        let mut b = PANDA_HOME;
        b[0] += 0.8;
        let xi = Trajectory::straight_line(&PANDA_HOME, &b, 9).unwrap();
        let per = fs.waypoint_values(&xi).unwrap();
        let phi = fs.phi(&xi).unwrap();
        for (k, total) in phi.iter().enumerate() {
            let s: f64 = (0..9).map(|t| per[t * fs.len() + k]).sum();
            assert!((s - total).abs() < 1e-12);
        }
    }

    #[test]
    fn efficiency_is_the_sum_over_segments() {
        let robot = panda();
        let fs = FeatureSet::new(robot.clone(), vec![Feature::efficiency("e", 2.0)], vec![]).unwrap();
        let mut b = PANDA_HOME;
        b[0] += 0.3;
        let xi = Trajectory::straight_line(&PANDA_HOME, &b, 4).unwrap();
        let step2 = 0.1f64 * 0.1;
        let want = 3.0 * (1.0 - (-step2 / 2.0).exp());
        assert!((fs.phi(&xi).unwrap()[0] - want).abs() < 1e-14);
    }

    #[test]
    fn construction_errors_name_the_problem() {
        let robot = panda();
        let unknown = FeatureSet::new(
            robot.clone(),
            vec![Feature::proximity("a", "laptop", 0.1, false)],
            vec![],
        );
        assert!(matches!(unknown, Err(Error::UnknownName { kind: "object", .. })));
        let twice = FeatureSet::new(
            robot.clone(),
            vec![Feature::height("a", 0.0, 1.0), Feature::height("a", 0.0, 1.0)],
            vec![],
        );
        assert!(matches!(twice, Err(Error::Value { arg: "features", .. })));
        let bad_sigma = FeatureSet::new(
            robot.clone(),
            vec![Feature::proximity("a", "o", -1.0, false)],
            vec![("o".into(), [0.0; 3])],
        );
        assert!(matches!(bad_sigma, Err(Error::Value { arg: "sigma", .. })));
        let wrong_dim = FeatureSet::new(
            robot.clone(),
            vec![Feature::learned("l", Mlp::random(&[5, 4, 1], 0))],
            vec![],
        );
        assert!(matches!(wrong_dim, Err(Error::Shape { .. })));
        let fs = FeatureSet::new(robot, vec![Feature::height("h", 0.0, 1.0)], vec![]).unwrap();
        assert!(matches!(fs.index_of("nope"), Err(Error::UnknownName { .. })));
        let xi = Trajectory::new(3, 2, vec![0.0; 6]).unwrap();
        assert!(matches!(fs.phi(&xi), Err(Error::Shape { .. })));
    }
}
