//! The linear systems of the averaging steps: symmetric positive definite normal equations in three
//! unknowns per view, the first view held at zero (the gauge), solved by faer's sparse Cholesky.

use faer::sparse::{SparseColMat, Triplet};
use faer::{Mat, Side};
use nalgebra::Vector3;

/// The column of view `v`'s first unknown (`None` for the held first view).
pub(crate) fn column(v: usize) -> Option<usize> {
    (v > 0).then(|| 3 * (v - 1))
}

/// The entries of a sparse matrix, summed where they repeat.
#[derive(Default)]
pub(crate) struct Entries(Vec<Triplet<usize, usize, f64>>);

impl Entries {
    /// Adds `val` at (`row`, `col`).
    pub(crate) fn add(&mut self, row: usize, col: usize, val: f64) {
        if val != 0.0 {
            self.0.push(Triplet { row, col, val });
        }
    }
}

/// Solves `A x = rhs` (`entries` the entries of A, both triangles; `rhs` one column of `3 (n − 1)`
/// rows) and returns each of the `n` views' three unknowns, zero for the first; `None` when A is not
/// positive definite or the solution is not finite.
pub(crate) fn solve(n: usize, entries: Entries, rhs: &Mat<f64>) -> Option<Vec<Vector3<f64>>> {
    let unknowns = 3 * n.saturating_sub(1);
    let matrix =
        SparseColMat::<usize, f64>::try_new_from_triplets(unknowns, unknowns, &entries.0).ok()?;
    let llt = matrix.as_ref().sp_cholesky(Side::Lower).ok()?;
    let x = faer::linalg::solvers::Solve::solve(&llt, rhs.as_ref());
    let mut out = vec![Vector3::zeros(); n];
    for (v, w) in out.iter_mut().enumerate().skip(1) {
        let k = 3 * (v - 1);
        *w = Vector3::new(x[(k, 0)], x[(k + 1, 0)], x[(k + 2, 0)]);
    }
    out.iter()
        .all(|w| w.iter().all(|x| x.is_finite()))
        .then_some(out)
}
