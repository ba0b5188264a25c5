//! The linear systems of the averaging steps: symmetric positive definite normal equations in three
//! unknowns per view, the first view held at zero (the gauge), solved by faer's sparse Cholesky. A
//! reweighting loop solves one pattern many times with new values, so [`Solver`] keeps the pattern's
//! ordering and symbolic factorisation from one solve to the next.

use faer::sparse::linalg::solvers::{Llt, SymbolicLlt};
use faer::sparse::{Argsort, Pair, SparseColMat, SymbolicSparseColMat};
use faer::{Mat, Side};
use nalgebra::Vector3;

/// The column of view `v`'s first unknown (`None` for the held first view).
pub(crate) fn column(v: usize) -> Option<usize> {
    (v > 0).then(|| 3 * (v - 1))
}

/// The entries of a sparse matrix, summed where they repeat; the pattern is the positions added, zeros
/// included, so that it does not change with the values.
#[derive(Default)]
pub(crate) struct Entries {
    positions: Vec<Pair<usize, usize>>,
    values: Vec<f64>,
}

impl Entries {
    /// Adds `val` at (`row`, `col`).
    pub(crate) fn add(&mut self, row: usize, col: usize, val: f64) {
        self.positions.push(Pair { row, col });
        self.values.push(val);
    }
}

/// The pattern of the last solve, with what can be reused while it stays the same.
struct Pattern {
    positions: Vec<Pair<usize, usize>>,
    symbolic: SymbolicSparseColMat<usize>,
    argsort: Argsort<usize>,
    llt: SymbolicLlt<usize>,
}

/// Solves the systems of a reweighting loop (see the module doc).
#[derive(Default)]
pub(crate) struct Solver {
    pattern: Option<Pattern>,
}

impl Solver {
    /// Solves `A x = rhs` (`entries` the entries of A, both triangles; `rhs` one column of `3 (n − 1)`
    /// rows) and returns each of the `n` views' three unknowns, zero for the first; `None` when A is
    /// not positive definite or the solution is not finite.
    pub(crate) fn solve(
        &mut self,
        n: usize,
        entries: Entries,
        rhs: &Mat<f64>,
    ) -> Option<Vec<Vector3<f64>>> {
        let unknowns = 3 * n.saturating_sub(1);
        let Entries { positions, values } = entries;
        let reusable = self.pattern.as_ref().is_some_and(|p| {
            p.positions.len() == positions.len()
                && p.symbolic.nrows() == unknowns
                && p.positions
                    .iter()
                    .zip(&positions)
                    .all(|(a, b)| a.row == b.row && a.col == b.col)
        });
        if !reusable {
            let (symbolic, argsort) =
                SymbolicSparseColMat::try_new_from_indices(unknowns, unknowns, &positions).ok()?;
            let llt = SymbolicLlt::try_new(symbolic.as_ref(), Side::Lower).ok()?;
            self.pattern = Some(Pattern {
                positions,
                symbolic,
                argsort,
                llt,
            });
        }
        let pattern = self.pattern.as_ref()?;
        let matrix =
            SparseColMat::new_from_argsort(pattern.symbolic.clone(), &pattern.argsort, &values)
                .ok()?;
        let llt =
            Llt::try_new_with_symbolic(pattern.llt.clone(), matrix.as_ref(), Side::Lower).ok()?;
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
}
