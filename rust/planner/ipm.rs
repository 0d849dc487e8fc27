//! The step QP by a primal-dual interior-point method (Mehrotra's
//! predictor-corrector) that keeps the problem's block-tridiagonal structure:
//!
//!   min g^T d + 1/2 d^T B d + mu sum s
//!   over lo <= d <= hi, s >= 0, a_r^T d + s_r >= c_r (the collision rows).
//!
//! Each row touches one waypoint or two neighbouring ones, so after the
//! slacks and bound multipliers are eliminated the Newton system is
//! B + diagonal + sum_r e_r a_r a_r^T, block-tridiagonal like B: one banded
//! Cholesky per iteration, in storage allocated once per plan. Clarabel
//! solved the same QP through a general sparse LDL whose set-up (ordering,
//! symbolic factorisation, KKT assembly) it redid for every QP; it is kept
//! as the fallback for a QP this solver does not finish.
//!
//! The primal iterates stay strictly feasible (the slacks are exact linear
//! functions of d and s, updated with the steps), so only the dual residual
//! and the complementarity gap have to vanish.

use super::collisions::{row_dot, Row};
use super::tridiagonal::{BandedSpd, BlockTridiagonal};
use nalgebra::DVector;

/// Stop when the dual residual is below this relative to the gradient's size
/// and the complementarity gap below this relative to the objective (Clarabel's
/// defaults are 1e-8 for both).
const TOLERANCE: f64 = 1e-10;
const MAX_ITERATIONS: usize = 60;
/// Fraction of the way to the boundary a step may go.
const STEP_TO_BOUNDARY: f64 = 0.99;

/// The collision rows of one QP: a_r^T d + s_r >= c_r with penalty mu on s.
pub(super) struct Rows<'r> {
    pub(super) rows: &'r [Row],
    /// c_r = margin - value_r.
    pub(super) margin: f64,
    pub(super) mu: f64,
}

/// The solver's buffers, reused from QP to QP.
pub(super) struct Ipm {
    dof: usize,
    kkt: BandedSpd,
    tmp: DVector<f64>,
    // Primal: d and its bound slacks; s and the row slacks t = A d + s - c.
    d: Vec<f64>,
    wl: Vec<f64>,
    wu: Vec<f64>,
    s: Vec<f64>,
    t: Vec<f64>,
    // Dual: one multiplier per inequality.
    zl: Vec<f64>,
    zu: Vec<f64>,
    zs: Vec<f64>,
    zt: Vec<f64>,
    // Residuals, the right-hand sides and one direction.
    rd: Vec<f64>,
    rs: Vec<f64>,
    c: Vec<f64>,
    rhs: Vec<f64>,
    dir: Dir,
    aff: Dir,
}

/// A Newton direction.
#[derive(Default)]
struct Dir {
    d: Vec<f64>,
    s: Vec<f64>,
    t: Vec<f64>,
    zl: Vec<f64>,
    zu: Vec<f64>,
    zs: Vec<f64>,
    zt: Vec<f64>,
}

impl Dir {
    fn resize(&mut self, n: usize, m: usize) {
        for v in [&mut self.d, &mut self.zl, &mut self.zu] {
            v.resize(n, 0.0);
        }
        for v in [&mut self.s, &mut self.t, &mut self.zs, &mut self.zt] {
            v.resize(m, 0.0);
        }
    }
}

/// out += y a_r.
fn add_row(row: &Row, dof: usize, y: f64, out: &mut [f64]) {
    for &(w, f) in &row.parts {
        for (o, g) in out[w * dof..(w + 1) * dof].iter_mut().zip(&row.grad) {
            *o += y * f * g;
        }
    }
}

/// The largest alpha keeping every v + alpha dv > 0 (infinite when none falls).
fn max_step(pairs: &[(&[f64], &[f64])]) -> f64 {
    let mut alpha = f64::INFINITY;
    for (v, dv) in pairs {
        for (x, dx) in v.iter().zip(dv.iter()) {
            if *dx < 0.0 {
                alpha = alpha.min(-x / dx);
            }
        }
    }
    alpha
}

