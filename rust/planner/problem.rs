//! The SQP's state and its convex model of the cost around x_k: smoothness
//! exactly, the features to first order plus their curvature (forward
//! differences of analytic gradients, projected onto the PSD cone).

use super::ipm::Ipm;
use super::tridiagonal::{psd_part, BlockTridiagonal};
use super::*;
use crate::error::Result;
use crate::features::{FeatureSet, Workspace};
use crate::trajectory::Trajectory;
use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSettingsBuilder};
use nalgebra::{DMatrix, DVector};
use std::borrow::Cow;

/// Forward-difference step for the curvature of the feature term.
pub(super) const CURVATURE_STEP: f64 = 1e-6;

/// The state of one solve: buffers reused across iterations.
pub(super) struct Problem<'a> {
    pub(super) fs: &'a FeatureSet,
    pub(super) n_waypoints: usize,
    pub(super) dof: usize,
    pub(super) w_s: f64,
    pub(super) limits: Vec<(f64, f64)>,
    /// Features with a non-zero weight, and those weights.
    pub(super) active: Vec<usize>,
    pub(super) theta: Vec<f64>,
    /// The per-waypoint and the segment features among them, with their weights.
    pub(super) per_waypoint: (Vec<usize>, Vec<f64>),
    pub(super) segment: (Vec<usize>, Vec<f64>),
    pub(super) ws: Workspace,
    pub(super) settings: DefaultSettings<f64>,
    // Scratch for the curvature.
    pub(super) scratch_phi: Vec<f64>,
    pub(super) grad_a: Vec<f64>,
    pub(super) grad_b: Vec<f64>,
    /// The feature curvature blocks of the last model (per interior
    /// waypoint, per segment), and what they are computed from; kept so
    /// each model reuses the storage of the one before.
    pub(super) per: Vec<DMatrix<f64>>,
    pub(super) seg: Vec<DMatrix<f64>>,
    pub(super) fd: FdScratch,
    /// B d for `predicted`, and one block of it.
    pub(super) bd: Vec<f64>,
    pub(super) block: DVector<f64>,
    /// Scratch of `BlockTridiagonal::is_positive_definite`.
    pub(super) pd: [DMatrix<f64>; 4],
    /// The collision constraints, when planning with a scene.
    pub(super) collide: Option<Collide<'a>>,
}

/// Buffers of the finite-difference curvature.
pub(super) struct FdScratch {
    pub(super) q: Vec<f64>,
    pub(super) g0: Vec<f64>,
    pub(super) g1: Vec<f64>,
    pub(super) raw: DMatrix<f64>,
}

/// Cost, Phi and Jacobian at one trajectory.
pub(super) struct Point {
    pub(super) xi: Trajectory,
    pub(super) phi: Vec<f64>,
    pub(super) jac: DMatrix<f64>,
    pub(super) feature: f64,
    pub(super) smooth: f64,
    /// Collision violation (sum over points and pairs), smallest distance,
    /// and smallest distance away from the fixed endpoints.
    pub(super) viol: f64,
    pub(super) least: f64,
    pub(super) least_free: f64,
}

impl Point {
    pub(super) fn cost(&self) -> f64 {
        self.feature + self.smooth
    }
    /// The exact l1 merit; the cost itself without collisions (mu = 0, viol = 0).
    pub(super) fn merit(&self, mu: f64) -> f64 {
        self.cost() + mu * self.viol
    }
}

/// Bounds on one step (see `Problem::step_bounds`).
pub(super) struct Bounds {
    pub(super) lo: Vec<f64>,
    pub(super) hi: Vec<f64>,
    pub(super) by_trust: Vec<(bool, bool)>,
}

/// The QP's matrices and right-hand side, reused from step to step.
pub(super) struct QpData {
    pub(super) p: CscMatrix<f64>,
    /// [I; -I] d + s = [hi; -lo], s >= 0.
    pub(super) a: CscMatrix<f64>,
    pub(super) b: Vec<f64>,
    pub(super) ipm: Ipm,
}

