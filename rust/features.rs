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

use crate::error::{check_finite, Error, Num, Result};
use crate::kinematics::{Frames, JointKind, Robot};
use crate::mlp::{Mlp, MlpWorkspace};
use crate::trajectory::Trajectory;
use nalgebra::{DMatrix, Matrix3, Matrix6xX, Vector3};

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

    fn validate(&self) -> Result<()> {
        // Lengths and scales outside [1e-6, 1e6] would under- or overflow
        // their squares; nothing physical lives there.
        let positive = |arg: &'static str, v: f64| {
            if (1e-6..=1e6).contains(&v) {
                Ok(())
            } else {
                Err(Error::Value {
                    arg,
                    problem: format!(
                        "feature '{}': must be between 1e-6 and 1e6, got {}",
                        self.name,
                        Num(v)
                    ),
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
                        problem: format!("feature '{}': needs two different objects", self.name),
                    });
                }
                positive("sigma", *sigma)
            }
            FeatureKind::Learned(_) => Ok(()),
            FeatureKind::Shifted { inner, delta } => {
                check_position("delta", delta.as_slice())?;
                if inner.is_segment() {
                    return Err(Error::Value {
                        arg: "features",
                        problem: format!(
                            "feature '{}': a trajectory-level feature ({}) cannot be shifted",
                            self.name, inner.name
                        ),
                    });
                }
                inner.validate()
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

impl Workspace {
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

    /// Add the per-waypoint features of `subset` at configuration `q` to
    /// `phi[k]`; when `grad` is given (|subset| x dof, row-major), overwrite its
    /// row k with d phi_k / d q. Segment features are skipped here.
    pub fn add_waypoint(
        &self,
        q: &[f64],
        subset: &[usize],
        ws: &mut Workspace,
        phi: &mut [f64],
        mut grad: Option<&mut [f64]>,
    ) {
        let dof = self.robot.dof();
        if subset.iter().all(|&i| self.features[i].is_segment()) {
            return;
        }
        self.robot.forward(q, &mut ws.frames);
        if grad.is_some() {
            ws.frames.jacobian_into(&self.robot, &mut ws.jac);
        }
        let ee = *ws.frames.ee();
        let p = ee.translation.vector;
        let rot = *ee.rotation.to_rotation_matrix().matrix();
        for (k, &i) in subset.iter().enumerate() {
            let f = &self.features[i];
            if f.is_segment() {
                continue;
            }
            let row = grad.as_deref_mut().map(|g| &mut g[k * dof..(k + 1) * dof]);
            let mut bufs = PointBuffers {
                state: &mut ws.state,
                state_grad: &mut ws.state_grad,
                mlp: ws.mlp[i].as_mut(),
            };
            phi[k] += self.point_value(&f.kind, &self.object_of[i], &p, &rot, &ws.jac, &mut bufs, row);
        }
    }

    /// One per-waypoint feature at end-effector position `p` and rotation
    /// `rot`; with `row`, also its gradient in q through `jac` (the Jacobian
    /// at the real configuration: a shift moves p rigidly, so dp/dq is the same).
    #[allow(clippy::too_many_arguments)]
    fn point_value(
        &self,
        kind: &FeatureKind,
        objs: &[usize],
        p: &Vector3<f64>,
        rot: &Matrix3<f64>,
        jac: &Matrix6xX<f64>,
        bufs: &mut PointBuffers<'_>,
        row: Option<&mut [f64]>,
    ) -> f64 {
        let dof = jac.ncols();
        match kind {
            FeatureKind::Proximity { sigma, planar, .. } => {
                let mut d = p - self.objects[objs[0]];
                if *planar {
                    d.z = 0.0;
                }
                let value = (-d.norm_squared() / (2.0 * sigma * sigma)).exp();
                if let Some(row) = row {
                    // d phi / d p = -phi d / sigma^2, then through the linear Jacobian.
                    linear_chain(jac, &(d * (-value / (sigma * sigma))), row);
                }
                value
            }
            FeatureKind::Between { sigma, .. } => {
                let (d, _) = to_segment(p, &self.objects[objs[0]], &self.objects[objs[1]]);
                let value = (-d.norm_squared() / (2.0 * sigma * sigma)).exp();
                if let Some(row) = row {
                    // d |p - c(p)|^2 / dp = 2 (p - c) on the segment and at its ends.
                    linear_chain(jac, &(d * (-value / (sigma * sigma))), row);
                }
                value
            }
            FeatureKind::Height { table_z, range } => {
                let value = 1.0 / (1.0 + (-4.0 * ((p.z - table_z) / range - 0.5)).exp());
                if let Some(row) = row {
                    let slope = 4.0 * value * (1.0 - value) / range;
                    linear_chain(jac, &Vector3::new(0.0, 0.0, slope), row);
                }
                value
            }
            FeatureKind::Upright { axis } => {
                let a = rot * axis.normalize();
                if let Some(row) = row {
                    // d a / d q_j = w_j x a, so d phi / d q_j = -((w_j x a) . z) / 2.
                    for (j, r) in row.iter_mut().enumerate() {
                        *r = -0.5 * angular(jac, j).cross(&a).z;
                    }
                }
                0.5 * (1.0 - a.z)
            }
            FeatureKind::Learned(mlp) => {
                let st = &mut *bufs.state;
                st[..3].copy_from_slice(p.as_slice());
                for a in 0..3 {
                    for b in 0..3 {
                        st[3 + 3 * a + b] = rot[(a, b)];
                    }
                }
                for (m, o) in self.objects.iter().enumerate() {
                    st[12 + 3 * m..15 + 3 * m].copy_from_slice(o.as_slice());
                }
                let mws = bufs
                    .mlp
                    .as_deref_mut()
                    .expect("workspace made for learned feature");
                let value = mlp.value_and_grad(bufs.state, bufs.state_grad, mws);
                if let Some(row) = row {
                    let g = &*bufs.state_grad;
                    let gp = Vector3::new(g[0], g[1], g[2]);
                    for (j, r) in row.iter_mut().enumerate().take(dof) {
                        // d R / d q_j = [w_j]x R.
                        let w = angular(jac, j);
                        let mut dr = 0.0;
                        for b in 0..3 {
                            let dcol = w.cross(&rot.column(b).into_owned());
                            for a in 0..3 {
                                dr += g[3 + 3 * a + b] * dcol[a];
                            }
                        }
                        *r = linear(jac, j).dot(&gp) + dr;
                    }
                }
                value
            }
            FeatureKind::Shifted { inner, delta } => {
                self.point_value(&inner.kind, objs, &(p + delta), rot, jac, bufs, row)
            }
            FeatureKind::Efficiency { .. } => unreachable!("segment features are skipped"),
        }
    }

    /// Add the segment features of `subset` for the pair (qa, qb) to `phi[k]`;
    /// when `grads` is given, overwrite row k of each with d phi_k / d qa and
    /// d phi_k / d qb. Per-waypoint features are skipped here.
    pub fn add_segment(
        &self,
        qa: &[f64],
        qb: &[f64],
        subset: &[usize],
        phi: &mut [f64],
        mut grads: Option<(&mut [f64], &mut [f64])>,
    ) {
        let dof = self.robot.dof();
        for (k, &i) in subset.iter().enumerate() {
            if let FeatureKind::Efficiency { scale } = self.features[i].kind {
                let sq: f64 = qa.iter().zip(qb).map(|(a, b)| (b - a) * (b - a)).sum();
                let e = (-sq / scale).exp();
                phi[k] += 1.0 - e;
                if let Some((ga, gb)) = grads.as_mut() {
                    for j in 0..dof {
                        let g = 2.0 * e * (qb[j] - qa[j]) / scale;
                        gb[k * dof + j] = g;
                        ga[k * dof + j] = -g;
                    }
                }
            }
        }
    }

    /// True when every feature of `subset` has an analytic Hessian here
    /// (all but learned ones) and the arm is all revolute joints.
    pub fn has_hessian(&self, subset: &[usize]) -> bool {
        self.robot.joint_kinds().iter().all(|k| *k == JointKind::Revolute)
            && subset.iter().all(|&i| self.features[i].mlp().is_none())
    }

    /// Add sum_k weights[k] * Hess_q phi_k(q) over the per-waypoint features of
    /// `subset` to `hess` (dof x dof). Uses the second derivatives of forward
    /// kinematics from the geometric Jacobian: for revolute joints i <= j,
    /// d J_i / d q_j = w_i x J_j (linear part) and d a / d q_i d q_j =
    /// w_i x (w_j x a) for a vector a fixed in the end effector. Call only
    /// when `has_hessian(subset)`.
    pub fn add_waypoint_hessian(
        &self,
        q: &[f64],
        subset: &[usize],
        weights: &[f64],
        ws: &mut Workspace,
        hess: &mut DMatrix<f64>,
    ) {
        if subset.iter().all(|&i| self.features[i].is_segment()) {
            return;
        }
        self.robot.forward(q, &mut ws.frames);
        ws.frames.jacobian_into(&self.robot, &mut ws.jac);
        self.add_hessian_at_workspace(subset, weights, ws, hess);
    }

    /// `add_waypoint_hessian` at the configuration the last `add_waypoint`
    /// with a gradient evaluated (its frames and Jacobian are still in `ws`),
    /// so a solver that needs both pays for forward kinematics once.
    pub fn add_hessian_at_workspace(
        &self,
        subset: &[usize],
        weights: &[f64],
        ws: &Workspace,
        hess: &mut DMatrix<f64>,
    ) {
        let ee = *ws.frames.ee();
        let p = ee.translation.vector;
        let rot = *ee.rotation.to_rotation_matrix().matrix();
        for (k, &f) in subset.iter().enumerate() {
            if weights[k] != 0.0 && !self.features[f].is_segment() {
                let kind = &self.features[f].kind;
                self.point_hessian(kind, &self.object_of[f], &p, &rot, &ws.jac, weights[k], hess);
            }
        }
    }

    /// lam * Hess_q of one per-waypoint analytic feature, added to `hess`.
    #[allow(clippy::too_many_arguments)]
    fn point_hessian(
        &self,
        kind: &FeatureKind,
        objs: &[usize],
        p: &Vector3<f64>,
        rot: &Matrix3<f64>,
        jac: &Matrix6xX<f64>,
        lam: f64,
        hess: &mut DMatrix<f64>,
    ) {
        let dof = jac.ncols();
        // d^2 p / d q_i d q_j (i <= j), the only FK second derivative needed.
        let p2 = |i: usize, j: usize| angular(jac, i.min(j)).cross(&linear(jac, i.max(j)));
        // lam (Jv^T A Jv + gp . d2p): the Hessian of a function of p with
        // gradient gp and Hessian A in p.
        let mut add_position_hessian = |gp: Vector3<f64>, a: Matrix3<f64>| {
            for i in 0..dof {
                let ai = a * linear(jac, i);
                for j in i..dof {
                    let h = lam * (ai.dot(&linear(jac, j)) + gp.dot(&p2(i, j)));
                    hess[(i, j)] += h;
                    if i != j {
                        hess[(j, i)] += h;
                    }
                }
            }
        };
        match kind {
            FeatureKind::Proximity { sigma, planar, .. } => {
                let mut d = p - self.objects[objs[0]];
                let mut projector = Matrix3::identity();
                if *planar {
                    d.z = 0.0;
                    projector[(2, 2)] = 0.0;
                }
                add_position_hessian(
                    gaussian_gradient(&d, *sigma),
                    gaussian_hessian(&d, &projector, *sigma),
                );
            }
            FeatureKind::Between { sigma, .. } => {
                let (d, projector) = to_segment(p, &self.objects[objs[0]], &self.objects[objs[1]]);
                add_position_hessian(
                    gaussian_gradient(&d, *sigma),
                    gaussian_hessian(&d, &projector, *sigma),
                );
            }
            FeatureKind::Height { table_z, range } => {
                let v = 1.0 / (1.0 + (-4.0 * ((p.z - table_z) / range - 0.5)).exp());
                let d1 = 4.0 * v * (1.0 - v) / range;
                let d2 = d1 * 4.0 * (1.0 - 2.0 * v) / range;
                let mut a = Matrix3::zeros();
                a[(2, 2)] = d2;
                add_position_hessian(Vector3::new(0.0, 0.0, d1), a);
            }
            FeatureKind::Upright { axis } => {
                let a = rot * axis.normalize();
                for i in 0..dof {
                    for j in i..dof {
                        let h = -0.5 * lam * angular(jac, i).cross(&angular(jac, j).cross(&a)).z;
                        hess[(i, j)] += h;
                        if i != j {
                            hess[(j, i)] += h;
                        }
                    }
                }
            }
            FeatureKind::Shifted { inner, delta } => {
                self.point_hessian(&inner.kind, objs, &(p + delta), rot, jac, lam, hess)
            }
            FeatureKind::Efficiency { .. } => {}
            FeatureKind::Learned(_) => unreachable!("has_hessian excludes learned features"),
        }
    }

    /// Add sum_k weights[k] * Hess phi_k over the pair (qa, qb) of the segment
    /// features, as the dof x dof block Hess_Delta (Delta = qb - qa): the full
    /// Hessian is [H, -H; -H, H].
    pub fn add_segment_hessian(
        &self,
        qa: &[f64],
        qb: &[f64],
        subset: &[usize],
        weights: &[f64],
        block: &mut DMatrix<f64>,
    ) {
        let dof = self.robot.dof();
        for (k, &f) in subset.iter().enumerate() {
            if let FeatureKind::Efficiency { scale } = self.features[f].kind {
                let sq: f64 = qa.iter().zip(qb).map(|(a, b)| (b - a) * (b - a)).sum();
                let e = (-sq / scale).exp();
                for i in 0..dof {
                    for j in 0..dof {
                        let (di, dj) = (qb[i] - qa[i], qb[j] - qa[j]);
                        let eye = if i == j { 1.0 } else { 0.0 };
                        block[(i, j)] += weights[k] * (2.0 * e / scale) * (eye - 2.0 * di * dj / scale);
                    }
                }
            }
        }
    }

    /// True when some feature of `subset` is a segment feature.
    pub fn has_segment(&self, subset: &[usize]) -> bool {
        subset.iter().any(|&i| self.features[i].is_segment())
    }

    /// Phi(xi) for every feature.
    pub fn phi(&self, xi: &Trajectory) -> Result<Vec<f64>> {
        let all: Vec<usize> = (0..self.len()).collect();
        let mut ws = self.new_workspace();
        let mut phi = vec![0.0; all.len()];
        self.phi_subset_into(xi, &all, &mut ws, &mut phi, None)?;
        Ok(phi)
    }

    /// Per-waypoint values (T x M, row-major) of the per-waypoint features;
    /// segment features (efficiency) get the segment starting at that
    /// waypoint (0 at the last one). Row sums are Phi(xi).
    pub fn waypoint_values(&self, xi: &Trajectory) -> Result<Vec<f64>> {
        self.check_trajectory(xi)?;
        let m = self.len();
        let all: Vec<usize> = (0..m).collect();
        let mut ws = self.new_workspace();
        let mut out = vec![0.0; xi.n_waypoints() * m];
        for (t, q) in xi.waypoints().enumerate() {
            let row = &mut out[t * m..(t + 1) * m];
            self.add_waypoint(q, &all, &mut ws, row, None);
            if t + 1 < xi.n_waypoints() {
                self.add_segment(q, xi.waypoint(t + 1), &all, row, None);
            }
        }
        Ok(out)
    }

    /// Phi(xi) and its Jacobian d Phi / d xi (M x T*dof, xi flattened row-major).
    pub fn phi_and_jacobian(&self, xi: &Trajectory) -> Result<(Vec<f64>, DMatrix<f64>)> {
        let all: Vec<usize> = (0..self.len()).collect();
        let mut ws = self.new_workspace();
        let mut phi = vec![0.0; all.len()];
        let mut jac = DMatrix::zeros(all.len(), xi.as_slice().len());
        self.phi_subset_into(xi, &all, &mut ws, &mut phi, Some(&mut jac))?;
        Ok((phi, jac))
    }

    /// Phi_S(xi) into `phi` (overwritten) and, if given, its Jacobian into `jac`
    /// (|S| x T*dof, overwritten).
    pub fn phi_subset_into(
        &self,
        xi: &Trajectory,
        subset: &[usize],
        ws: &mut Workspace,
        phi: &mut [f64],
        mut jac: Option<&mut DMatrix<f64>>,
    ) -> Result<()> {
        self.check_trajectory(xi)?;
        let dof = self.robot.dof();
        let m = subset.len();
        phi.iter_mut().for_each(|v| *v = 0.0);
        // Borrowed out of the workspace (mem::take does not allocate) because
        // add_waypoint needs the rest of it; grown once, at the first Jacobian.
        let (mut g, mut gb) = (std::mem::take(&mut ws.grad), std::mem::take(&mut ws.grad_b));
        if jac.is_some() && g.len() < m * dof {
            g.resize(m * dof, 0.0);
            gb.resize(m * dof, 0.0);
        }
        if let Some(j) = jac.as_deref_mut() {
            j.fill(0.0);
        }
        for (t, q) in xi.waypoints().enumerate() {
            let want = jac.is_some();
            self.add_waypoint(q, subset, ws, phi, want.then(|| &mut g[..m * dof]));
            if let Some(j) = jac.as_deref_mut() {
                scatter(j, &g, subset, |i| !self.features[i].is_segment(), t, dof);
            }
        }
        if self.has_segment(subset) {
            for t in 0..xi.n_waypoints() - 1 {
                let (qa, qb) = (xi.waypoint(t), xi.waypoint(t + 1));
                match jac.as_deref_mut() {
                    Some(j) => {
                        self.add_segment(qa, qb, subset, phi, Some((&mut g[..m * dof], &mut gb[..m * dof])));
                        let seg = |i: usize| self.features[i].is_segment();
                        add_scatter(j, &g, subset, seg, t, dof);
                        add_scatter(j, &gb, subset, seg, t + 1, dof);
                    }
                    None => self.add_segment(qa, qb, subset, phi, None),
                }
            }
        }
        (ws.grad, ws.grad_b) = (g, gb);
        Ok(())
    }
}

/// Buffers a learned feature evaluates into.
struct PointBuffers<'a> {
    state: &'a mut [f64],
    state_grad: &'a mut [f64],
    mlp: Option<&'a mut MlpWorkspace>,
}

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