impl Ipm {
    pub(super) fn new(dof: usize, blocks: usize) -> Self {
        let n = dof * blocks;
        let mut ipm = Self {
            dof,
            kkt: BandedSpd::new(dof, blocks),
            tmp: DVector::zeros(dof),
            d: Vec::new(),
            wl: Vec::new(),
            wu: Vec::new(),
            s: Vec::new(),
            t: Vec::new(),
            zl: Vec::new(),
            zu: Vec::new(),
            zs: Vec::new(),
            zt: Vec::new(),
            rd: Vec::new(),
            rs: Vec::new(),
            c: Vec::new(),
            rhs: Vec::new(),
            dir: Dir::default(),
            aff: Dir::default(),
        };
        ipm.resize(n, 0);
        ipm
    }

    fn resize(&mut self, n: usize, m: usize) {
        for v in [
            &mut self.d,
            &mut self.wl,
            &mut self.wu,
            &mut self.zl,
            &mut self.zu,
            &mut self.rd,
            &mut self.rhs,
        ] {
            v.resize(n, 0.0);
        }
        for v in [
            &mut self.s,
            &mut self.t,
            &mut self.zs,
            &mut self.zt,
            &mut self.rs,
            &mut self.c,
        ] {
            v.resize(m, 0.0);
        }
        self.dir.resize(n, m);
        self.aff.resize(n, m);
    }

    /// argmin over the box (and the rows' l1 penalties) of g^T d + 1/2 d^T B d,
    /// or None when the method does not converge (or B is not positive
    /// semidefinite enough for the factorisation).
    pub(super) fn solve(
        &mut self,
        grad: &[f64],
        hess: &BlockTridiagonal,
        lo: &[f64],
        hi: &[f64],
        rows: Option<&Rows>,
    ) -> Option<Vec<f64>> {
        let n = grad.len();
        let (rows, margin, mu) = rows.map_or((&[][..], 0.0, 0.0), |r| (r.rows, r.margin, r.mu));
        let m = rows.len();
        self.resize(n, m);
        let dof = self.dof;
        if let Some(d) = self.interior_newton(grad, hess, lo, hi, rows, margin) {
            return Some(d);
        }
        // Start well inside the box, at 0 when it is at least a quarter of the
        // way from either bound; every multiplier equal, so the box terms
        // cancel in the first dual residual.
        let zeta = 1.0 + grad.iter().fold(0.0f64, |a, g| a.max(g.abs()));
        for i in 0..n {
            let w = hi[i] - lo[i];
            self.d[i] = 0.0f64.clamp(lo[i] + 0.25 * w, hi[i] - 0.25 * w);
            (self.wl[i], self.wu[i]) = (self.d[i] - lo[i], hi[i] - self.d[i]);
            (self.zl[i], self.zu[i]) = (zeta, zeta);
        }
        for (r, row) in rows.iter().enumerate() {
            self.c[r] = margin - row.value;
            let ad = row_dot(row, dof, &self.d);
            self.s[r] = (self.c[r] - ad).max(0.0) + 0.01;
            self.t[r] = ad + self.s[r] - self.c[r];
            (self.zs[r], self.zt[r]) = (0.5 * mu, 0.5 * mu);
        }
        let pairs = (2 * n + 2 * m) as f64;
        let g_scale = 1.0 + grad.iter().fold(mu, |a, g| a.max(g.abs()));
        for _ in 0..MAX_ITERATIONS {
            // Residuals: rd = B d + g - zl + zu - A^T zt, rs = mu - zs - zt.
            hess.mul(&self.d, &mut self.rd, &mut self.tmp);
            let quad = dot(&self.rd, &self.d);
            for (((r, g), zl), zu) in self.rd.iter_mut().zip(grad).zip(&self.zl).zip(&self.zu) {
                *r += g - zl + zu;
            }
            for (r, row) in rows.iter().enumerate() {
                add_row(row, dof, -self.zt[r], &mut self.rd);
                self.rs[r] = mu - self.zs[r] - self.zt[r];
            }
            let gap = dot(&self.wl, &self.zl)
                + dot(&self.wu, &self.zu)
                + dot(&self.s, &self.zs)
                + dot(&self.t, &self.zt);
            let objective = dot(grad, &self.d) + 0.5 * quad + mu * self.s.iter().sum::<f64>();
            let residual = self.rd.iter().chain(&self.rs).fold(0.0f64, |a, v| a.max(v.abs()));
            if residual <= TOLERANCE * g_scale && gap <= TOLERANCE * objective.abs().max(1.0) {
                let mut d = self.d.clone();
                for ((v, l), h) in d.iter_mut().zip(lo).zip(hi) {
                    *v = v.clamp(*l, *h);
                }
                return Some(d);
            }
            if !self.factor(hess, Some(rows)) {
                return None;
            }
            // Predictor: sigma = 0.
            let mut aff = std::mem::take(&mut self.aff);
            self.direction(rows, 0.0, None, &mut aff);
            let alpha = self.step_length(&aff).min(1.0);
            let gap_aff = comp_after(&self.wl, &aff.d, &self.zl, &aff.zl, alpha, 1.0)
                + comp_after(&self.wu, &aff.d, &self.zu, &aff.zu, alpha, -1.0)
                + comp_after(&self.s, &aff.s, &self.zs, &aff.zs, alpha, 1.0)
                + comp_after(&self.t, &aff.t, &self.zt, &aff.zt, alpha, 1.0);
            let sigma = (gap_aff / gap).clamp(0.0, 1.0).powi(3);
            // Corrector: centring plus Mehrotra's second-order term.
            let mut dir = std::mem::take(&mut self.dir);
            self.direction(rows, sigma * gap / pairs, Some(&aff), &mut dir);
            self.aff = aff;
            let alpha = (STEP_TO_BOUNDARY * self.step_length(&dir)).min(1.0);
            let step = |v: &mut [f64], dv: &[f64], sign: f64| {
                for (x, dx) in v.iter_mut().zip(dv) {
                    *x += sign * alpha * dx;
                }
            };
            step(&mut self.d, &dir.d, 1.0);
            step(&mut self.wl, &dir.d, 1.0);
            step(&mut self.wu, &dir.d, -1.0);
            step(&mut self.s, &dir.s, 1.0);
            step(&mut self.t, &dir.t, 1.0);
            step(&mut self.zl, &dir.zl, 1.0);
            step(&mut self.zu, &dir.zu, 1.0);
            step(&mut self.zs, &dir.zs, 1.0);
            step(&mut self.zt, &dir.zt, 1.0);
            self.dir = dir;
            if !self.d.iter().all(|v| v.is_finite()) {
                return None;
            }
        }
        None
    }

