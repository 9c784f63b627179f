"""The first stage of the partitioned scheme: G+D's Radau IIA step and mixing, driven by the signals' history."""

from __future__ import annotations

from ..linalg import adjugate3, det_adj_lu_into, det_adj_small_into
from .jit import _entry, _inline, _unpin
from .kernels import _inverse_at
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

    One output (``m = 1``: a power balance's scalar ``Y``, every PBEP) takes :func:`_radau_rank_one`.

    Inlined into its entry :func:`_radau_first_stage_at` at numba IR level (its unit test calls it with plain
    arguments): compiled on its own and linked there, LLVM optimised and emitted its code in both libraries
    (measured, alone with an empty cache: 6.3 -> 5.4-5.7 s, LLVM 3.8 -> 2.4 s).
    """
    Om_nodes, Om0 = col.Om_nodes, col.Om0
    hw0 = _node_gain(h, gamma_g, mu, Om_nodes[0])
    hw1 = _node_gain(h, gamma_g, mu, Om_nodes[1])
    hw2 = _node_gain(h, gamma_g, mu, Om_nodes[2])
    g0 = _node_gain(1.0, gamma_g, mu, Om0)
    m = Om0.shape[1]
    if m == 1:
        return _radau_rank_one(hw0, hw1, hw2, h, g0, RA, DD, U1, atol, rtol, col, rw)
    _radau_matrices(hw0, hw1, hw2, RA, g0 / (U1 / h), col, rw)
    # both matrices through one call site of the factorisation and the inverse (inlined at numba IR level: a
    # second site compiles their code again)
    for i in range(2):
        A = rw.K if i == 0 else rw.Wm
        Ai = rw.Ki if i == 0 else rw.Wmi
        piv = rw.pv if i == 0 else rw.pw
        nn = 3 * m if i == 0 else m
        if not _inverse_at(A, 0, nn, Ai, 0, piv):
            return False
    _radau_collocation(hw0, hw1, hw2, RA, col, rw)
    _radau5_error(h, g0, DD, U1, atol, rtol, col, rw)
    return True



@_inline
def _radau_rank_one(hw0, hw1, hw2, h, g0, RA, DD, U1, atol, rtol, col, rw):
    """:func:`_radau_first_stage` for one output (``m = 1``): the same collocation and RADAU5 error estimate,
    written for ``Omega_j`` a vector ``o_j`` (p,) at each node.

    ``K[k, j] = delta_kj + hw_j a_kj o_k.o_j`` (3 x 3) is inverted by its cofactors; each column ``w`` of
    ``b = (theta_g, Phi)`` then takes one pass: ``s = K^-1 r``, ``r_k = o_k.w (+ sum_j hw_j a_kj o_k.o_j Y_j
    for theta_g)``, the stage values ``B_i = w + sum_j hw_j a_ij o_j (c Y_j - s_j)`` and the first sweep of
    ``e = (U1/h - J)^-1 (f(w [+ e]) + sum_i DD_i (B_i - w) / h)``, ``J = -g0 o_0 o_0^T``, through the scalar
    ``Wm = 1 + (g0 h / U1) o_0.o_0`` (Sherman-Morrison). The second sweep is made only where the first
    estimate's norm would reject the step, as in :func:`_radau5_error`. ``rw.base`` and ``rw.E`` keep the
    first sweep's terms by column. Returns False if ``K`` is singular.

    Measured alone (p = 3, m = 1): 0.99 -> 0.43 us a step against the general path (its 3 x 3 LU and inverse,
    the 1 x 1 Woodbury matrix, a pass per piece), the same values to rounding; the circuit's warm G+D run
    1.32 -> 1.04 ms with the same steps, rejections, corrections and estimates.
    """
    Om, Yn, Om0, Y0, b, B, err = col.Om_nodes, col.Y_nodes, col.Om0, col.Y0, col.b, col.Bst, col.err_b
    base, E = rw.base, rw.E
    p = Om0.shape[0]
    s00 = 0.0
    s01 = 0.0
    s02 = 0.0
    s11 = 0.0
    s12 = 0.0
    s22 = 0.0
    zz = 0.0
    for i in range(p):
        o0 = Om[0, i, 0]
        o1 = Om[1, i, 0]
        o2 = Om[2, i, 0]
        s00 += o0 * o0
        s01 += o0 * o1
        s02 += o0 * o2
        s11 += o1 * o1
        s12 += o1 * o2
        s22 += o2 * o2
        zz += Om0[i, 0] * Om0[i, 0]
    a00, a01, a02 = hw0 * RA[0, 0], hw1 * RA[0, 1], hw2 * RA[0, 2]
    a10, a11, a12 = hw0 * RA[1, 0], hw1 * RA[1, 1], hw2 * RA[1, 2]
    a20, a21, a22 = hw0 * RA[2, 0], hw1 * RA[2, 1], hw2 * RA[2, 2]
    g00, g01, g02 = a00 * s00, a01 * s01, a02 * s02
    g10, g11, g12 = a10 * s01, a11 * s11, a12 * s12
    g20, g21, g22 = a20 * s02, a21 * s12, a22 * s22
    k00, k01, k02, k10, k11, k12, k20, k21, k22, det = adjugate3(1.0 + g00, g01, g02, g10, 1.0 + g11, g12,
                                                                 g20, g21, 1.0 + g22)
    if det == 0.0:
        return False
    yn0, yn1, yn2 = Yn[0, 0], Yn[1, 0], Yn[2, 0]
    f0 = g00 * yn0 + g01 * yn1 + g02 * yn2       # theta_g's forcing of r
    f1 = g10 * yn0 + g11 * yn1 + g12 * yn2
    f2 = g20 * yn0 + g21 * yn1 + g22 * yn2
    al = U1 / h
    wmi = 1.0 / (1.0 + g0 / al * zz)
    d0, d1, d2 = DD[0] / h, DD[1] / h, DD[2] / h
    for c in range(p + 1):
        r0 = 0.0
        r1 = 0.0
        r2 = 0.0
        for i in range(p):
            w = b[i] if c == 0 else b[p + i * p + c - 1]
            r0 += Om[0, i, 0] * w
            r1 += Om[1, i, 0] * w
            r2 += Om[2, i, 0] * w
        v0 = 0.0
        v1 = 0.0
        v2 = 0.0
        if c == 0:
            r0 += f0
            r1 += f1
            r2 += f2
            v0, v1, v2 = yn0, yn1, yn2
        v0 -= (k00 * r0 + k01 * r1 + k02 * r2) / det
        v1 -= (k10 * r0 + k11 * r1 + k12 * r2) / det
        v2 -= (k20 * r0 + k21 * r1 + k22 * r2) / det
        yc = Y0[0] if c == 0 else 0.0
        ow = 0.0
        for i in range(p):
            j = i if c == 0 else p + i * p + c - 1
            w = b[j]
            u0, u1, u2 = Om[0, i, 0] * v0, Om[1, i, 0] * v1, Om[2, i, 0] * v2
            B0 = w + a00 * u0 + a01 * u1 + a02 * u2
            B1 = w + a10 * u0 + a11 * u1 + a12 * u2
            B2 = w + a20 * u0 + a21 * u1 + a22 * u2
            B[0, j] = B0
            B[1, j] = B1
            B[2, j] = B2
            base[i, c] = d0 * (B0 - w) + d1 * (B1 - w) + d2 * (B2 - w)
            ow += Om0[i, 0] * w
        _rank_one_sweep(g0, al, wmi, g0 * (yc - ow), b, c, base, E, err, Om0)
    if _err_norm(err, b, B[2], atol, rtol, 0, err.shape[0]) > 1.0:
        for c in range(p + 1):      # the refinement at w + e, where the step would otherwise be rejected
            ow = 0.0
            for i in range(p):
                j = i if c == 0 else p + i * p + c - 1
                ow += Om0[i, 0] * (b[j] + E[i, c])
            _rank_one_sweep(g0, al, wmi, g0 * ((Y0[0] if c == 0 else 0.0) - ow), b, c, base, E, err, Om0)
    return True


@_inline
def _rank_one_sweep(g0, al, wmi, fw, b, c, base, E, err, Om0):
    """One sweep of :func:`_radau_rank_one`'s error estimate for column ``c``, ``fw = g0 (c Y0 - o_0.(w [+ e]))``
    the field's scalar factor at the start: ``T = base + o_0 fw``, ``e = (T - g0 o_0 wmi o_0.T / al) / al``."""
    p = Om0.shape[0]
    ot = 0.0
    for i in range(p):
        ot += Om0[i, 0] * (base[i, c] + Om0[i, 0] * fw)
    q = g0 * wmi * ot / al
    for i in range(p):
        o = Om0[i, 0]
        e = (base[i, c] + o * fw - o * q) / al
        E[i, c] = e
        err[i if c == 0 else p + i * p + c - 1] = e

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
