"""The first stage of the partitioned scheme: G+D's Radau IIA step and mixing, driven by the signals' history."""

from __future__ import annotations

from ..linalg import det_adj_lu_into, det_adj_small_into
from .jit import _entry, _inline, _unpin
from .kernels import _lu_factor_at, _lu_inverse_at
from .rosenbrock import _err_norm


@_entry
def _delta_calY(b, p, theta_g0, bd, work):
    """``bd = (Delta, calY)`` of a first-stage state ``b = (theta_g, Phi)`` (eq. (aydelt)); ``work`` (2p + 2, p).

    The arithmetic of :func:`powerbalance.estimators._kernels.mixing`, on the flat layout.
    """
    I_Phi = work[:p]
    adj = work[p + 2:]
    for i in range(p):
        for j in range(p):
            I_Phi[i, j] = -b[p + i * p + j]
        I_Phi[i, i] += 1.0
    bd[0] = det_adj_small_into(I_Phi, adj) if p <= 3 else det_adj_lu_into(work[:p + 2], adj)
    for i in range(p):
        s = 0.0
        for j in range(p):
            w = b[j]
            for k in range(p):
                w -= b[p + j * p + k] * theta_g0[k]
            s += adj[i, j] * w
        bd[1 + i] = s


@_inline
def _node_gain(h, gamma_g, mu, Om):
    """``h g`` with the gain ``g`` of the first stage at a node with data ``Om`` (p, m): ``gamma_g``, or
    normalised G+D's ``gamma_g / (1 + mu |Om|_F^2)`` for ``mu > 0``."""
    if mu <= 0.0:
        return h * gamma_g
    s = 0.0
    for i in range(Om.shape[0]):
        for al in range(Om.shape[1]):
            s += Om[i, al] ** 2
    return h * gamma_g / (1.0 + mu * s)


@_inline
def _radau_first_stage(h, gamma_g, mu, RA, DD, U1, atol, rtol, col, rw):
    """One Radau IIA step of ``b' = -g Omega Omega^T b + g Omega Y`` for ``b = (theta_g, Phi)`` (``col.b``).

    ``g = gamma_g`` (G+D) or the normalised gain ``gamma_g / (1 + mu |Omega|_F^2)``
    of normalised G+D, taken at each node (the collocation of the time-varying
    linear field; ``mu = 0`` is G+D's arithmetic exactly).

    ``col.Om_nodes[i]`` (p, m) and ``col.Y_nodes[i]`` (m,) are the data at the three
    collocation nodes; ``col.Om0``, ``col.Y0`` at the start (for the error estimate).
    ``theta_g`` and every column of ``Phi`` share the collocation matrix, so
    the step is one linear map of ``b`` plus a term from ``Y``: with data
    ``Y = Omega^T G`` it keeps ``theta_g - Phi theta_g0 = (I - Phi) G``.
    Fills ``col.Bst`` (3, nb) with the stage values (:func:`_radau_collocation`) and
    ``col.err_b`` (nb,) with the RADAU5 error estimate (:func:`_radau5_error`, refined only where it
    would reject the step at ``atol``, ``rtol``); returns False if a matrix is singular; ``rw`` is its scratch.

    Inlined into its entry :func:`_radau_first_stage_at` at numba IR level (its unit test calls it with plain
    arguments): compiled on its own and linked there, LLVM optimised and emitted its code in both libraries
    (measured, alone with an empty cache: 6.3 -> 5.4-5.7 s, LLVM 3.8 -> 2.4 s).
    """
    Om_nodes, Om0 = col.Om_nodes, col.Om0
    hw0 = _node_gain(h, gamma_g, mu, Om_nodes[0])
    hw1 = _node_gain(h, gamma_g, mu, Om_nodes[1])
    hw2 = _node_gain(h, gamma_g, mu, Om_nodes[2])
    g0 = _node_gain(1.0, gamma_g, mu, Om0)
    _radau_matrices(hw0, hw1, hw2, RA, g0 / (U1 / h), col, rw)
    m = Om0.shape[1]
    # both matrices through one call site of the factorisation and the inverse (inlined at numba IR level: a
    # second site compiles their code again)
    for i in range(2):
        A = rw.K if i == 0 else rw.Wm
        Ai = rw.Ki if i == 0 else rw.Wmi
        piv = rw.pv if i == 0 else rw.pw
        nn = 3 * m if i == 0 else m
        if not _lu_factor_at(A, 0, nn, piv):
            return False
        _lu_inverse_at(A, 0, nn, piv, Ai, 0, rw.x)
    _radau_collocation(hw0, hw1, hw2, RA, col, rw)
    _radau5_error(h, g0, DD, U1, atol, rtol, col, rw)
    return True


_unpin_radau = _unpin("_radau_first_stage")
_unpin_own = _unpin("_own_first_stage")


