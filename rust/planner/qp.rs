//! One step of the planner: the box of joint limits and trust region, and
//! the QP over it (with the collision rows as l1 penalties when present),
//! solved by the structured interior-point method of `ipm`, with Clarabel
//! as the fallback.

use super::ipm::Rows;
use super::problem::{Bounds, Model, QpData};
use super::*;
use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, NonnegativeConeT, SolverStatus};

impl<'a> Problem<'a> {
    /// Bounds on the step d: joint limits of x + d intersected with |d| <= delta.
    /// Also says, per variable, whether its upper / lower bound is the trust region's.
    pub(super) fn step_bounds(&self, x: &[f64], delta: f64, b: &mut Bounds) {
        let dof = self.dof;
        let Bounds { lo, hi, by_trust } = b;
        for c in 0..x.len() {
            let (ql, qh) = self.limits[c % dof];
            let (room_lo, room_hi) = (ql - x[c], qh - x[c]);
            lo[c] = room_lo.max(-delta);
            hi[c] = room_hi.min(delta);
            by_trust[c] = (-delta > room_lo, delta < room_hi);
        }
    }

    /// argmin g^T d + 1/2 d^T B d over lo <= d <= hi (plus the collision
    /// rows' l1 penalties), by the structured interior-point method, or by
    /// Clarabel when that does not converge.
    pub(super) fn solve_qp(&self, model: &Model, bounds: &Bounds, qp: &mut QpData) -> Option<Vec<f64>> {
        let rows = self.collide.as_ref().map(|c| Rows {
            rows: &c.rows,
            margin: c.scene.margin(),
            mu: c.mu,
        });
        qp.ipm
            .solve(&model.grad, &model.hess, &bounds.lo, &bounds.hi, rows.as_ref())
            .or_else(|| clarabel_qp(model, bounds, rows.as_ref(), &self.settings, qp))
    }

    /// -(g^T d + 1/2 d^T B d): the improvement the model promises.
    pub(super) fn predicted(&mut self, model: &Model, d: &[f64]) -> f64 {
        model.hess.mul(d, &mut self.bd, &mut self.block);
        let lin: f64 = model.grad.iter().zip(d).map(|(g, v)| g * v).sum();
        let quad: f64 = self.bd.iter().zip(d).map(|(b, v)| b * v).sum();
        -(lin + 0.5 * quad)
    }
}

/// `solve_qp` by Clarabel. Clarabel copies its inputs, so `qp` (P, A and
/// b) is rebuilt in place each call and only A is left as it is: it
/// depends on n alone.
pub(super) fn clarabel_qp(
    model: &Model,
    bounds: &Bounds,
    rows: Option<&Rows>,
    settings: &DefaultSettings<f64>,
    qp: &mut QpData,
) -> Option<Vec<f64>> {
    if let Some(rows) = rows.filter(|r| !r.rows.is_empty()) {
        return clarabel_collide(rows, model, bounds, settings, qp);
    }
    let n = model.grad.len();
    let (lo, hi) = (&bounds.lo[..], &bounds.hi[..]);
    model.hess.upper_csc_into(model.dense_off, &mut qp.p);
    qp.b.clear();
    qp.b.extend(hi.iter().copied().chain(lo.iter().map(|v| -v)));
    let cones = [NonnegativeConeT(2 * n)];
    let mut solver = DefaultSolver::new(&qp.p, &model.grad, &qp.a, &qp.b, &cones, settings.clone()).ok()?;
    solver.solve();
    clamped_step(&solver, lo, hi)
}

/// The QP with the collision rows as l1 penalties: variables (d, s),
/// min g^T d + 1/2 d^T B d + mu sum s over lo <= d <= hi,
/// -grad . d - s <= value - margin and -s <= 0. Returns d.
fn clarabel_collide(
    c: &Rows,
    model: &Model,
    bounds: &Bounds,
    settings: &DefaultSettings<f64>,
    qp: &mut QpData,
) -> Option<Vec<f64>> {
    let n = model.grad.len();
    let m = c.rows.len();
    let dof = model.hess.diag[0].nrows();
    let (lo, hi) = (&bounds.lo[..], &bounds.hi[..]);
    model.hess.upper_csc_into(model.dense_off, &mut qp.p);
    let nnz = qp.p.rowval.len();
    qp.p.colptr.extend(std::iter::repeat_n(nnz, m));
    (qp.p.m, qp.p.n) = (n + m, n + m);
    // Rows touching each interior waypoint, in row order.
    let mut touching: Vec<Vec<(usize, f64)>> = vec![Vec::new(); model.hess.diag.len()];
    for (r, row) in c.rows.iter().enumerate() {
        for &(w, f) in &row.parts {
            touching[w].push((r, f));
        }
    }
    let (mut colptr, mut rowval, mut nzval) = (vec![0], Vec::new(), Vec::new());
    for col in 0..n {
        let (w, j) = (col / dof, col % dof);
        rowval.extend([col, n + col]);
        nzval.extend([1.0, -1.0]);
        for &(r, f) in &touching[w] {
            let v = -f * c.rows[r].grad[j];
            if v != 0.0 {
                rowval.push(2 * n + r);
                nzval.push(v);
            }
        }
        colptr.push(rowval.len());
    }
    for k in 0..m {
        rowval.extend([2 * n + k, 2 * n + m + k]);
        nzval.extend([-1.0, -1.0]);
        colptr.push(rowval.len());
    }
    let a = CscMatrix::new(2 * n + 2 * m, n + m, colptr, rowval, nzval);
    let b: Vec<f64> = hi
        .iter()
        .copied()
        .chain(lo.iter().map(|v| -v))
        .chain(c.rows.iter().map(|r| r.value - c.margin))
        .chain(std::iter::repeat_n(0.0, m))
        .collect();
    let q: Vec<f64> = model
        .grad
        .iter()
        .copied()
        .chain(std::iter::repeat_n(c.mu, m))
        .collect();
    let cones = [NonnegativeConeT(2 * n + 2 * m)];
    let mut solver = DefaultSolver::new(&qp.p, &q, &a, &b, &cones, settings.clone()).ok()?;
    solver.solve();
    clamped_step(&solver, lo, hi)
}

/// The step d of a solved QP (its first `lo.len()` variables) clamped into
/// [lo, hi], since interior-point solutions can sit a hair outside their
/// bounds; None when the solver failed or d is not finite.
fn clamped_step(solver: &DefaultSolver<f64>, lo: &[f64], hi: &[f64]) -> Option<Vec<f64>> {
    match solver.solution.status {
        SolverStatus::Solved | SolverStatus::AlmostSolved => {
            let mut d = solver.solution.x[..lo.len()].to_vec();
            for ((v, l), h) in d.iter_mut().zip(lo).zip(hi) {
                *v = v.clamp(*l, *h);
            }
            d.iter().all(|v| v.is_finite()).then_some(d)
        }
        _ => None,
    }
}
