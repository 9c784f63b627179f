"""(Q, S, R) supply rates (remark P2), separated as the supply term of eq. (linpars) for a :class:`~powerbalance.model.PowerBalance`."""

from __future__ import annotations

import numpy as np

from ._validation import as_vector, call_checked, positive_int, real_array, same_values

__all__ = ["QSRSupply", "qsr_supply"]

#: Relative spread of the parameter probes used to tell which entries of a matrix-valued ``Q(theta)`` depend on theta.
_QSR_PROBES = 4


class QSRSupply:
    """(Q, S, R) supply rate of remark P2, separated as the supply term of eq. (linpars).

    ``s = y^T Q(theta) y + 2 y^T S(theta) u + u^T R(theta) u``, with ``u = u_p``
    (all ports) and ``y = y_p`` (the measured port outputs) or ``y = output(x)``.
    Written as ``s = phi_s(x, u_p, y_p)^T G_s(theta) + b_s(x, u_p, y_p)``:

    * each entry of ``Q`` or ``R`` on or above the diagonal (``i <= j``) that
      depends on ``theta`` is one entry of ``G_s`` with the regressor entry
      ``c y_i y_j`` (``u_i u_j`` for ``R``), ``c = 1`` on the diagonal and 2
      above it (``Q`` and ``R`` are symmetric);
    * each entry ``S_ij`` that depends on ``theta`` is one entry of ``G_s``
      with the regressor entry ``2 y_i u_j``;
    * the constant entries make up ``b_s`` (the known part of the rate).

    Build it with :func:`qsr_supply`; pass it to :class:`PowerBalance` as
    ``supply=`` or take the pieces from :meth:`pieces`.

    Attributes (after :meth:`pieces`)
    ---------------------------------
    names : list of str
        The entry of ``Q``, ``S`` or ``R`` behind each entry of ``G_s`` (e.g. ``"R[0,0]"``).
    """

    def __init__(self, Q=None, S=None, R=None, *, output=None):
        self._spec = {k: _qsr_spec(k, v) for k, v in (("Q", Q), ("S", S), ("R", R))}
        if all(v is None for v in self._spec.values()):
            raise ValueError("qsr_supply: expected at least one of Q, S, R, got none")
        if output is not None and not callable(output):
            raise TypeError(f"output: expected a callable x -> (n_y,) (a known output map) or None (y = y_p), "
                            f"got {type(output).__name__}")
        self.output = output
        self.names: list[str] = []

    def __repr__(self) -> str:
        given = ", ".join(k for k, v in self._spec.items() if v is not None)
        return f"QSRSupply({given}{', output' if self.output is not None else ''})"

    def pieces(self, *, q: int, n: int, n_p: int, theta=None):
        """The supply term ``(phi_s, G_s, b_s)`` of eq. (linpars) for a plant with ``n`` states and ``n_p`` ports.

        ``phi_s`` or ``G_s`` is None when no entry depends on ``theta``; ``b_s``
        is None when every entry does. Sizes are checked here: ``Q`` must be
        ``(n_y, n_y)``, ``S`` ``(n_y, n_p)`` and ``R`` ``(n_p, n_p)``, ``n_y = n_p``
        (``y = y_p``) or the length of ``output(x)``; ``Q`` and ``R`` must be symmetric.
        The matrices are probed at ``theta`` (default ones) and at four nearby
        values: an entry of a matrix *function* that takes the same value at
        all of them counts as constant (write that entry as a number, or give the
        entries as separate functions, to say which depend on ``theta``).
        """
        q, n, n_p = positive_int("q", q), positive_int("n", n), positive_int("n_p", n_p)
        th = np.ones(q) if theta is None else as_vector("theta", theta, q)
        if self.output is None:
            n_y, y_from = n_p, "y = y_p: n_y = n_p"
        else:
            y0 = call_checked("output", self.output, (np.zeros(n),), None, finite=False)
            if y0.ndim > 1:
                raise ValueError(f"output: expected it to return a vector (n_y,), got shape {y0.shape}")
            n_y, y_from = int(y0.size), "n_y from output(x)"
        shapes = {"Q": (n_y, n_y), "S": (n_y, n_p), "R": (n_p, n_p)}
        rng = np.random.default_rng(20240613)
        probes = [th] + [th + 0.2 * rng.uniform(-1.0, 1.0, q) * np.maximum(np.abs(th), 1.0)
                         for _ in range(_QSR_PROBES)]
        cols, consts, getters = [], [], []      # cols: (which, i, j, coef); consts: (which, i, j, coef * value)
        names = []
        for key in ("Q", "S", "R"):
            spec = self._spec[key]
            if spec is None:
                continue
            kind, value = spec
            shape = shapes[key]
            what = {"Q": f"({n_y}, {n_y}) matrix (n_y by n_y; {y_from})",
                    "S": f"({n_y}, {n_p}) matrix (n_y = {n_y} outputs by n_p = {n_p} ports)",
                    "R": f"({n_p}, {n_p}) matrix (n_p by n_p, n_p = {n_p} ports)"}[key]
            vals = [_qsr_values(key, spec, p, shape, what) for p in probes]
            ok = [v for v in vals if np.all(np.isfinite(v))]
            if not ok:
                raise ValueError(f"{key}: expected finite values at the probe theta = {th.tolist()}, got NaN or inf")
            if key != "S":
                for v, p in zip(vals, probes):
                    if np.all(np.isfinite(v)) and not np.allclose(v, v.T, rtol=1e-12, atol=1e-14):
                        i, j = np.unravel_index(np.argmax(np.abs(v - v.T)), v.shape)
                        raise ValueError(f"{key}: expected a symmetric matrix (remark P2), got {key}[{i},{j}] = "
                                         f"{v[i, j]:.6g} and {key}[{j},{i}] = {v[j, i]:.6g} at theta = {p.tolist()}")
            a, b = ("y", "y") if key == "Q" else ("y", "u") if key == "S" else ("u", "u")
            for i in range(shape[0]):
                for j in range(shape[1]):
                    if key != "S" and j < i:
                        continue
                    coef = 2.0 if (key == "S" or i != j) else 1.0
                    if kind == "entries":
                        dep = callable(value[i, j])
                    else:
                        dep = kind == "matrix" and any(not same_values(v[i, j], ok[0][i, j]) for v in ok)
                    if dep:
                        cols.append((a, b, i, j, coef))
                        getters.append((key, i, j))
                        names.append(f"{key}[{i},{j}]")
                    elif ok[0][i, j] != 0.0:
                        consts.append((a, b, i, j, coef * float(ok[0][i, j])))
        self.names = names
        output = self.output
        specs = {k: v for k, v in self._spec.items() if v is not None}

        def signals(x, u_p, y_p):
            return {"u": u_p, "y": y_p if output is None else np.asarray(output(x), dtype=float)}

        phi_s = G_s = b_s = None
        if cols:
            def phi_s(x, u_p, y_p):
                """QSR regressor: ``c y_i y_j``, ``2 y_i u_j``, ``c u_i u_j`` for the theta-dependent entries."""
                sig = signals(x, u_p, y_p)
                return np.array([c * sig[a][i] * sig[b][j] for a, b, i, j, c in cols])

            def G_s(theta):
                """The theta-dependent entries of ``Q(theta)``, ``S(theta)``, ``R(theta)`` (same order as ``phi_s``)."""
                mats = {k: _qsr_values(k, specs[k], theta, shapes[k], "") for k in {g[0] for g in getters}}
                return np.array([mats[k][i, j] for k, i, j in getters])
        if consts:
            def b_s(x, u_p, y_p):
                """Known part of the QSR rate: the constant entries."""
                sig = signals(x, u_p, y_p)
                return sum(c * sig[a][i] * sig[b][j] for a, b, i, j, c in consts)
        return phi_s, G_s, b_s