/// Write the rows of `g` (|S| x dof) whose feature passes `keep` into the
/// waypoint-t block of `jac`.
fn scatter(
    jac: &mut DMatrix<f64>,
    g: &[f64],
    subset: &[usize],
    keep: impl Fn(usize) -> bool,
    t: usize,
    dof: usize,
) {
    for (k, &i) in subset.iter().enumerate() {
        if keep(i) {
            for j in 0..dof {
                jac[(k, t * dof + j)] = g[k * dof + j];
            }
        }
    }
}

fn add_scatter(
    jac: &mut DMatrix<f64>,
    g: &[f64],
    subset: &[usize],
    keep: impl Fn(usize) -> bool,
    t: usize,
    dof: usize,
) {
    for (k, &i) in subset.iter().enumerate() {
        if keep(i) {
            for j in 0..dof {
                jac[(k, t * dof + j)] += g[k * dof + j];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::{lcg, panda, PANDA_HOME};

    fn random_q(robot: &Robot, seed: &mut u64) -> Vec<f64> {
        robot
            .joint_limits()
            .iter()
            .map(|(lo, hi)| lo + (hi - lo) * (0.1 + 0.8 * lcg(seed)))
            .collect()
    }

    /// Every kind: indices 0-5 as listed, then a multi-object feature and
    /// shifted (realigned) copies of an analytic and a learned feature.
    fn all_kinds(robot: &Robot) -> FeatureSet {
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
    fn waypoint_gradients_match_finite_differences() {
        let robot = panda();
        let fs = all_kinds(&robot);
        let per_waypoint: Vec<usize> = (0..fs.len())
            .filter(|&i| !fs.features()[i].is_segment())
            .collect();
        let m = per_waypoint.len();
        let dof = robot.dof();
        let mut ws = fs.new_workspace();
        let mut seed = 3;
        for _ in 0..50 {
            let q = random_q(&robot, &mut seed);
            let mut phi = vec![0.0; m];
            let mut grad = vec![0.0; m * dof];
            fs.add_waypoint(&q, &per_waypoint, &mut ws, &mut phi, Some(&mut grad));
            for (k, v) in phi.iter().enumerate() {
                assert!((0.0..=1.0).contains(v), "feature {k} = {v} outside [0, 1]");
            }
            let h = 1e-6;
            for j in 0..dof {
                let (mut qp, mut qm) = (q.clone(), q.clone());
                qp[j] += h;
                qm[j] -= h;
                let (mut fp, mut fm) = (vec![0.0; m], vec![0.0; m]);
                fs.add_waypoint(&qp, &per_waypoint, &mut ws, &mut fp, None);
                fs.add_waypoint(&qm, &per_waypoint, &mut ws, &mut fm, None);
                for k in 0..m {
                    let fd = (fp[k] - fm[k]) / (2.0 * h);
                    let an = grad[k * dof + j];
                    assert!(
                        (fd - an).abs() < 1e-6 * (1.0 + an.abs()),
                        "feature {} joint {j}: analytic {an}, finite difference {fd}",
                        fs.features()[per_waypoint[k]].name
                    );
                }
            }
        }
    }

    #[test]
    fn phi_jacobian_matches_finite_differences() {
        let robot = panda();
        let fs = all_kinds(&robot);
        let mut seed = 11;
        let (a, b) = (random_q(&robot, &mut seed), random_q(&robot, &mut seed));
        let xi = Trajectory::straight_line(&a, &b, 8).unwrap();
        let (phi, jac) = fs.phi_and_jacobian(&xi).unwrap();
        assert_eq!(phi, fs.phi(&xi).unwrap());
        assert_eq!(jac.shape(), (fs.len(), 8 * robot.dof()));
        let h = 1e-6;
        for c in 0..xi.as_slice().len() {
            let (mut xp, mut xm) = (xi.clone(), xi.clone());
            xp.as_mut_slice()[c] += h;
            xm.as_mut_slice()[c] -= h;
            let (fp, fm) = (fs.phi(&xp).unwrap(), fs.phi(&xm).unwrap());
            for k in 0..fs.len() {
                let fd = (fp[k] - fm[k]) / (2.0 * h);
                assert!(
                    (fd - jac[(k, c)]).abs() < 1e-6 * (1.0 + fd.abs()),
                    "feature {k} entry {c}: analytic {}, fd {fd}",
                    jac[(k, c)]
                );
            }
        }
    }

    #[test]
    fn analytic_hessians_match_finite_differences_of_the_gradient() {
        let robot = panda();
        let fs = all_kinds(&robot);
        let subset: Vec<usize> = (0..fs.len())
            .filter(|&i| fs.has_hessian(&[i]) && !fs.features()[i].is_segment())
            .collect();
        assert_eq!(subset, vec![0, 1, 2, 3, 6, 7]);
        assert!(!fs.has_hessian(&[5]) && !fs.has_hessian(&[8]));
        let m = subset.len();
        let dof = robot.dof();
        let mut ws = fs.new_workspace();
        let mut seed = 5;
        for _ in 0..20 {
            let q = random_q(&robot, &mut seed);
            for k in 0..m {
                let mut weights = vec![0.0; m];
                weights[k] = 1.0;
                let mut h = DMatrix::zeros(dof, dof);
                fs.add_waypoint_hessian(&q, &subset, &weights, &mut ws, &mut h);
                let eps = 1e-6;
                for j in 0..dof {
                    let (mut qp, mut qm) = (q.clone(), q.clone());
                    qp[j] += eps;
                    qm[j] -= eps;
                    let (mut gp, mut gm) = (vec![0.0; m * dof], vec![0.0; m * dof]);
                    let mut phi = vec![0.0; m];
                    fs.add_waypoint(&qp, &subset, &mut ws, &mut phi, Some(&mut gp));
                    fs.add_waypoint(&qm, &subset, &mut ws, &mut phi, Some(&mut gm));
                    for i in 0..dof {
                        let fd = (gp[k * dof + i] - gm[k * dof + i]) / (2.0 * eps);
                        assert!(
                            (fd - h[(i, j)]).abs() < 1e-5 * (1.0 + fd.abs()),
                            "feature {} H[{i},{j}] analytic {} fd {fd}",
                            fs.features()[subset[k]].name,
                            h[(i, j)]
                        );
                    }
                }
            }
        }
        // Efficiency: the segment block against differences of its gradient.
        let (qa, qb) = (random_q(&robot, &mut seed), random_q(&robot, &mut seed));
        let mut block = DMatrix::zeros(dof, dof);
        fs.add_segment_hessian(&qa, &qb, &[4], &[1.0], &mut block);
        for j in 0..dof {
            let (mut bp, mut bm) = (qb.clone(), qb.clone());
            bp[j] += 1e-6;
            bm[j] -= 1e-6;
            let (mut ga, mut gbp, mut gbm) = (vec![0.0; dof], vec![0.0; dof], vec![0.0; dof]);
            let mut phi = [0.0];
            fs.add_segment(&qa, &bp, &[4], &mut phi, Some((&mut ga, &mut gbp)));
            fs.add_segment(&qa, &bm, &[4], &mut phi, Some((&mut ga, &mut gbm)));
            for i in 0..dof {
                let fd = (gbp[i] - gbm[i]) / 2e-6;
                assert!((fd - block[(i, j)]).abs() < 1e-6 * (1.0 + fd.abs()));
            }
        }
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
