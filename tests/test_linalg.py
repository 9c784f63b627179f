"""Adjugate, exact gradient step and small expm against independent references."""

import numpy as np
import pytest
import scipy.linalg

from powerbalance.linalg import adjugate, det_adj, exact_gradient_step, expm_small, phi1_times


@pytest.mark.parametrize("p", [1, 2, 3, 4, 6])
def test_adjugate_matches_det_inv_when_regular(rng, p):
    A = rng.normal(size=(p, p)) + p * np.eye(p)
    d, adj = det_adj(A)
    assert d == pytest.approx(np.linalg.det(A), rel=1e-12)
    np.testing.assert_allclose(adj, np.linalg.det(A) * np.linalg.inv(A), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("p", [2, 3, 4, 5])
def test_adjugate_finite_and_exact_when_singular(rng, p):
    B = rng.normal(size=(p, p - 1))
    A = B @ rng.normal(size=(p - 1, p))  # rank p - 1
    d, adj = det_adj(A)
    assert np.all(np.isfinite(adj))
    assert abs(d) < 1e-10
    np.testing.assert_allclose(adj @ A, d * np.eye(p), atol=1e-9)
    assert np.linalg.norm(adj) > 1e-6  # rank p-1: adjugate is rank one, not zero


def test_adjugate_of_half_excited_two_by_two():
    # I - Phi with Phi = diag(1, 0.61): one direction unexcited
    A = np.eye(2) - np.diag([1.0, 0.61])
    np.testing.assert_allclose(adjugate(A), np.diag([0.39, 0.0]), atol=1e-15)
    assert det_adj(A)[0] == 0.0


def test_adjugate_rejects_non_square():
    with pytest.raises(ValueError, match="square"):
        adjugate(np.ones((2, 3)))


def _reference_step(theta, Phi, y, omega, gh):
    """Solve the held-signal linear ODE by the exponential of its augmented matrix."""
    p, m = omega.shape
    M = -gh * omega @ omega.T
    aug = np.zeros((p + 1, p + 1))
    aug[:p, :p] = M
    aug[:p, p] = gh * omega @ y
    E = scipy.linalg.expm(aug)
    return E[:p, :p] @ theta + E[:p, p], E[:p, :p] @ Phi


@pytest.mark.parametrize("m", [1, 2, 3])
@pytest.mark.parametrize("gh", [1e-6, 0.3, 50.0])
def test_exact_gradient_step_matches_expm(rng, m, gh):
    p = 4
    theta, Phi = rng.normal(size=p), rng.normal(size=(p, p))
    y, omega = rng.normal(size=m), rng.normal(size=(p, m))
    ref_t, ref_P = _reference_step(theta, Phi, y, omega, gh)
    exact_gradient_step(theta, Phi, y, omega, gh)
    np.testing.assert_allclose(theta, ref_t, rtol=1e-9, atol=1e-11)
    np.testing.assert_allclose(Phi, ref_P, rtol=1e-9, atol=1e-11)


def test_exact_gradient_step_zero_regressor_is_identity():
    theta, Phi = np.array([1.0, -2.0]), np.eye(2)
    exact_gradient_step(theta, Phi, np.array([3.0]), np.zeros((2, 1)), 10.0)
    assert theta.tolist() == [1.0, -2.0] and Phi.tolist() == np.eye(2).tolist()


def test_expm_small_and_phi1(rng):
    for scale in (1e-3, 1.0, 40.0):
        A = scale * rng.normal(size=(3, 3))
        np.testing.assert_allclose(expm_small(A), scipy.linalg.expm(A), rtol=1e-11, atol=1e-13)
    J = np.array([[-2.0, 1.0], [0.0, -5.0]])
    v = np.array([1.0, 2.0])
    h = 0.7
    ref = np.linalg.solve(J, (scipy.linalg.expm(h * J) - np.eye(2)) @ v)
    np.testing.assert_allclose(phi1_times(J, v, h), ref, rtol=1e-12)
    # singular J: phi1(0) = 1
    np.testing.assert_allclose(phi1_times(np.zeros((2, 2)), v, h), h * v, rtol=1e-15)


@pytest.mark.parametrize("p", [1, 2, 3, 5, 8])
def test_sym_eig_into_decomposes_graded_psd_matrices(p):
    from powerbalance.linalg import sym_eig_into

    rng = np.random.default_rng(p)
    for _ in range(20):
        B = rng.standard_normal((p, p)) * rng.lognormal(0, 3, size=(p, 1))
        A = B @ B.T
        a, lam, V = A.ravel().copy(), np.zeros(p), np.zeros(p * p)
        sym_eig_into(a, p, lam, V)
        V = V.reshape(p, p)
        assert np.abs(V.T @ V - np.eye(p)).max() < 1e-13
        assert np.abs(V @ np.diag(lam) @ V.T - A).max() < 1e-13 * np.abs(A).max()


def test_spectral_mixing_is_accurate_on_graded_matrices():
    """Delta = det M / det(M + psi I) against 60-digit arithmetic (LAPACK's eigh was off by up to 2.4 % here)."""
    mp = pytest.importorskip("mpmath")
    from powerbalance.estimators import _kernels_ext as KX

    mp.mp.dps = 60
    rng = np.random.default_rng(0)
    worst = 0.0
    for p in (2, 3, 5, 8):
        for _ in range(10):
            B = rng.standard_normal((p, p)) * rng.lognormal(0, 3, size=(p, 1))
            A = B @ B.T
            d = KX.spectral_mixing(A, rng.standard_normal(p), 1.0, 1e-3, True, np.zeros(p))
            Am = mp.matrix(A.tolist())
            exact = mp.det(Am) / mp.det(Am + mp.mpf("1e-3") * mp.eye(p))
            worst = max(worst, float(abs(d - exact) / abs(exact)))
    assert worst < 1e-9


def test_spectral_mixing_large_p_path_agrees():
    """Above p = 12 the sampled face mixes through LAPACK; on a well-conditioned M both paths agree."""
    from powerbalance.estimators import _fields as F
    from powerbalance.estimators import _kernels_ext as KX

    rng = np.random.default_rng(1)
    p = 16
    B = rng.standard_normal((p, 3 * p))
    A, N = B @ B.T, rng.standard_normal(p)
    c1, c2 = np.zeros(p), np.zeros(p)
    d1 = KX.spectral_mixing(A, N, 1.0, 0.5, True, c1)
    d2 = F.spectral_mixing_flat(A.ravel(), N, 1.0, 0.5, True, p, c2, np.zeros(F.SCRATCH(p)))
    assert d1 == pytest.approx(d2, rel=1e-10)
    np.testing.assert_allclose(c1, c2, rtol=1e-8, atol=1e-12)


@pytest.mark.parametrize("scale", [1e-6, 0.1, 0.45, 0.5, 0.55, 3.0, 40.0])
@pytest.mark.parametrize("q", [1, 2, 4])
def test_phi1_vector_series_and_scaled_expm_agree_with_scipy(q, scale, rng):
    """Both branches of phi1_times (the vector series for ||h J||_1 <= 1/2, the augmented expm above)."""
    from scipy.linalg import expm

    for _ in range(10):
        J = rng.normal(size=(q, q))
        v = rng.normal(size=q)
        h = scale / np.abs(J).sum(axis=0).max()
        A = np.zeros((q + 1, q + 1))
        A[:q, :q], A[:q, q] = h * J, h * v
        ref = expm(A)[:q, q]
        tol = 2e-15 if scale <= 0.5 else 1e-11
        np.testing.assert_allclose(phi1_times(J, v, h), ref, rtol=0, atol=tol * np.abs(ref).max())


def _svd_adjugate(A):
    """Reference: ``adj(A) = det(U) det(V) V diag(prod_{j != k} s_j) U^T`` from numpy's SVD."""
    U, s, Vt = np.linalg.svd(A)
    sign = np.linalg.det(U) * np.linalg.det(Vt)
    cof = np.array([np.prod(np.delete(s, k)) for k in range(s.size)])
    return sign * np.prod(s), sign * (Vt.T * cof) @ U.T


@pytest.mark.parametrize("p", [4, 5, 6, 8])
@pytest.mark.parametrize("rank", ["full", "p-1", "p-2", "zero", "unexcited"])
def test_lu_adjugate_matches_svd_reference(rng, p, rank):
    from powerbalance.linalg import det_adj_lu_into

    if rank == "full":
        A = rng.normal(size=(p, p))
    elif rank == "p-1":
        A = rng.normal(size=(p, p - 1)) @ rng.normal(size=(p - 1, p))
    elif rank == "p-2":
        A = rng.normal(size=(p, p - 2)) @ rng.normal(size=(p - 2, p))
    elif rank == "zero":
        A = np.zeros((p, p))
    else:                                   # G+D's I - Phi with one direction never excited: an exact zero row
        A = np.eye(p) - np.diag(np.r_[1.0, rng.uniform(0.1, 0.9, p - 1)])
        A[1:, 0] = rng.normal(size=p - 1)
    W = np.full((p + 2, p), np.nan)
    W[:p] = A
    adj = np.full((p, p), np.nan)
    d = det_adj_lu_into(W, adj)
    d_ref, adj_ref = _svd_adjugate(A)
    assert np.all(np.isfinite(adj)) and np.isfinite(d)
    assert d == pytest.approx(d_ref, rel=1e-10, abs=1e-12)
    scale = max(1.0, np.abs(A).max()) ** (p - 1)
    np.testing.assert_allclose(adj, adj_ref, rtol=1e-9, atol=1e-11 * scale)
    np.testing.assert_allclose(adj @ A, d * np.eye(p), atol=1e-10 * scale)
    if rank == "zero":
        assert np.all(adj == 0.0) and d == 0.0       # exact zeros, not rounding noise
    if rank in ("p-1", "unexcited"):
        assert np.linalg.norm(adj) > 1e-6            # rank one, not zero
    d2, adj2 = det_adj(A)                            # the allocating form runs the same factorisation
    assert d2 == d and np.array_equal(adj2, adj)


def _graded(rng, p, cond):
    """``D C D``: ``C`` with eigenvalues geometric from 1 to ``1/cond``, ``D`` spanning eight decades."""
    Q, _ = np.linalg.qr(rng.standard_normal((p, p)))
    C = Q @ np.diag(np.geomspace(1.0, 1.0 / cond, p)) @ Q.T
    D = np.diag(10.0 ** rng.uniform(-4.0, 4.0, p))
    A = D @ C @ D
    return 0.5 * (A + A.T)


def test_mixing_is_accurate_relative_to_the_scaled_condition():
    """Both paths of spectral_mixing_flat (Cholesky above CHOLESKY_GATE, Jacobi below) against 50-digit arithmetic
    on graded matrices: Delta and calY to a few eps times the condition of M scaled to a unit diagonal. Jacobi
    stopped by a rule relative to ||A||_F (not to the diagonal) was off by factors up to ~1e4 here."""
    mp = pytest.importorskip("mpmath")
    from powerbalance.estimators import _fields as F

    mp.mp.dps = 50
    rng = np.random.default_rng(3)
    worst = {"chol": 0.0, "jacobi": 0.0}     # relative error / (eps * cond)
    taken = {"chol": 0, "jacobi": 0}
    for _ in range(240):
        p = int(rng.choice([2, 3, 5]))
        cond = 10.0 ** rng.uniform(0.0, 12.0)
        A = _graded(rng, p, cond)
        N = rng.standard_normal(p)
        sat = bool(rng.integers(2))
        s, psi = (1.0, 10.0 ** rng.uniform(-6.0, 0.0)) if sat else (30.0, 0.0)
        path = "chol" if F.cholesky_mixing(A.ravel().copy(), N, s, psi, sat, p, np.zeros(p), np.zeros(p * p),
                                           np.zeros(p)) >= 0.0 else "jacobi"
        calY = np.zeros(p)
        d = F.spectral_mixing_flat(A.ravel().copy(), N, s, psi, sat, p, calY, np.zeros(F.SCRATCH(p)))
        Am = mp.matrix(A.tolist())
        exact = mp.det(Am) / mp.det(Am + mp.mpf(psi) * mp.eye(p)) if sat else mp.det(s * Am)
        cy = exact * (Am ** -1 * mp.matrix(N.tolist()))
        scaled = float(mp.det(Am) / mp.fprod([Am[i, i] for i in range(p)]))
        err = max([float(abs(d - exact) / abs(exact))] + [float(abs(calY[i] - cy[i]) / abs(cy[i])) for i in range(p)])
        taken[path] += 1
        worst[path] = max(worst[path], err / (2.2e-16 * cond))
        if path == "chol":
            assert scaled >= 0.5 * F.CHOLESKY_GATE and err < 1e-9 and err * scaled < 1e-13
    assert taken["chol"] > 50 and taken["jacobi"] > 50
    # measured over seeds 0-39: at most 45 (Cholesky) and 98 (Jacobi); this seed 5.9 and 0.36; the old rule: ~1e15
    assert worst["chol"] < 1000.0 and worst["jacobi"] < 1000.0, worst


@pytest.mark.parametrize("case", ["zero", "rank_one", "negative", "ill_conditioned", "s_nonpositive", "huge_range"])
def test_cholesky_mixing_declines_what_it_cannot_answer(case):
    """-1 (the eigen path answers) for a singular, indefinite, ill-conditioned or extreme M and for s <= 0; the
    answer of spectral_mixing_flat stays finite and equals the Jacobi path's."""
    from powerbalance.estimators import _fields as F
    from powerbalance.linalg import sym_eig_into

    p, s, psi = 3, 1.0, 1e-4
    v = np.array([1.0, 2.0, 3.0])
    A = {"zero": np.zeros((3, 3)), "rank_one": np.outer(v, v), "negative": np.diag([1.0, -1e-9, 2.0]),
         "ill_conditioned": np.outer(v, v) + 1e-9 * np.eye(3), "s_nonpositive": np.eye(3),
         "huge_range": np.diag([1e-300, 1.0, 1e300])}[case]
    if case == "s_nonpositive":
        s = 0.0
    N = np.array([0.3, -1.0, 2.0])
    assert F.cholesky_mixing(A.ravel().copy(), N, s, psi, True, p, np.zeros(p), np.zeros(9), np.zeros(p)) == -1.0
    calY = np.zeros(p)
    d = F.spectral_mixing_flat(A.ravel().copy(), N, s, psi, True, p, calY, np.zeros(F.SCRATCH(p)))
    assert np.isfinite(d) and np.all(np.isfinite(calY))
    a, lam, V, ref = A.ravel().copy(), np.zeros(p), np.zeros(9), np.zeros(p)
    sym_eig_into(a, p, lam, V)
    assert d == F.mix_from_eig(lam, V, N, s, psi, True, p, ref, np.zeros(p)) and calY.tolist() == ref.tolist()


@pytest.mark.parametrize("saturate", [True, False])
def test_mixing_of_a_nan_matrix_is_no_finite_update(saturate):
    """A NaN in M gives NaN (DREM) or no update (LS+D: Delta = 0, calY = 0), never a finite made-up mixing: the
    Jacobi rotations spread a NaN rather than skip it."""
    from powerbalance.estimators import _fields as F

    M = np.array([[1.0, np.nan, 0.5], [np.nan, 2.0, 0.1], [0.5, 0.1, 3.0]])
    calY = np.zeros(3)
    d = F.spectral_mixing_flat(M.ravel().copy(), np.array([1.0, 2.0, 3.0]), 1.0 if saturate else 30.0,
                               1e-3 if saturate else 0.0, saturate, 3, calY, np.zeros(F.SCRATCH(3)))
    if saturate:
        assert d == 0.0 and not np.any(calY)
    else:
        assert np.isnan(d)


def test_cholesky_and_jacobi_paths_agree_where_both_answer():
    """On well-conditioned M the two paths give the same Delta and calY to rounding (LS+D and DREM forms)."""
    from powerbalance.estimators import _fields as F
    from powerbalance.linalg import sym_eig_into

    rng = np.random.default_rng(4)
    for p in (1, 2, 3, 4, 6, 8):
        for sat, s, psi in ((True, 1.0, 0.3), (True, 2.5, 0.0), (True, 0.01, 5.0), (False, 30.0, 0.0)):
            B = rng.standard_normal((p, 2 * p + 1))
            A, N = B @ B.T, rng.standard_normal(p)
            c1 = np.zeros(p)
            d1 = F.cholesky_mixing(A.ravel().copy(), N, s, psi, sat, p, c1, np.zeros(p * p), np.zeros(p))
            assert d1 >= 0.0
            a, lam, V, c2 = A.ravel().copy(), np.zeros(p), np.zeros(p * p), np.zeros(p)
            sym_eig_into(a, p, lam, V)
            d2 = F.mix_from_eig(lam, V, N, s, psi, sat, p, c2, np.zeros(p))
            assert d1 == pytest.approx(d2, rel=1e-12)
            np.testing.assert_allclose(c1, c2, rtol=1e-10, atol=1e-13 * np.abs(c2).max())