impl QpData {
    pub(super) fn new(dof: usize, blocks: usize) -> Self {
        let n = dof * blocks;
        let colptr: Vec<usize> = (0..=n).map(|c| 2 * c).collect();
        let rowval: Vec<usize> = (0..n).flat_map(|c| [c, n + c]).collect();
        let nzval: Vec<f64> = (0..n).flat_map(|_| [1.0, -1.0]).collect();
        Self {
            p: CscMatrix::new(n, n, vec![0; n + 1], Vec::new(), Vec::new()),
            a: CscMatrix::new(2 * n, n, colptr, rowval, nzval),
            b: Vec::with_capacity(2 * n),
            ipm: Ipm::new(dof, blocks),
        }
    }
}

/// The convex model around a point: gradient and Hessian of the cost with
/// respect to the interior waypoints.
pub(super) struct Model {
    pub(super) grad: Vec<f64>,
    pub(super) hess: BlockTridiagonal,
    pub(super) dense_off: bool,
}

impl<'a> Problem<'a> {
    pub(super) fn new(fs: &'a FeatureSet, theta: &[f64], n_waypoints: usize, opts: &PlannerOptions) -> Self {
        let active: Vec<usize> = (0..fs.len()).filter(|&i| theta[i] != 0.0).collect();
        let split = |segment: bool| -> (Vec<usize>, Vec<f64>) {
            active
                .iter()
                .filter(|&&i| fs.features()[i].is_segment() == segment)
                .map(|&i| (i, theta[i]))
                .unzip()
        };
        let (per_waypoint, segment) = (split(false), split(true));
        let m = active.len();
        let dof = fs.robot().dof();
        let settings = DefaultSettingsBuilder::default()
            .verbose(false)
            .build()
            .expect("default Clarabel settings are valid");
        Self {
            fs,
            n_waypoints,
            dof,
            w_s: opts.smoothness,
            limits: fs.robot().joint_limits().to_vec(),
            theta: active.iter().map(|&i| theta[i]).collect(),
            active,
            per_waypoint,
            segment,
            ws: fs.new_workspace(),
            settings,
            scratch_phi: vec![0.0; m],
            grad_a: vec![0.0; m * dof],
            grad_b: vec![0.0; m * dof],
            per: Vec::new(),
            seg: Vec::new(),
            fd: FdScratch {
                q: vec![0.0; 2 * dof],
                g0: vec![0.0; 2 * dof],
                g1: vec![0.0; 2 * dof],
                raw: DMatrix::zeros(2 * dof, 2 * dof),
            },
            bd: vec![0.0; (n_waypoints - 2) * dof],
            block: DVector::zeros(dof),
            pd: std::array::from_fn(|_| DMatrix::zeros(dof, dof)),
            collide: None,
        }
    }

    pub(super) fn n_interior(&self) -> usize {
        self.n_waypoints - 2
    }

    pub(super) fn point(&self, xi: Trajectory) -> Point {
        let m = self.active.len();
        Point {
            phi: vec![0.0; m],
            jac: DMatrix::zeros(m, xi.as_slice().len()),
            xi,
            feature: 0.0,
            smooth: 0.0,
            viol: 0.0,
            least: f64::INFINITY,
            least_free: f64::INFINITY,
        }
    }

    /// Fill in the cost, Phi and Jacobian of `p.xi`.
    pub(super) fn evaluate(&mut self, p: &mut Point) -> Result<()> {
        self.fs
            .phi_subset_into(&p.xi, &self.active, &mut self.ws, &mut p.phi, Some(&mut p.jac))?;
        p.feature = self.theta.iter().zip(&p.phi).map(|(a, b)| a * b).sum();
        p.smooth = self.w_s * squared_steps(&p.xi);
        if let Some(c) = &mut self.collide {
            (p.viol, p.least, p.least_free) = c.violation(&p.xi);
        }
        Ok(())
    }

    pub(super) fn mu(&self) -> f64 {
        self.collide.as_ref().map_or(0.0, |c| c.mu)
    }

    /// The model and the collision rows around `p`.
    pub(super) fn linearise(&mut self, p: &Point, curvature: bool, model: &mut Model) {
        self.model_into(p, curvature, model);
        if let Some(c) = &mut self.collide {
            c.linearise(&p.xi);
        }
    }

    /// The improvement the model promises for step d, penalties included.
    pub(super) fn promised(&mut self, model: &Model, d: &[f64]) -> f64 {
        let gain = self.collide.as_ref().map_or(0.0, |c| c.predicted_gain(d));
        self.predicted(model, d) + gain
    }

