//! Small dense linear algebra: fixed-size solves for the RANSAC inner loop
//! (hand-written: faer's per-call overhead is about 200x a 3 x 3 solve, see
//! CANDLE-NOTES.md), and faer for the N x D least-squares refit and the
//! symmetric eigen-decomposition of the direction scatter.

use faer::dyn_stack::{MemBuffer, MemStack, StackReq};
use faer::linalg::qr::no_pivoting::{factor, solve};
use faer::{Mat, Par};

pub(crate) type V3 = [f64; 3];
pub(crate) type M3 = [[f64; 3]; 3];

pub(crate) fn dot3(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

pub(crate) fn cross3(a: V3, b: V3) -> V3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

pub(crate) fn mat_vec3(m: &M3, v: V3) -> V3 {
    [dot3(m[0], v), dot3(m[1], v), dot3(m[2], v)]
}

pub(crate) fn transpose3(m: &M3) -> M3 {
    let mut t = [[0.0; 3]; 3];
    for (i, row) in m.iter().enumerate() {
        for (j, v) in row.iter().enumerate() {
            t[j][i] = *v;
        }
    }
    t
}

pub(crate) fn mat_mul3(a: &M3, b: &M3) -> M3 {
    let mut c = [[0.0; 3]; 3];
    for (i, row) in c.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    c
}

/// `a + b`.
pub(crate) fn add3(a: &M3, b: &M3) -> M3 {
    let mut c = *a;
    for (row, brow) in c.iter_mut().zip(b) {
        for (v, w) in row.iter_mut().zip(brow) {
            *v += w;
        }
    }
    c
}

/// `a - b`.
pub(crate) fn sub3(a: &M3, b: &M3) -> M3 {
    let mut c = *a;
    for (row, brow) in c.iter_mut().zip(b) {
        for (v, w) in row.iter_mut().zip(brow) {
            *v -= w;
        }
    }
    c
}

/// `(m + m^T) / 2`.
pub(crate) fn symmetric(m: &M3) -> M3 {
    let mut s = *m;
    for i in 0..3 {
        for j in 0..3 {
            s[i][j] = 0.5 * (m[i][j] + m[j][i]);
        }
    }
    s
}

/// Solves `a x = b` for a small fixed size by Gaussian elimination with
/// partial pivoting; returns `x` and `|det a|`, or `None` when a pivot is
/// exactly zero or the result is not finite.
#[inline]
pub(crate) fn solve_small<const D: usize>(
    mut a: [[f64; D]; D],
    mut b: [f64; D],
) -> Option<([f64; D], f64)> {
    let mut det = 1.0;
    for col in 0..D {
        let mut piv = col;
        for row in col + 1..D {
            if a[row][col].abs() > a[piv][col].abs() {
                piv = row;
            }
        }
        if a[piv][col] == 0.0 {
            return None;
        }
        a.swap(col, piv);
        b.swap(col, piv);
        det *= a[col][col];
        for row in col + 1..D {
            let f = a[row][col] / a[col][col];
            for k in col..D {
                a[row][k] -= f * a[col][k];
            }
            b[row] -= f * b[col];
        }
    }
    let mut x = [0.0; D];
    for row in (0..D).rev() {
        let mut s = b[row];
        for k in row + 1..D {
            s -= a[row][k] * x[k];
        }
        x[row] = s / a[row][row];
    }
    x.iter().all(|v| v.is_finite()).then_some((x, det.abs()))
}

/// The inverse of a small symmetric positive definite matrix, or `None` when
/// it is singular.
pub(crate) fn inverse_small<const D: usize>(a: [[f64; D]; D]) -> Option<[[f64; D]; D]> {
    let mut inv = [[0.0; D]; D];
    for j in 0..D {
        let mut e = [0.0; D];
        e[j] = 1.0;
        let (col, _) = solve_small(a, e)?;
        for i in 0..D {
            inv[i][j] = col[i];
        }
    }
    Some(inv)
}

/// Whether a small symmetric matrix is positive definite (a Cholesky
/// factorisation that meets no non-positive pivot).
pub(crate) fn is_positive_definite<const D: usize>(a: [[f64; D]; D]) -> bool {
    let mut l = [[0.0; D]; D];
    for j in 0..D {
        let mut d = a[j][j];
        for k in 0..j {
            d -= l[j][k] * l[j][k];
        }
        if !(d > 0.0 && d.is_finite()) {
            return false;
        }
        l[j][j] = d.sqrt();
        for i in j + 1..D {
            let mut s = a[i][j];
            for k in 0..j {
                s -= l[i][k] * l[j][k];
            }
            l[i][j] = s / l[j][j];
        }
    }
    true
}

/// Eigenvalues (ascending) and unit eigenvectors (`vectors[k]` belongs to
/// `values[k]`) of a symmetric 3 x 3 matrix, by cyclic Jacobi rotations.
/// Written out because it runs several times a scan, where a general
/// solver's set-up costs more than the arithmetic.
pub(crate) fn sym_eigen3(m: &M3) -> Option<(V3, [V3; 3])> {
    if m.iter().flatten().any(|v| !v.is_finite()) {
        return None;
    }
    let mut a = *m;
    // Columns of v are the eigenvectors.
    let mut v = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    let scale: f64 = a.iter().flatten().map(|x| x * x).sum::<f64>().sqrt();
    if scale == 0.0 {
        return Some(([0.0; 3], v));
    }
    for _sweep in 0..32 {
        let off = a[0][1] * a[0][1] + a[0][2] * a[0][2] + a[1][2] * a[1][2];
        if off.sqrt() <= 1e-15 * scale {
            break;
        }
        for (p, q) in [(0, 1), (0, 2), (1, 2)] {
            if a[p][q] == 0.0 {
                continue;
            }
            // The rotation that zeroes a[p][q] (Golub & Van Loan 8.5.2).
            let theta = (a[q][q] - a[p][p]) / (2.0 * a[p][q]);
            let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
            let t = if theta == 0.0 { 1.0 } else { t };
            let c = 1.0 / (t * t + 1.0).sqrt();
            let s = t * c;
            for k in 0..3 {
                let (akp, akq) = (a[k][p], a[k][q]);
                a[k][p] = c * akp - s * akq;
                a[k][q] = s * akp + c * akq;
            }
            for k in 0..3 {
                let (apk, aqk) = (a[p][k], a[q][k]);
                a[p][k] = c * apk - s * aqk;
                a[q][k] = s * apk + c * aqk;
            }
            for row in v.iter_mut() {
                let (vp, vq) = (row[p], row[q]);
                row[p] = c * vp - s * vq;
                row[q] = s * vp + c * vq;
            }
        }
    }
    let mut order = [0usize, 1, 2];
    order.sort_by(|&i, &j| a[i][i].total_cmp(&a[j][j]));
    let values = order.map(|k| a[k][k]);
    let vectors = order.map(|k| [v[0][k], v[1][k], v[2][k]]);
    Some((values, vectors))
}

/// Least squares `min |a x - b|` by Householder QR in faer, sequentially
/// (a parallel QR of a few hundred rows and 3 columns is 3-5x slower).
/// `row(i)` gives row `i` of `a` (with `D` columns) and `b[i]`, for `i < m`.
pub(crate) fn lstsq_qr<const D: usize>(
    m: usize,
    row: impl Fn(usize) -> ([f64; D], f64),
) -> Option<[f64; D]> {
    if m < D {
        return None;
    }
    let mut qr = Mat::<f64>::zeros(m, D);
    let mut rhs = Mat::<f64>::zeros(m, 1);
    for i in 0..m {
        let (a, b) = row(i);
        for (j, v) in a.iter().enumerate() {
            qr[(i, j)] = *v;
        }
        rhs[(i, 0)] = b;
    }
    // Unblocked Householder: for three columns faer's recommended block of
    // 3 took 8.9 us on 350 rows against 6.2 us unblocked (measured here).
    let block = 1;
    let mut coeff = Mat::<f64>::zeros(block, D);
    let par = Par::Seq;
    let req = StackReq::any_of(&[
        factor::qr_in_place_scratch::<f64>(m, D, block, par, Default::default()),
        solve::solve_lstsq_in_place_scratch::<f64>(m, D, block, 1, par),
    ]);
    let mut buf = MemBuffer::new(req);
    let stack = MemStack::new(&mut buf);
    factor::qr_in_place(qr.as_mut(), coeff.as_mut(), par, stack, Default::default());
    // R is the upper triangle of the factored matrix; the Householder basis
    // is its strict lower part with a unit diagonal.
    let mut r = Mat::<f64>::zeros(D, D);
    for i in 0..D {
        for j in i..D {
            r[(i, j)] = qr[(i, j)];
        }
    }
    if (0..D).any(|i| r[(i, i)] == 0.0) {
        return None;
    }
    for j in 0..D {
        for i in 0..j {
            qr[(i, j)] = 0.0;
        }
        qr[(j, j)] = 1.0;
    }
    solve::solve_lstsq_in_place(
        qr.as_ref(),
        coeff.as_ref(),
        r.as_ref(),
        rhs.as_mut(),
        par,
        stack,
    );
    let mut x = [0.0; D];
    for (i, v) in x.iter_mut().enumerate() {
        *v = rhs[(i, 0)];
    }
    x.iter().all(|v| v.is_finite()).then_some(x)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn solve_small_matches_known_solution() {
        let a = [[2.0, 1.0, 0.0], [1.0, 3.0, 1.0], [0.0, 1.0, 4.0]];
        let x = [1.0, -2.0, 0.5];
        let b = [0, 1, 2].map(|i| (0..3).map(|k| a[i][k] * x[k]).sum::<f64>());
        let (got, det) = solve_small(a, b).unwrap();
        for k in 0..3 {
            assert!((got[k] - x[k]).abs() < 1e-12);
        }
        assert!((det - 18.0).abs() < 1e-12);
    }

    #[test]
    fn positive_definiteness_by_cholesky() {
        assert!(is_positive_definite([[2.0, 1.0], [1.0, 2.0]]));
        assert!(!is_positive_definite([[1.0, 2.0], [2.0, 1.0]]));
        assert!(!is_positive_definite([[1.0, 0.0], [0.0, 0.0]]));
        assert!(!is_positive_definite([[f64::NAN, 0.0], [0.0, 1.0]]));
        assert!(is_positive_definite([
            [4.0, 1.0, 0.5],
            [1.0, 3.0, 0.2],
            [0.5, 0.2, 2.0]
        ]));
    }

    #[test]
    fn solve_small_rejects_singular() {
        assert!(solve_small([[1.0, 2.0], [2.0, 4.0]], [1.0, 2.0]).is_none_or(|(_, d)| d < 1e-12));
    }

    #[test]
    fn lstsq_qr_matches_normal_equations() {
        let a: Vec<[f64; 3]> = (0..40)
            .map(|i| {
                let t = i as f64;
                [t.sin(), (0.3 * t).cos(), 0.1 * t - 2.0]
            })
            .collect();
        let b: Vec<f64> = (0..40).map(|i| (i as f64 * 0.7).sin()).collect();
        let qr = lstsq_qr(a.len(), |i| (a[i], b[i])).unwrap();
        let mut m = [[0.0; 3]; 3];
        let mut r = [0.0; 3];
        for (row, &bi) in a.iter().zip(&b) {
            for i in 0..3 {
                r[i] += row[i] * bi;
                for j in 0..3 {
                    m[i][j] += row[i] * row[j];
                }
            }
        }
        let (ne, _) = solve_small(m, r).unwrap();
        for k in 0..3 {
            assert!((qr[k] - ne[k]).abs() < 1e-9, "{qr:?} vs {ne:?}");
        }
    }

    #[test]
    fn sym_eigen3_matches_faer() {
        let m = [[4.0, 1.0, -0.3], [1.0, 3.0, 0.5], [-0.3, 0.5, 0.2]];
        let (vals, _) = sym_eigen3(&m).unwrap();
        let a = Mat::<f64>::from_fn(3, 3, |i, j| m[i][j]);
        let want = a.self_adjoint_eigenvalues(faer::Side::Lower).unwrap();
        for k in 0..3 {
            assert!((vals[k] - want[k]).abs() < 1e-12, "{vals:?} vs {want:?}");
        }
    }

    #[test]
    fn sym_eigen3_handles_diagonal_and_repeated() {
        let (vals, vecs) =
            sym_eigen3(&[[2.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]).unwrap();
        assert_eq!(vals, [1.0, 1.0, 2.0]);
        assert_eq!(vecs[2], [1.0, 0.0, 0.0]);
        assert!(sym_eigen3(&[[f64::NAN, 0.0, 0.0], [0.0; 3], [0.0; 3]]).is_none());
    }

    #[test]
    fn sym_eigen3_sorts_and_reconstructs() {
        let m = [[4.0, 1.0, 0.0], [1.0, 3.0, 0.5], [0.0, 0.5, 0.2]];
        let (vals, vecs) = sym_eigen3(&m).unwrap();
        assert!(vals[0] <= vals[1] && vals[1] <= vals[2]);
        for k in 0..3 {
            let mv = mat_vec3(&m, vecs[k]);
            for i in 0..3 {
                assert!((mv[i] - vals[k] * vecs[k][i]).abs() < 1e-12);
            }
        }
    }
}
