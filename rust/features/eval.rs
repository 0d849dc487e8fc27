//! Phi and its gradients: the features at a waypoint and on a segment
//! (learned ones through their network), summed along a trajectory, with the
//! Jacobian by the chain rule through the arm's geometric Jacobian.

use super::*;
use crate::error::Result;
use crate::mlp::MlpWorkspace;
use crate::trajectory::Trajectory;
use nalgebra::{DMatrix, Matrix3, Matrix6xX, Vector3};

impl FeatureSet {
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

    /// (P x M) row-major: each feature's value at each of the P configurations
    /// `qs` (row-major, P x dof), taken one by one, not as a trajectory. A
    /// segment feature (efficiency) is 0 at a single configuration: it measures
    /// motion between two.
    pub fn configuration_values(&self, qs: &[f64]) -> Result<Vec<f64>> {
        Ok(self.at_configurations(qs, false)?.0)
    }

    /// Each feature's value at each configuration, as
    /// [`configuration_values`](Self::configuration_values), and its gradient
    /// with respect to that configuration: (P x M, P x M x dof), row-major. A
    /// segment feature's gradient is 0 there (no motion, no change to first order).
    pub fn configuration_gradients(&self, qs: &[f64]) -> Result<(Vec<f64>, Vec<f64>)> {
        self.at_configurations(qs, true)
    }

    fn at_configurations(&self, qs: &[f64], gradients: bool) -> Result<(Vec<f64>, Vec<f64>)> {
        let dof = self.robot.dof();
        if !qs.len().is_multiple_of(dof) {
            return Err(Error::Shape {
                arg: "qs",
                expected: format!("rows of {dof} joint values"),
                got: format!("{} values", qs.len()),
            });
        }
        if qs.iter().any(|v| !v.is_finite()) {
            return Err(Error::NonFinite { arg: "qs" });
        }
        let m = self.len();
        let all: Vec<usize> = (0..m).collect();
        let mut ws = self.new_workspace();
        let p = qs.len() / dof;
        let mut values = vec![0.0; p * m];
        let mut grads = vec![0.0; if gradients { p * m * dof } else { 0 }];
        for (k, q) in qs.chunks(dof).enumerate() {
            let row = &mut values[k * m..(k + 1) * m];
            let grad = gradients.then(|| &mut grads[k * m * dof..(k + 1) * m * dof]);
            self.add_waypoint(q, &all, &mut ws, row, grad);
        }
        Ok((values, grads))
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
                scatter(j, &g, subset, |i| !self.features[i].is_segment(), t, dof, write);
            }
        }
        if self.has_segment(subset) {
            for t in 0..xi.n_waypoints() - 1 {
                let (qa, qb) = (xi.waypoint(t), xi.waypoint(t + 1));
                match jac.as_deref_mut() {
                    Some(j) => {
                        self.add_segment(qa, qb, subset, phi, Some((&mut g[..m * dof], &mut gb[..m * dof])));
                        let seg = |i: usize| self.features[i].is_segment();
                        scatter(j, &g, subset, seg, t, dof, add);
                        scatter(j, &gb, subset, seg, t + 1, dof, add);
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

/// Put the rows of `g` (|S| x dof) whose feature passes `keep` into the
/// waypoint-t block of `jac`, each entry by `put` (write or add).
fn scatter(
    jac: &mut DMatrix<f64>,
    g: &[f64],
    subset: &[usize],
    keep: impl Fn(usize) -> bool,
    t: usize,
    dof: usize,
    put: impl Fn(&mut f64, f64),
) {
    for (k, &i) in subset.iter().enumerate() {
        if keep(i) {
            for j in 0..dof {
                put(&mut jac[(k, t * dof + j)], g[k * dof + j]);
            }
        }
    }
}

fn write(cell: &mut f64, v: f64) {
    *cell = v;
}

fn add(cell: &mut f64, v: f64) {
    *cell += v;
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::tests::*;
    use crate::test_support::panda;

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
    fn configuration_values_are_phi_of_a_standing_pair_halved() {
        // At a single configuration a per-waypoint feature is its value there,
        // and a segment feature (no motion) is 0: Phi([q, q]) / 2 for every kind.
        let robot = panda();
        let fs = all_kinds(&robot);
        let mut seed = 5;
        let qs: Vec<Vec<f64>> = (0..4).map(|_| random_q(&robot, &mut seed)).collect();
        let flat: Vec<f64> = qs.iter().flatten().copied().collect();
        let values = fs.configuration_values(&flat).unwrap();
        for (p, q) in qs.iter().enumerate() {
            let pair = Trajectory::straight_line(q, q, 2).unwrap();
            let phi = fs.phi(&pair).unwrap();
            for (k, total) in phi.iter().enumerate() {
                assert!((values[p * fs.len() + k] - total / 2.0).abs() < 1e-12);
            }
        }
        assert!(fs.configuration_values(&flat[..flat.len() - 1]).is_err());
        assert!(fs.configuration_values(&[f64::NAN; 7]).is_err());
    }

    #[test]
    fn configuration_gradients_match_finite_differences_of_the_values() {
        let robot = panda();
        let (fs, dof) = (all_kinds(&robot), robot.dof());
        let mut seed = 9;
        let qs: Vec<f64> = (0..3).flat_map(|_| random_q(&robot, &mut seed)).collect();
        let (values, grads) = fs.configuration_gradients(&qs).unwrap();
        assert_eq!(values, fs.configuration_values(&qs).unwrap());
        assert_eq!(grads.len(), 3 * fs.len() * dof);
        let h = 1e-6;
        for p in 0..3 {
            for j in 0..dof {
                let (mut up, mut down) = (qs.clone(), qs.clone());
                up[p * dof + j] += h;
                down[p * dof + j] -= h;
                let (vu, vd) = (
                    fs.configuration_values(&up).unwrap(),
                    fs.configuration_values(&down).unwrap(),
                );
                for k in 0..fs.len() {
                    let fd = (vu[p * fs.len() + k] - vd[p * fs.len() + k]) / (2.0 * h);
                    let g = grads[(p * fs.len() + k) * dof + j];
                    assert!(
                        (g - fd).abs() < 1e-6 * (1.0 + fd.abs()),
                        "q {p} joint {j} feature {k}: {g} vs {fd}"
                    );
                }
            }
        }
        assert!(fs.configuration_gradients(&[f64::NAN; 7]).is_err());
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
}