    /// The unconstrained minimiser -B^-1 g when B is positive definite and the
    /// point lies strictly inside the box and clear of every row (a^T d > c):
    /// then it is the QP's solution (s = 0, every bound multiplier zero), for
    /// one factorisation. Most steps that the trust region does not hold back
    /// are of this kind.
    fn interior_newton(
        &mut self,
        grad: &[f64],
        hess: &BlockTridiagonal,
        lo: &[f64],
        hi: &[f64],
        rows: &[Row],
        margin: f64,
    ) -> Option<Vec<f64>> {
        if !self.factor(hess, None) {
            return None;
        }
        let mut d: Vec<f64> = grad.iter().map(|g| -g).collect();
        self.kkt.solve(&mut d);
        let inside = d.iter().zip(lo.iter().zip(hi)).all(|(v, (l, h))| l < v && v < h);
        let clear = rows
            .iter()
            .all(|row| row_dot(row, self.dof, &d) > margin - row.value);
        (inside && clear).then_some(d)
    }

    /// The Newton matrix B + diag(zl/wl + zu/wu) + sum_r e_r a_r a_r^T,
    /// e_r = (zs/s)(zt/t) / (zs/s + zt/t), factored; B alone with `barrier` None.
    fn factor(&mut self, hess: &BlockTridiagonal, barrier: Option<&[Row]>) -> bool {
        let dof = self.dof;
        let b2 = dof * dof;
        for (i, block) in hess.diag.iter().enumerate() {
            self.kkt.diag[i * b2..(i + 1) * b2].copy_from_slice(block.as_slice());
        }
        for (i, block) in hess.off.iter().enumerate() {
            self.kkt.off[i * b2..(i + 1) * b2].copy_from_slice(block.as_slice());
        }
        let Some(rows) = barrier else {
            return self.kkt.factor();
        };
        for c in 0..self.d.len() {
            let (i, j) = (c / dof, c % dof);
            self.kkt.diag[i * b2 + j * dof + j] += self.zl[c] / self.wl[c] + self.zu[c] / self.wu[c];
        }
        for (r, row) in rows.iter().enumerate() {
            let (ds, dt) = (self.zs[r] / self.s[r], self.zt[r] / self.t[r]);
            let e = ds * dt / (ds + dt);
            for &(wa, fa) in &row.parts {
                for &(wb, fb) in &row.parts {
                    let block = if wa == wb {
                        &mut self.kkt.diag[wa * b2..(wa + 1) * b2]
                    } else if wb == wa + 1 {
                        &mut self.kkt.off[wa * b2..(wa + 1) * b2]
                    } else {
                        continue; // (wa + 1, wa): the transpose, not stored
                    };
                    let k = e * fa * fb;
                    for (c, gc) in row.grad.iter().enumerate() {
                        for (r2, gr) in row.grad.iter().enumerate() {
                            block[c * dof + r2] += k * gr * gc;
                        }
                    }
                }
            }
        }
        self.kkt.factor()
    }