@_entry
def _radau_first_stage_at(ref, h, gamma_g, mu, U1, atol, rtol):
    """:func:`_radau_first_stage` with the run's ``(RA, DD, col, rw)`` at ``ref`` (:mod:`.calls`)."""
    RA, DD, col, rw = _unpin_radau(ref)
    return _radau_first_stage(h, gamma_g, mu, RA, DD, U1, atol, rtol, col, rw)


@_inline
def _radau_matrices(hw0, hw1, hw2, RA, c, col, rw):
    """The two matrices of :func:`_radau_first_stage`: the collocation's ``K = I + [h g_j a_kj Omega_k^T Omega_j]``
    (``3m x 3m``, its Gram blocks in ``rw.Gr``) and the error estimate's ``Wm = I + c Om0^T Om0`` (``m x m``,
    ``c = g0 / (U1 / h)``)."""
    Gr, K, Wm = rw.Gr, rw.K, rw.Wm
    Om_nodes, Om0 = col.Om_nodes, col.Om0
    p, m = Om0.shape
    for k in range(3):
        for al in range(m):
            for j in range(3):
                w = (hw0 if j == 0 else (hw1 if j == 1 else hw2)) * RA[k, j]
                for be in range(m):
                    g = 0.0
                    for i in range(p):
                        g += Om_nodes[k, i, al] * Om_nodes[j, i, be]
                    Gr[k * m + al, j * m + be] = g
                    K[k * m + al, j * m + be] = w * g
    for i in range(3 * m):
        K[i, i] += 1.0
    for k in range(m):
        for l in range(m):
            g = 0.0
            for i in range(p):
                g += Om0[i, k] * Om0[i, l]
            Wm[k, l] = c * g
        Wm[k, k] += 1.0


@_entry
def _radau_collocation(hw0, hw1, hw2, RA, col, rw):
    """The stage values of :func:`_radau_first_stage` (``hwj = h g`` at node ``j``) into ``col.Bst``.

    The field has rank ``m``: with ``s_j = Omega_j^T B_j`` the collocation
    equations ``B_i = w + h sum_j a_ij g_j Omega_j (c Y_j - s_j)`` reduce
    to a ``3m x 3m`` system for the ``s_j`` (``K``), solved for all columns
    ``w`` at once (``c = 1`` for ``theta_g``, 0 for ``Phi``'s columns), with
    ``K^-1`` in ``rw.Ki`` and the Gram blocks in ``rw.Gr`` (:func:`_radau_matrices`).
    """
    Wc, Gr, Ki, Rv, Sv, Bc = rw.Wc, rw.Gr, rw.Ki, rw.Rv, rw.Sv, rw.Bc
    b0, Om_nodes, Y_nodes, B = col.b, col.Om_nodes, col.Y_nodes, col.Bst
    p, m = col.Om0.shape
    ncol = p + 1
    nK = 3 * m
    # columns of b: 0 = theta_g, c = Phi[:, c - 1]
    for i in range(p):
        Wc[i, 0] = b0[i]
        for c in range(1, ncol):
            Wc[i, c] = b0[p + i * p + (c - 1)]
    # right-hand sides Omega_k^T w, plus the forcing for theta_g
    for k in range(3):
        for al in range(m):
            row = k * m + al
            for c in range(ncol):
                Rv[row, c] = 0.0
            for i in range(p):
                o = Om_nodes[k, i, al]
                for c in range(ncol):
                    Rv[row, c] += o * Wc[i, c]
            f = 0.0
            for j in range(3):
                w = (hw0 if j == 0 else (hw1 if j == 1 else hw2)) * RA[k, j]
                for be in range(m):
                    f += w * Gr[row, j * m + be] * Y_nodes[j, be]
            Rv[row, 0] += f
    # Sv = c Y - s, s = K^-1 Rv
    for row in range(nK):
        for c in range(ncol):
            Sv[row, c] = 0.0
        for q in range(nK):
            kq = Ki[row, q]
            for c in range(ncol):
                Sv[row, c] -= kq * Rv[q, c]
    for j in range(3):
        for be in range(m):
            Sv[j * m + be, 0] += Y_nodes[j, be]
    # stage values B_i = w + sum_j h gamma_g a_ij Omega_j (c Y_j - s_j)
    for i3 in range(3):
        for i in range(p):
            for c in range(ncol):
                Bc[i3, i, c] = Wc[i, c]
            for j in range(3):
                w = (hw0 if j == 0 else (hw1 if j == 1 else hw2)) * RA[i3, j]
                for be in range(m):
                    o = w * Om_nodes[j, i, be]
                    for c in range(ncol):
                        Bc[i3, i, c] += o * Sv[j * m + be, c]
    for i3 in range(3):
        for i in range(p):
            B[i3, i] = Bc[i3, i, 0]
            for c in range(1, ncol):
                B[i3, p + i * p + (c - 1)] = Bc[i3, i, c]


