//! The block-tridiagonal Hessian of the planner's model: the convexity
//! test (block Cholesky), products, and the sparse upper triangle for Clarabel.

use clarabel::algebra::CscMatrix;
use nalgebra::{DMatrix, DVector, DVectorView, DVectorViewMut, SymmetricEigen};

/// A symmetric block-tridiagonal matrix over the interior waypoints: `diag[i]`
/// is block (i, i), `off[i]` block (i, i + 1) (its transpose is (i + 1, i)).
pub(super) struct BlockTridiagonal {
    pub(super) diag: Vec<DMatrix<f64>>,
    pub(super) off: Vec<DMatrix<f64>>,
}

impl BlockTridiagonal {
    /// Positive definite, by block Cholesky: S_0 = D_0, S_{i+1} = D_{i+1} - E_i^T S_i^-1 E_i.
    /// `scratch` holds four dof x dof matrices (S, X, E^T and E^T X), reused:
    /// the factorisation works in S's storage and hands it back. E^T X is the
    /// same gemm as `E.transpose() * X` (so the same rounding).
    pub(super) fn is_positive_definite(&self, scratch: &mut [DMatrix<f64>; 4]) -> bool {
        let [s, x, et, ex] = scratch;
        s.copy_from(&self.diag[0]);
        for i in 0..self.diag.len() {
            let Some(chol) = std::mem::replace(s, DMatrix::zeros(0, 0)).cholesky() else {
                // S's storage went with the failed factorisation.
                *s = DMatrix::zeros(self.diag[0].nrows(), self.diag[0].ncols());
                return false;
            };
            if i + 1 < self.diag.len() {
                x.copy_from(&self.off[i]);
                chol.solve_mut(x);
                self.off[i].transpose_to(et);
                ex.gemm(1.0, et, x, 0.0);
                *s = chol.unpack_dirty();
                s.copy_from(&self.diag[i + 1]);
                *s -= &*ex;
            } else {
                *s = chol.unpack_dirty();
            }
        }
        true
    }

    /// out = M v, with `tmp` (dof values) as scratch. The same products and
    /// sums, in the same order, as `D v_i + E v_(i+1) + E^T v_(i-1)` on owned vectors.
    pub(super) fn mul(&self, v: &[f64], out: &mut [f64], tmp: &mut DVector<f64>) {
        let dof = self.diag[0].nrows();
        let block = |i: usize| DVectorView::from_slice(&v[i * dof..(i + 1) * dof], dof);
        for i in 0..self.diag.len() {
            let mut y = DVectorViewMut::from_slice(&mut out[i * dof..(i + 1) * dof], dof);
            y.gemv(1.0, &self.diag[i], &block(i), 0.0);
            if i + 1 < self.diag.len() {
                tmp.gemv(1.0, &self.off[i], &block(i + 1), 0.0);
                y += &*tmp;
            }
            if i > 0 {
                tmp.gemv_tr(1.0, &self.off[i - 1], &block(i - 1), 0.0);
                y += &*tmp;
            }
        }
    }

    /// The upper triangle as CSC. With `dense_off` false the off-diagonal
    /// blocks are known to be diagonal and only their diagonals are stored.
    /// Written into `out`, whose vectors keep their capacity from call to call.
    pub(super) fn upper_csc_into(&self, dense_off: bool, out: &mut CscMatrix<f64>) {
        let dof = self.diag[0].nrows();
        let n = dof * self.diag.len();
        (out.m, out.n) = (n, n);
        let CscMatrix {
            colptr,
            rowval,
            nzval,
            ..
        } = out;
        colptr.clear();
        rowval.clear();
        nzval.clear();
        colptr.push(0);
        for i in 0..self.diag.len() {
            for j in 0..dof {
                if i > 0 {
                    let e = &self.off[i - 1];
                    if dense_off {
                        for r in 0..dof {
                            rowval.push((i - 1) * dof + r);
                            nzval.push(e[(r, j)]);
                        }
                    } else {
                        rowval.push((i - 1) * dof + j);
                        nzval.push(e[(j, j)]);
                    }
                }
                for r in 0..=j {
                    rowval.push(i * dof + r);
                    nzval.push(self.diag[i][(r, j)]);
                }
                colptr.push(rowval.len());
            }
        }
    }
}

/// The nearest positive semidefinite matrix (negative eigenvalues zeroed).
pub(super) fn psd_part(h: &DMatrix<f64>) -> DMatrix<f64> {
    let eig = SymmetricEigen::new(h.clone());
    if eig.eigenvalues.iter().all(|&l| l >= 0.0) {
        return h.clone();
    }
    let l = eig.eigenvalues.map(|l| l.max(0.0));
    &eig.eigenvectors * DMatrix::from_diagonal(&l) * eig.eigenvectors.transpose()
}