    /// The Newton direction for complementarity target `target` (sigma mu),
    /// minus the predictor's second-order products when `aff` is given.
    fn direction(&mut self, rows: &[Row], target: f64, aff: Option<&Dir>, out: &mut Dir) {
        let dof = self.dof;
        let n = self.d.len();
        // rho = target - w z (- dw_aff dz_aff) for each complementarity pair.
        let rho = |w: f64, z: f64, corr: f64| target - w * z - corr;
        let corr =
            |v: Option<(&[f64], &[f64])>, i: usize, sign: f64| v.map_or(0.0, |(a, b)| sign * a[i] * b[i]);
        for i in 0..n {
            let rl = rho(
                self.wl[i],
                self.zl[i],
                corr(aff.map(|a| (&a.d[..], &a.zl[..])), i, 1.0),
            );
            let ru = rho(
                self.wu[i],
                self.zu[i],
                corr(aff.map(|a| (&a.d[..], &a.zu[..])), i, -1.0),
            );
            out.zl[i] = rl;
            out.zu[i] = ru;
            self.rhs[i] = -self.rd[i] + rl / self.wl[i] - ru / self.wu[i];
        }
        for (r, row) in rows.iter().enumerate() {
            let rs = rho(
                self.s[r],
                self.zs[r],
                corr(aff.map(|a| (&a.s[..], &a.zs[..])), r, 1.0),
            );
            let rt = rho(
                self.t[r],
                self.zt[r],
                corr(aff.map(|a| (&a.t[..], &a.zt[..])), r, 1.0),
            );
            out.zs[r] = rs;
            out.zt[r] = rt;
            let (ds, dt) = (self.zs[r] / self.s[r], self.zt[r] / self.t[r]);
            let f = rt / self.t[r] - dt * (rs / self.s[r] + rt / self.t[r] - self.rs[r]) / (ds + dt);
            add_row(row, dof, f, &mut self.rhs);
        }
        out.d.copy_from_slice(&self.rhs);
        self.kkt.solve(&mut out.d);
        for i in 0..n {
            out.zl[i] = (out.zl[i] - self.zl[i] * out.d[i]) / self.wl[i];
            out.zu[i] = (out.zu[i] + self.zu[i] * out.d[i]) / self.wu[i];
        }
        for (r, row) in rows.iter().enumerate() {
            let (rs, rt) = (out.zs[r], out.zt[r]);
            let (ds, dt) = (self.zs[r] / self.s[r], self.zt[r] / self.t[r]);
            let ad = row_dot(row, dof, &out.d);
            out.s[r] = (rs / self.s[r] + rt / self.t[r] - self.rs[r] - dt * ad) / (ds + dt);
            out.t[r] = ad + out.s[r];
            out.zs[r] = (rs - self.zs[r] * out.s[r]) / self.s[r];
            out.zt[r] = (rt - self.zt[r] * out.t[r]) / self.t[r];
        }
    }