def qsr_supply(Q=None, S=None, R=None, *, output=None) -> QSRSupply:
    """(Q, S, R) supply rate of remark P2: ``s = y^T Q y + 2 y^T S u + u^T R u``, separated as in eq. (linpars).

    Parameters
    ----------
    Q, S, R : array_like, callable ``theta -> matrix``, nested list of numbers and callables, or None
        ``Q`` (n_y, n_y) and ``R`` (n_p, n_p) symmetric, ``S`` (n_y, n_p); None is
        a zero block; a scalar is a 1x1 matrix. Entries given as callables depend
        on ``theta`` (``theta -> float``, one regressor column each); numbers are constants. For a
        matrix-valued callable the entries that change with ``theta`` are found by
        probing (see :meth:`QSRSupply.pieces`). Passivity is ``S = I/2``; a finite
        L2 gain ``gamma`` is ``Q = -I``, ``R = gamma^2 I``.
    output : callable ``x -> (n_y,)``, optional
        A known (theta-free) output map for ``y``; default ``y = y_p``, the
        plant's measured port outputs (``h + j u_p``, which may depend on theta).

    Returns
    -------
    QSRSupply
        Pass it as ``PowerBalance(..., supply=...)``, or take ``(phi_s, G_s, b_s)``
        from ``.pieces(q=, n=, n_p=)``.
    """
    return QSRSupply(Q, S, R, output=output)


def _qsr_spec(name: str, value):
    """Classify a Q/S/R argument: None, ("matrix", callable), ("entries", object array) or ("constant", float array)."""
    if value is None:
        return None
    if callable(value):
        return ("matrix", value)
    if isinstance(value, (str, bytes)):
        raise TypeError(f"{name}: expected a matrix, a callable theta -> matrix or None, got the string {value!r}")
    try:
        arr = np.array(value, dtype=object)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name}: expected a rectangular matrix, got {type(value).__name__} ({exc})") from None
    if arr.ndim == 0:
        arr = arr.reshape(1, 1)
    if arr.ndim != 2:
        raise ValueError(f"{name}: expected a matrix (2-D, or a scalar for 1x1), got an array of shape {arr.shape}")
    if any(callable(v) for v in arr.ravel()):
        for v in arr.ravel():
            if not callable(v):
                real_array(name, v)
        return ("entries", arr)
    return ("constant", real_array(name, arr))


def _qsr_values(name: str, spec, theta, shape, what: str) -> np.ndarray:
    """The matrix ``name`` at ``theta`` as a float array of ``shape`` (ValueError naming it otherwise)."""
    kind, value = spec
    if kind == "constant":
        arr = value
    elif kind == "matrix":
        arr = real_array(name, value(theta))
        if arr.ndim == 0 and shape == (1, 1):
            arr = arr.reshape(1, 1)
    else:
        arr = np.empty(value.shape)
        for idx, v in np.ndenumerate(value):
            arr[idx] = float(real_array(f"{name}[{idx[0]},{idx[1]}]", v(theta) if callable(v) else v))
    if arr.shape != shape:
        raise ValueError(f"{name}: expected a {what or f'{shape} matrix'}, got shape {arr.shape}")
    return arr