    /// theta^T d phi / d q at one configuration, per-waypoint features only.
    pub(super) fn waypoint_gradient(&mut self, q: &[f64], out: &mut [f64]) {
        let dof = self.dof;
        let (sub, weights) = &self.per_waypoint;
        let grad = &mut self.grad_a[..sub.len() * dof];
        self.fs
            .add_waypoint(q, sub, &mut self.ws, &mut self.scratch_phi, Some(&mut grad[..]));
        out.fill(0.0);
        for (r, w) in weights.iter().enumerate() {
            for (o, g) in out.iter_mut().zip(&grad[r * dof..(r + 1) * dof]) {
                *o += w * g;
            }
        }
    }

    /// theta^T d phi / d (qa, qb) for one pair, segment features only.
    pub(super) fn segment_gradient(&mut self, qa: &[f64], qb: &[f64], out: &mut [f64]) {
        let dof = self.dof;
        let (sub, weights) = &self.segment;
        let n = sub.len() * dof;
        let (ga, gb) = (&mut self.grad_a[..n], &mut self.grad_b[..n]);
        self.fs.add_segment(
            qa,
            qb,
            sub,
            &mut self.scratch_phi,
            Some((&mut ga[..], &mut gb[..])),
        );
        out.fill(0.0);
        for (r, w) in weights.iter().enumerate() {
            for j in 0..dof {
                out[j] += w * ga[r * dof + j];
                out[dof + j] += w * gb[r * dof + j];
            }
        }
    }

    /// Symmetrised forward-difference Hessian of theta^T phi at each interior
    /// waypoint (per-waypoint features) into `self.per` and of each pair
    /// (segment features, restricted to the interior waypoints of the pair)
    /// into `self.seg`. The blocks are allocated at the first model only.
    pub(super) fn feature_hessians(&mut self, xi: &Trajectory) {
        let dof = self.dof;
        let h = CURVATURE_STEP;
        // Taken out of self (no allocation) so the gradients can borrow it.
        let (mut per, mut seg) = (std::mem::take(&mut self.per), std::mem::take(&mut self.seg));
        let mut fd = std::mem::replace(
            &mut self.fd,
            FdScratch {
                q: Vec::new(),
                g0: Vec::new(),
                g1: Vec::new(),
                raw: DMatrix::zeros(0, 0),
            },
        );
        if !self.per_waypoint.0.is_empty() {
            per.resize_with(self.n_interior(), || DMatrix::zeros(dof, dof));
            let (q, g0, g1) = (&mut fd.q[..dof], &mut fd.g0[..dof], &mut fd.g1[..dof]);
            for t in 1..self.n_waypoints - 1 {
                q.copy_from_slice(xi.waypoint(t));
                self.waypoint_gradient(q, g0);
                for j in 0..dof {
                    let v = q[j];
                    q[j] = v + h;
                    self.waypoint_gradient(q, g1);
                    q[j] = v;
                    for i in 0..dof {
                        fd.raw[(i, j)] = (g1[i] - g0[i]) / h;
                    }
                }
                // (H + H^T) / 2, element by element as the owned expression did it.
                let block = &mut per[t - 1];
                for j in 0..dof {
                    for i in 0..dof {
                        block[(i, j)] = (fd.raw[(i, j)] + fd.raw[(j, i)]) * 0.5;
                    }
                }
            }
        }
        if !self.segment.0.is_empty() {
            let last_pair = self.n_waypoints - 2;
            // Only the coordinates of interior waypoints are variables.
            let range = |t: usize| {
                let first = if t == 0 { dof } else { 0 };
                let last = if t == last_pair { dof } else { 2 * dof };
                (first, last)
            };
            if seg.len() != self.n_waypoints - 1 {
                seg = (0..self.n_waypoints - 1)
                    .map(|t| {
                        let (first, last) = range(t);
                        DMatrix::zeros(last - first, last - first)
                    })
                    .collect();
            }
            let (pair, g0, g1) = (&mut fd.q, &mut fd.g0, &mut fd.g1);
            for (t, block) in seg.iter_mut().enumerate() {
                pair[..dof].copy_from_slice(xi.waypoint(t));
                pair[dof..].copy_from_slice(xi.waypoint(t + 1));
                self.segment_gradient(&pair[..dof], &pair[dof..], g0);
                for j in 0..2 * dof {
                    let v = pair[j];
                    pair[j] = v + h;
                    self.segment_gradient(&pair[..dof], &pair[dof..], g1);
                    pair[j] = v;
                    for i in 0..2 * dof {
                        fd.raw[(i, j)] = (g1[i] - g0[i]) / h;
                    }
                }
                let (first, last) = range(t);
                for j in first..last {
                    for i in first..last {
                        block[(i - first, j - first)] = (fd.raw[(i, j)] + fd.raw[(j, i)]) * 0.5;
                    }
                }
            }
        }
        (self.per, self.seg, self.fd) = (per, seg, fd);
    }