    /// The largest step keeping every slack and multiplier positive.
    fn step_length(&self, dir: &Dir) -> f64 {
        let mut alpha = max_step(&[
            (&self.wl, &dir.d),
            (&self.s, &dir.s),
            (&self.t, &dir.t),
            (&self.zl, &dir.zl),
            (&self.zu, &dir.zu),
            (&self.zs, &dir.zs),
            (&self.zt, &dir.zt),
        ]);
        // wu moves by -d.
        for (x, dx) in self.wu.iter().zip(&dir.d) {
            if *dx > 0.0 {
                alpha = alpha.min(x / dx);
            }
        }
        alpha
    }
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// sum (w + alpha sign dw)(z + alpha dz).
fn comp_after(w: &[f64], dw: &[f64], z: &[f64], dz: &[f64], alpha: f64, sign: f64) -> f64 {
    w.iter()
        .zip(dw)
        .zip(z.iter().zip(dz))
        .map(|((w, dw), (z, dz))| (w + alpha * sign * dw) * (z + alpha * dz))
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::planner::problem::{Bounds, Model, QpData};
    use crate::planner::qp::clarabel_qp;
    use crate::rng::SplitMix64;
    use clarabel::solver::DefaultSettingsBuilder;
    use nalgebra::DMatrix;

    const DOF: usize = 7;
    const BLOCKS: usize = 6;

    fn random_matrix(rng: &mut SplitMix64, r: usize, c: usize, scale: f64) -> DMatrix<f64> {
        DMatrix::from_fn(r, c, |_, _| scale * rng.next_normal())
    }

    /// The planner's kind of Hessian: smoothness 2 w (K^T K kron I) plus a
    /// PSD block R R^T over each pair of neighbouring waypoints (a segment
    /// feature's curvature), so the off-diagonal blocks are dense.
    fn random_hessian(rng: &mut SplitMix64, w: f64, curvature: f64) -> BlockTridiagonal {
        let eye = DMatrix::<f64>::identity(DOF, DOF);
        let mut h = BlockTridiagonal {
            diag: (0..BLOCKS).map(|_| &eye * (4.0 * w)).collect(),
            off: (0..BLOCKS - 1).map(|_| &eye * (-2.0 * w)).collect(),
        };
        for t in 0..BLOCKS - 1 {
            let r = random_matrix(rng, 2 * DOF, 2 * DOF, curvature);
            let pair = &r * r.transpose();
            h.diag[t] += pair.view((0, 0), (DOF, DOF));
            h.diag[t + 1] += pair.view((DOF, DOF), (DOF, DOF));
            h.off[t] += pair.view((0, DOF), (DOF, DOF));
        }
        h
    }

    fn dense(h: &BlockTridiagonal) -> DMatrix<f64> {
        let n = DOF * BLOCKS;
        let mut m = DMatrix::zeros(n, n);
        for (i, b) in h.diag.iter().enumerate() {
            m.view_mut((i * DOF, i * DOF), (DOF, DOF)).copy_from(b);
        }
        for (i, b) in h.off.iter().enumerate() {
            m.view_mut((i * DOF, (i + 1) * DOF), (DOF, DOF)).copy_from(b);
            m.view_mut(((i + 1) * DOF, i * DOF), (DOF, DOF))
                .copy_from(&b.transpose());
        }
        m
    }

    #[test]
    fn the_banded_cholesky_solves_like_a_dense_one() {
        let mut rng = SplitMix64(3);
        for _ in 0..20 {
            let h = random_hessian(&mut rng, 0.3, 0.5);
            let mut spd = BandedSpd::new(DOF, BLOCKS);
            for (i, b) in h.diag.iter().enumerate() {
                spd.diag[i * DOF * DOF..(i + 1) * DOF * DOF].copy_from_slice(b.as_slice());
            }
            for (i, b) in h.off.iter().enumerate() {
                spd.off[i * DOF * DOF..(i + 1) * DOF * DOF].copy_from_slice(b.as_slice());
            }
            assert!(spd.factor());
            let rhs: Vec<f64> = (0..DOF * BLOCKS).map(|_| rng.next_normal()).collect();
            let mut x = rhs.clone();
            spd.solve(&mut x);
            let want = dense(&h)
                .cholesky()
                .unwrap()
                .solve(&DVector::from_column_slice(&rhs));
            for (a, b) in x.iter().zip(want.iter()) {
                assert!((a - b).abs() < 1e-10 * (1.0 + b.abs()), "{a} vs {b}");
            }
        }
        // Not positive definite: refused.
        let mut spd = BandedSpd::new(DOF, 2);
        spd.diag.fill(0.0);
        assert!(!spd.factor());
    }

    struct Qp {
        model: Model,
        bounds: Bounds,
        rows: Vec<Row>,
        mu: f64,
    }

    const MARGIN: f64 = 0.02;

    /// A random step QP: trust box of 0.05 to 0.35 with some variables at a
    /// joint limit (a bound of 0), and `m` collision rows on one waypoint or
    /// on a segment midpoint.
    fn random_qp(rng: &mut SplitMix64, m: usize, mu: f64) -> Qp {
        let n = DOF * BLOCKS;
        let curvature = 0.3 * rng.next_f64();
        let hess = random_hessian(rng, 1.0, curvature);
        let grad: Vec<f64> = (0..n).map(|_| 3.0 * rng.next_normal()).collect();
        let (mut lo, mut hi) = (vec![0.0; n], vec![0.0; n]);
        for i in 0..n {
            let delta = 0.05 + 0.3 * rng.next_f64();
            let u = rng.next_f64();
            lo[i] = if u < 0.1 { 0.0 } else { -delta };
            hi[i] = if u > 0.9 { 0.0 } else { delta };
        }
        let rows = (0..m)
            .map(|_| {
                let w = (rng.next_u64() % BLOCKS as u64) as usize;
                let parts = if w + 1 < BLOCKS && rng.next_f64() < 0.5 {
                    vec![(w, 0.5), (w + 1, 0.5)]
                } else {
                    vec![(w, 1.0)]
                };
                Row {
                    value: -0.01 + 0.06 * rng.next_f64(),
                    grad: (0..DOF).map(|_| 0.5 * rng.next_normal()).collect(),
                    parts,
                }
            })
            .collect();
        Qp {
            model: Model {
                grad,
                hess,
                dense_off: true,
            },
            bounds: Bounds {
                lo,
                hi,
                by_trust: vec![(false, false); n],
            },
            rows,
            mu,
        }
    }

    /// The QP's objective with the slacks eliminated: s_r = max(0, c_r - a_r^T d).
    fn objective(qp: &Qp, d: &[f64]) -> f64 {
        let mut bd = vec![0.0; d.len()];
        qp.model.hess.mul(d, &mut bd, &mut DVector::zeros(DOF));
        let penalty: f64 = qp
            .rows
            .iter()
            .map(|r| (MARGIN - r.value - row_dot(r, DOF, d)).max(0.0))
            .sum();
        dot(&qp.model.grad, d) + 0.5 * dot(&bd, d) + qp.mu * penalty
    }

    fn solve_both(qp: &Qp) -> (Vec<f64>, Vec<f64>) {
        let rows = Rows {
            rows: &qp.rows,
            margin: MARGIN,
            mu: qp.mu,
        };
        let mut ipm = Ipm::new(DOF, BLOCKS);
        let ours = ipm
            .solve(
                &qp.model.grad,
                &qp.model.hess,
                &qp.bounds.lo,
                &qp.bounds.hi,
                Some(&rows),
            )
            .expect("the interior-point method converges");
        let settings = DefaultSettingsBuilder::default().verbose(false).build().unwrap();
        let mut data = QpData::new(DOF, BLOCKS);
        let theirs = clarabel_qp(&qp.model, &qp.bounds, Some(&rows), &settings, &mut data)
            .expect("Clarabel solves it");
        (ours, theirs)
    }

    /// max_i |d_i - clamp(d_i - (B d + g)_i, lo_i, hi_i)|: zero exactly at the
    /// box QP's minimiser.
    fn projected_gradient(qp: &Qp, d: &[f64]) -> f64 {
        let mut r = vec![0.0; d.len()];
        qp.model.hess.mul(d, &mut r, &mut DVector::zeros(DOF));
        (0..d.len()).fold(0.0f64, |a, i| {
            let v = d[i];
            a.max((v - (v - r[i] - qp.model.grad[i]).clamp(qp.bounds.lo[i], qp.bounds.hi[i])).abs())
        })
    }

    /// Solves `qp` both ways and checks ours is no worse than Clarabel's
    /// objective (to `slack`, relative), equal to `close`, and its step within
    /// 1e-4 (Clarabel stops at 1e-8 on the gap, which leaves its steps about
    /// 1e-5 from the optimum here); returns our step.
    fn agrees_with_clarabel(qp: &Qp, slack: f64, close: f64, what: &str) -> Vec<f64> {
        let (ours, theirs) = solve_both(qp);
        let (fo, ft) = (objective(qp, &ours), objective(qp, &theirs));
        assert!(
            fo <= ft + slack * (1.0 + ft.abs()),
            "{what}: {fo} vs Clarabel {ft}"
        );
        assert!((fo - ft).abs() < close * (1.0 + ft.abs()), "{what}: {fo} vs {ft}");
        let diff = ours
            .iter()
            .zip(&theirs)
            .fold(0.0f64, |a, (x, y)| a.max((x - y).abs()));
        assert!(diff < 1e-4, "{what}: steps differ by {diff}");
        ours
    }

    #[test]
    fn it_agrees_with_clarabel_on_random_box_qps() {
        let mut rng = SplitMix64(11);
        for k in 0..40 {
            let qp = random_qp(&mut rng, 0, 0.0);
            let ours = agrees_with_clarabel(&qp, 1e-9, 1e-7, &format!("problem {k}"));
            // Ours is also checked against first-order optimality directly.
            let scale = 1.0 + qp.model.grad.iter().fold(0.0f64, |a, g| a.max(g.abs()));
            let pg = projected_gradient(&qp, &ours);
            assert!(pg < 1e-6 * scale, "problem {k}: projected gradient {pg}");
            assert!(ours
                .iter()
                .zip(qp.bounds.lo.iter().zip(&qp.bounds.hi))
                .all(|(v, (l, h))| l <= v && v <= h));
        }
    }

    #[test]
    fn it_agrees_with_clarabel_with_collision_rows() {
        let mut rng = SplitMix64(12);
        for k in 0..40 {
            let mu = [10.0, 1e3, 1e5][k % 3];
            let m = 1 + (rng.next_u64() % 40) as usize;
            let qp = random_qp(&mut rng, m, mu);
            agrees_with_clarabel(&qp, 1e-8, 1e-6, &format!("problem {k} (m = {m}, mu = {mu})"));
        }
    }

    #[test]
    fn an_interior_minimiser_is_the_newton_step() {
        let mut rng = SplitMix64(13);
        let mut qp = random_qp(&mut rng, 0, 0.0);
        qp.bounds.lo.fill(-1e3);
        qp.bounds.hi.fill(1e3);
        let mut ipm = Ipm::new(DOF, BLOCKS);
        let d = ipm
            .solve(&qp.model.grad, &qp.model.hess, &qp.bounds.lo, &qp.bounds.hi, None)
            .unwrap();
        let g = DVector::from_column_slice(&qp.model.grad);
        let want = -dense(&qp.model.hess).cholesky().unwrap().solve(&g);
        for (a, b) in d.iter().zip(want.iter()) {
            assert!((a - b).abs() < 1e-10 * (1.0 + b.abs()), "{a} vs {b}");
        }
    }
}