/// A symmetric positive definite block-tridiagonal matrix in flat column-major
/// dof x dof blocks (`diag[i]` block (i, i), `off[i]` block (i, i + 1)), and its
/// Cholesky factor in the same storage: M = L L^T with diagonal blocks L_i
/// (lower triangular) and below them W_i^T, where L_i W_i = off_i. This is the
/// interior-point solver's linear algebra: O(N dof^3) per factorisation where
/// a general sparse LDL pays for its ordering and symbolic set-up.
pub(super) struct BandedSpd {
    pub(super) dof: usize,
    pub(super) diag: Vec<f64>,
    pub(super) off: Vec<f64>,
}

impl BandedSpd {
    pub(super) fn new(dof: usize, blocks: usize) -> Self {
        Self {
            dof,
            diag: vec![0.0; blocks * dof * dof],
            off: vec![0.0; blocks.saturating_sub(1) * dof * dof],
        }
    }

    fn blocks(&self) -> usize {
        self.diag.len() / (self.dof * self.dof)
    }

    /// Factor in place: S_i = D_i - W_{i-1}^T W_{i-1} = L_i L_i^T, W_i = L_i^-1 E_i.
    /// False when a pivot is not positive (the matrix is not positive definite).
    pub(super) fn factor(&mut self) -> bool {
        let n = self.dof;
        let b2 = n * n;
        let nb = self.blocks();
        for i in 0..nb {
            let l = &mut self.diag[i * b2..(i + 1) * b2];
            if i > 0 {
                let w = &self.off[(i - 1) * b2..i * b2];
                // Lower triangle only: that is all the factorisation reads.
                for c in 0..n {
                    for r in c..n {
                        let dot: f64 = (0..n).map(|k| w[r * n + k] * w[c * n + k]).sum();
                        l[c * n + r] -= dot;
                    }
                }
            }
            if !cholesky_lower(l, n) {
                return false;
            }
            if i + 1 < nb {
                let w = &mut self.off[i * b2..(i + 1) * b2];
                for c in 0..n {
                    forward(l, n, &mut w[c * n..(c + 1) * n]);
                }
            }
        }
        true
    }

    /// Solve M x = b in place with the factor from `factor`.
    pub(super) fn solve(&self, b: &mut [f64]) {
        let n = self.dof;
        let b2 = n * n;
        let nb = self.blocks();
        for i in 0..nb {
            if i > 0 {
                let w = &self.off[(i - 1) * b2..i * b2];
                let (done, rest) = b.split_at_mut(i * n);
                let y = &done[(i - 1) * n..];
                for (r, v) in rest[..n].iter_mut().enumerate() {
                    *v -= (0..n).map(|k| w[r * n + k] * y[k]).sum::<f64>();
                }
            }
            forward(&self.diag[i * b2..(i + 1) * b2], n, &mut b[i * n..(i + 1) * n]);
        }
        for i in (0..nb).rev() {
            if i + 1 < nb {
                let w = &self.off[i * b2..(i + 1) * b2];
                let (head, done) = b.split_at_mut((i + 1) * n);
                let x = &done[..n];
                for (k, v) in head[i * n..].iter_mut().enumerate() {
                    *v -= (0..n).map(|c| w[c * n + k] * x[c]).sum::<f64>();
                }
            }
            backward(&self.diag[i * b2..(i + 1) * b2], n, &mut b[i * n..(i + 1) * n]);
        }
    }
}

/// Cholesky factor of the lower triangle of the column-major n x n `a`, in place.
fn cholesky_lower(a: &mut [f64], n: usize) -> bool {
    for j in 0..n {
        let s = a[j * n + j] - (0..j).map(|k| a[k * n + j] * a[k * n + j]).sum::<f64>();
        if !(s > 0.0 && s.is_finite()) {
            return false;
        }
        let p = s.sqrt();
        a[j * n + j] = p;
        for i in j + 1..n {
            let dot: f64 = (0..j).map(|k| a[k * n + i] * a[k * n + j]).sum();
            a[j * n + i] = (a[j * n + i] - dot) / p;
        }
    }
    true
}

/// x <- L^-1 x for the lower-triangular column-major L.
fn forward(l: &[f64], n: usize, x: &mut [f64]) {
    for i in 0..n {
        let dot: f64 = (0..i).map(|k| l[k * n + i] * x[k]).sum();
        x[i] = (x[i] - dot) / l[i * n + i];
    }
}

/// x <- L^-T x.
fn backward(l: &[f64], n: usize, x: &mut [f64]) {
    for i in (0..n).rev() {
        let dot: f64 = (i + 1..n).map(|k| l[i * n + k] * x[k]).sum();
        x[i] = (x[i] - dot) / l[i * n + i];
    }
}