    /// The smoothness Hessian plus the feature curvature blocks (each projected
    /// onto the PSD cone when `project`).
    /// Written into `out` (blocks of the right sizes, overwritten).
    pub(super) fn assemble_into(
        &self,
        per: &[DMatrix<f64>],
        seg: &[DMatrix<f64>],
        project: bool,
        out: &mut BlockTridiagonal,
    ) {
        let dof = self.dof;
        let ni = self.n_interior();
        let BlockTridiagonal { diag, off } = out;
        // identity * s, as `&eye * s` computed it (signed zeros included).
        for (blocks, s) in [(&mut *diag, 4.0 * self.w_s), (&mut *off, -2.0 * self.w_s)] {
            for b in blocks.iter_mut() {
                b.fill_with_identity();
                b.scale_mut(s);
            }
        }
        // Only the projection (rare: a non-convex model) allocates.
        fn fix(m: &DMatrix<f64>, project: bool) -> Cow<'_, DMatrix<f64>> {
            if project {
                Cow::Owned(psd_part(m))
            } else {
                Cow::Borrowed(m)
            }
        }
        for (i, h) in per.iter().enumerate() {
            diag[i] += &*fix(h, project);
        }
        for (t, h) in seg.iter().enumerate() {
            let h = fix(h, project);
            let a_inner = t >= 1;
            let b_inner = t < ni;
            match (a_inner, b_inner) {
                (true, true) => {
                    diag[t - 1] += h.view((0, 0), (dof, dof));
                    diag[t] += h.view((dof, dof), (dof, dof));
                    off[t - 1] += h.view((0, dof), (dof, dof));
                }
                (false, true) => diag[t] += &*h,
                (true, false) => diag[t - 1] += &*h,
                (false, false) => {}
            }
        }
        debug_assert_eq!((diag.len(), off.len()), (ni, ni.saturating_sub(1)));
    }

    /// A model with its storage allocated, to be filled by `model_into`.
    pub(super) fn new_model(&self) -> Model {
        let (dof, ni) = (self.dof, self.n_interior());
        let block = || DMatrix::zeros(dof, dof);
        Model {
            grad: vec![0.0; ni * dof],
            hess: BlockTridiagonal {
                diag: (0..ni).map(|_| block()).collect(),
                off: (0..ni.saturating_sub(1)).map(|_| block()).collect(),
            },
            dense_off: false,
        }
    }

    /// The model around `p`, into `model` (from `new_model`).
    pub(super) fn model_into(&mut self, p: &Point, curvature: bool, model: &mut Model) {
        let dof = self.dof;
        let x = p.xi.as_slice();
        for (c, g) in model.grad.iter_mut().enumerate() {
            let col = dof + c;
            let feat: f64 = (0..self.active.len())
                .map(|k| self.theta[k] * p.jac[(k, col)])
                .sum();
            let smooth = 2.0 * self.w_s * (2.0 * x[col] - x[col - dof] - x[col + dof]);
            *g = feat + smooth;
        }
        if curvature {
            self.feature_hessians(&p.xi);
        }
        let (per, seg): (&[DMatrix<f64>], &[DMatrix<f64>]) = if curvature {
            (&self.per, &self.seg)
        } else {
            (&[], &[])
        };
        self.assemble_into(per, seg, false, &mut model.hess);
        if curvature && !model.hess.is_positive_definite(&mut self.pd) {
            self.assemble_into(per, seg, true, &mut model.hess);
        }
        model.dense_off = !seg.is_empty();
    }
}