@_entry
def _radau5_error(h, g0, DD, U1, atol, rtol, col, rw):
    """RADAU5's error estimate of :func:`_radau_first_stage` into ``col.err_b`` (``g0`` the gain at the start).

    Hairer & Wanner (Solving ODEs II, Sect. IV.8, RADAU5's error estimation):
    ``e = (U1/h I - J)^-1 (f(t0, w [+ e]) + sum_i DD_i (B_i - w) / h)``, ``J = -g0 Om0 Om0^T``,
    the inverse by Sherman-Morrison-Woodbury through the m x m matrix ``Wm = I + (g0 h / U1) Om0^T Om0``
    (its inverse in ``rw.Wmi``, :func:`_radau_matrices`). As in RADAU5, the refinement at ``w + e`` (a second
    sweep, which damps the estimate's stiff components) is made only when the first estimate's RMS norm at
    ``atol + rtol max(|w|, |B_3|)`` (:func:`.rosenbrock._err_norm`, as the driver takes it) is > 1, i.e. where the
    step would otherwise be rejected (measured on the
    circuit's G+D run: 2-3 % of the warm run, the same accuracy).
    """
    Wc, Rv, Bc, Wmi, E = rw.Wc, rw.Rv, rw.Bc, rw.Wmi, rw.E
    base, T, Cw = rw.base, rw.T, rw.Cw
    Om0, Y0, err = col.Om0, col.Y0, col.err_b
    p, m = Om0.shape
    ncol = p + 1
    al_ = U1 / h
    for i in range(p):
        for c in range(ncol):
            acc = 0.0
            for i3 in range(3):
                acc += DD[i3] * (Bc[i3, i, c] - Wc[i, c])
            base[i, c] = acc / h
            E[i, c] = 0.0
    for sweep in range(2):
        # Cw = g0 (c Y0 - Om0^T (w + e)), the field at the start
        for k in range(m):
            for c in range(ncol):
                Cw[k, c] = 0.0
            for i in range(p):
                o = Om0[i, k]
                for c in range(ncol):
                    Cw[k, c] -= o * (Wc[i, c] + E[i, c])
            Cw[k, 0] += Y0[k]
            for c in range(ncol):
                Cw[k, c] *= g0
        for i in range(p):
            for c in range(ncol):
                acc = base[i, c]
                for k in range(m):
                    acc += Om0[i, k] * Cw[k, c]
                T[i, c] = acc
        # e = (T - gamma_g Om0 Wm^-1 Om0^T T / al) / al
        for k in range(m):
            for c in range(ncol):
                acc = 0.0
                for i in range(p):
                    acc += Om0[i, k] * T[i, c]
                Rv[k, c] = acc / al_
        for k in range(m):
            for c in range(ncol):
                acc = 0.0
                for l in range(m):
                    acc += Wmi[k, l] * Rv[l, c]
                Cw[k, c] = acc
        for i in range(p):
            for c in range(ncol):
                acc = T[i, c]
                for k in range(m):
                    acc -= g0 * Om0[i, k] * Cw[k, c]
                E[i, c] = acc / al_
        for i in range(p):
            err[i] = E[i, 0]
            for c in range(1, ncol):
                err[p + i * p + (c - 1)] = E[i, c]
        if sweep == 0 and _err_norm(err, col.b, col.Bst[2], atol, rtol, 0, err.shape[0]) <= 1.0:
            break      # the step passes on the first estimate: the driver's norm of the same err_b


@_entry
def _own_first_stage_at(ref, h, p, my):
    """The estimator's own first-stage step (op 8 of the generated model) from the node data, into ``col.Bst``
    and ``col.err_b`` (``ref``: the run's ``(model, P, W, col)``)."""
    model, P, W, col = _unpin_own(ref)
    nb = col.b.shape[0]
    npm = p * my
    nodebuf, fsout, Om_nodes, Y_nodes, Om0, Y0 = col.nodebuf, col.fsout, col.Om_nodes, col.Y_nodes, col.Om0, col.Y0
    for node in range(3):
        for i in range(npm):
            nodebuf[node * npm + i] = Om_nodes[node, i // my, i % my]
        for i in range(my):
            nodebuf[3 * npm + node * my + i] = Y_nodes[node, i]
    for i in range(npm):
        nodebuf[3 * npm + 3 * my + i] = Om0[i // my, i % my]
    for i in range(my):
        nodebuf[4 * npm + 3 * my + i] = Y0[i]
    model(8, h, col.b, P, nodebuf, W, fsout)
    for node in range(3):
        for i in range(nb):
            col.Bst[node, i] = fsout[node * nb + i]
    for i in range(nb):
        col.err_b[i] = fsout[3 * nb + i]
