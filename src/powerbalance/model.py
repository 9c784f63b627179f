"""Plant (eq. (sys)) and its separable power balance (assumption A3).

The plant is input affine, ``x' = f(x, theta) + g(x, theta) u_p``,
``y_p = h(x, theta) + j(x, theta) u_p``, with ports ``u_p = col(u, E)``:
``m`` controls followed by ``n_p - m`` external sources.

Its power balance ``dS/dt = -d + s`` (eq. (powbal)) is described by the
known maps of eq. (linpar),

* ``s = phi_s(u_p, y_p)^T G_s(theta) + b_s(u_p, y_p)``
* ``S = phi_S(x)^T G_S(theta) + b_S(x)``
* ``d = phi_d(x)^T G_d(theta) + b_d(x)``

stacked into ``G = col(G_s, G_S, G_d)`` (eq. (calg)), or by the combined
form of remark P10 in which the net supplied power is parameterised at once.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from ._validation import as_vector, call_checked, real_array, reject_unknown, time_first

__all__ = ["Plant", "PowerBalance", "QSRSupply", "qsr_supply"]


class Plant:
    """Input-affine plant of eq. (sys).

    Parameters
    ----------
    f : callable ``f(x, theta) -> (n,)``
    g : callable ``g(x, theta) -> (n, n_p)``
    n : int
        State dimension.
    m : int
        Number of controls ``u`` (the first ``m`` ports).
    q : int
        Number of unknown parameters ``theta``.
    n_p : int, optional
        Number of ports ``u_p = col(u, E)``; default ``m`` (no sources).
    h : callable ``h(x, theta) -> (n_p,)``, optional
        Output map; default ``y_p = 0`` (a plant whose supply rate needs no output).
    j : callable ``j(x, theta) -> (n_p, n_p)``, optional
        Feed-through; default zero.
    theta : array_like (q,), optional
        A parameter value at which shapes are checked at construction
        (default ones). Shapes are checked at ``x = 0``.
    state_names, param_names, port_names : sequence of str, optional
        Names of the states, parameters and ports (None, the default, stands for
        ``x[0]``, ``theta[0]``, ``u[0]``, ...); results of :func:`powerbalance.simulate`
        carry the names given in ``settings["names"]``.
    """

    def __init__(self, f: Callable, g: Callable, *, n: int, m: int, q: int, n_p: int | None = None,
                 h: Callable | None = None, j: Callable | None = None, theta=None, state_names=None,
                 param_names=None, port_names=None, **kwargs):
        reject_unknown("Plant", kwargs)
        self.n = _positive_int("n", n)
        self.m = _positive_int("m", m)
        self.q = _positive_int("q", q)
        self.n_p = self.m if n_p is None else _positive_int("n_p", n_p)
        if self.n_p < self.m:
            raise ValueError(f"n_p: expected n_p >= m = {self.m}, got {self.n_p}")
        self.f, self.g, self.h, self.j = f, g, h, j
        th = np.ones(self.q) if theta is None else as_vector("theta", theta, self.q)
        x0 = np.zeros(self.n)
        call_checked("f", f, (x0, th), (self.n,), finite=False)
        call_checked("g", g, (x0, th), (self.n, self.n_p), finite=False)
        if h is not None:
            call_checked("h", h, (x0, th), (self.n_p,), finite=False)
        if j is not None:
            call_checked("j", j, (x0, th), (self.n_p, self.n_p), finite=False)
        self.state_names = _names("state_names", state_names, self.n, "x")
        self.param_names = _names("param_names", param_names, self.q, "theta")
        self.port_names = _names("port_names", port_names, self.n_p, "u")

    @property
    def n_sources(self) -> int:
        """Number of external sources ``E`` (ports after the controls)."""
        return self.n_p - self.m

    def dynamics(self, t, x, u_p, theta=None) -> np.ndarray:
        """The field ``f(x, theta) + g(x, theta) u_p`` of eq. (sys) at time ``t`` (unused: time invariant),
        state ``x`` (n,), ports ``u_p = col(u, E)`` (n_p,) and parameters ``theta`` (q,), in the order of
        python-control's ``updfcn(t, x, u, params)``; a call in the old order ``(x, u_p, theta)`` is a TypeError."""
        if type(t) is not float or theta is None:
            _check_order(t, theta, "plant.dynamics(t, x, u_p, theta)")
        return np.asarray(self.f(x, theta), dtype=float) + np.asarray(self.g(x, theta), dtype=float) @ u_p

    def output(self, t, x, u_p, theta=None) -> np.ndarray:
        """The port outputs ``y_p = h(x, theta) + j(x, theta) u_p`` of eq. (sys), arguments as for
        :meth:`dynamics` (python-control's ``outfcn(t, x, u, params)``)."""
        if type(t) is not float or theta is None:
            _check_order(t, theta, "plant.output(t, x, u_p, theta)")
        y = np.zeros(self.n_p) if self.h is None else np.asarray(self.h(x, theta), dtype=float).reshape(self.n_p)
        if self.j is not None:
            y = y + np.asarray(self.j(x, theta), dtype=float) @ u_p
        return y


def _check_order(t, theta, call: str) -> None:
    """``TypeError`` for a plant map called in the old order ``(x, u_p, theta)`` (or without ``theta``)."""
    time_first(t, call, "(x, u_p, theta)")
    if theta is None:
        raise TypeError(f"theta: expected the parameters (q,) fourth, as in {call}; got None -- the order "
                        "changed from (x, u_p, theta)")


def _rows(value, size: int, N: int):
    """A map's value on transposed columns as a (size, N) array, or None if its shape says it did not broadcast."""
    if value is None:
        return None
    arr = np.asarray(value)
    if arr.dtype.kind not in "iuf":
        return None
    arr = arr.astype(float, copy=False)
    if arr.shape == (size, N):
        return arr
    if size == 1 and arr.shape == (N,):
        return arr.reshape(1, N)
    if arr.ndim == 0 and size == 1 or arr.shape == (size,) and N != size:
        return np.broadcast_to(arr.reshape(size, 1), (size, N))   # a constant map; checked against rows
    return None


def _same(a, b) -> bool:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return a.shape == b.shape and bool(np.all((a == b) | (np.abs(a - b) <= 1e-12 * np.maximum(np.abs(b), 1.0))
                                               | (np.isnan(a) & np.isnan(b))))


def _positive_int(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name}: expected a positive integer, got {value!r}")
    return int(value)


def _names(arg: str, names, size: int, stem: str) -> list[str] | None:
    """Signal names: None when not given (users read ``stem[i]``), else ``size`` distinct strings."""
    if names is None:
        return None
    if isinstance(names, str) or not all(isinstance(v, str) for v in names):
        raise TypeError(f"{arg}: expected a sequence of {size} strings, got {names!r}")
    names = list(names)
    if len(names) != size or len(set(names)) != size:
        raise ValueError(f"{arg}: expected {size} distinct names, got {names!r}")
    return names


def _zero_vec(*_):
    return np.zeros(0)


def _zero(*_):
    return 0.0


@dataclass(frozen=True)
class _Term:
    """One block of the stacked regressor: its callable, size and the filter action."""

    name: str
    phi: Callable
    G: Callable
    size: int
    sign: float        # +1 or -1: sign of the filtered phi in Omega
    highpass: bool     # True: pF[phi(x)], False: F[phi(.)]
    args: str          # "x" (phi(x)) or "all" (phi(x, u_p, y_p))


class PowerBalance:
    """Separable power balance of assumption A3, eq. (linpar), stacked as in eq. (calg).

    Each of the three terms is optional (``None`` means that term is absent,
    ``p_. = 0`` and ``b_. = 0``).

    Parameters
    ----------
    q : int
        Number of parameters.
    phi_s, b_s : callable ``(x, u_p, y_p) -> (p_s,)`` and ``-> float``
        Supply rate ``s = phi_s^T G_s(theta) + b_s`` (eq. (linpars)). Eq. (linpars)
        writes ``phi_s(u_p, y_p)``; the state is passed too because the paper's
        own §5.1 uses ``phi_s = u x`` (the output ``y_p`` depends on ``theta``).
    G_s : callable ``theta -> (p_s,)``
    phi_S, b_S : callable ``x -> (p_S,)`` and ``-> float``
        Storage ``S = phi_S^T G_S(theta) + b_S`` (eq. (linparS)).
    G_S : callable ``theta -> (p_S,)``
    phi_d, b_d : callable ``x -> (p_d,)`` and ``-> float``
        Dissipation ``d = phi_d^T G_d(theta) + b_d`` (eq. (linpard)).
    G_d : callable ``theta -> (p_d,)``
    n, n_p : int
        State and port dimensions, used to probe the maps' shapes at construction.
    theta : array_like (q,), optional
        Probe value of the parameter for the shape checks (default ones).
    supply : QSRSupply, optional
        A (Q, S, R) supply rate of remark P2 (:func:`qsr_supply`) in place of
        ``phi_s, G_s, b_s``; ``self.supply.names`` then names the entries of ``G_s``.

    Notes
    -----
    Use :meth:`combined` for the form of remark P10. The sign convention of
    the regression is that of Proposition 1, eq. (dynext):
    ``Y = F[b_s - b_d] - pF[b_S]``, ``Omega = col(-F[phi_s], pF[phi_S], F[phi_d])``.
    """

    def __init__(self, *, q: int, n: int, n_p: int,
                 phi_s=None, b_s=None, G_s=None,
                 phi_S=None, b_S=None, G_S=None,
                 phi_d=None, b_d=None, G_d=None,
                 theta=None, supply=None, **kwargs):
        reject_unknown("PowerBalance", kwargs)
        self.supply = supply
        if supply is not None:
            if not isinstance(supply, QSRSupply):
                raise TypeError(f"supply: expected a QSRSupply (from qsr_supply) or None, got {type(supply).__name__}")
            given = [k for k, v in (("phi_s", phi_s), ("G_s", G_s), ("b_s", b_s)) if v is not None]
            if given:
                raise ValueError(f"supply: the QSR rate is the whole supply term; expected no {', '.join(given)} "
                                 "with it, got both (add other supplied power to the QSR matrices, or build the "
                                 "terms from supply.pieces())")
            phi_s, G_s, b_s = supply.pieces(q=q, n=n, n_p=n_p, theta=theta)
        terms = [
            self._term("s", phi_s, G_s, sign=-1.0, highpass=False, args="all"),
            self._term("S", phi_S, G_S, sign=+1.0, highpass=True, args="x"),
            self._term("d", phi_d, G_d, sign=+1.0, highpass=False, args="x"),
        ]
        b_low = [(+1.0, b_s, "all", "b_s"), (-1.0, b_d, "x", "b_d")]
        self._init(q, n, n_p, terms, b_low, b_S, theta)
        self.combined_form = False

    @classmethod
    def combined(cls, *, q: int, n: int, n_p: int, phi_sd=None, b_sd=None, G_sd=None,
                 phi_S=None, b_S=None, G_S=None, theta=None, **kwargs):
        """Combined form of remark P10: net supplied power parameterised at once.

        ``s - d = phi_sd(x, u_p, y_p)^T G_sd(theta) + b_sd(x, u_p, y_p)`` and
        ``S = phi_S(x)^T G_S(theta) + b_S(x)``; ``G = col(G_sd, G_S)``.

        Remark P10 writes the left-hand side as ``s + d``; since the power balance
        is ``dS/dt = s - d`` (eq. (powbal)), the quantity that enters the
        regression is the net supply ``s - d``, which is what is asked for here.
        """
        reject_unknown("PowerBalance.combined", kwargs)
        self = cls.__new__(cls)
        self.supply = None
        terms = [
            self._term("sd", phi_sd, G_sd, sign=-1.0, highpass=False, args="all"),
            self._term("S", phi_S, G_S, sign=+1.0, highpass=True, args="x"),
        ]
        self._init(q, n, n_p, terms, [(+1.0, b_sd, "all", "b_sd")], b_S, theta)
        self.combined_form = True
        return self

    @staticmethod
    def _term(name, phi, G, *, sign, highpass, args):
        if (phi is None) != (G is None):
            missing = f"G_{name}" if G is None else f"phi_{name}"
            raise ValueError(f"{missing}: expected a callable since the other half of term '{name}' was given, got None")
        return _Term(name, phi, G, 0, sign, highpass, args)

    def _probe_args(self, args):
        x, up, yp = np.zeros(self.n), np.zeros(self.n_p), np.zeros(self.n_p)
        return (x,) if args == "x" else (x, up, yp)

    def _init(self, q, n, n_p, terms, b_low, b_S, theta):
        self.q = _positive_int("q", q)
        self.n = _positive_int("n", n)
        self.n_p = _positive_int("n_p", n_p)
        th = np.ones(self.q) if theta is None else as_vector("theta", theta, self.q)
        sized = []
        for t in terms:
            if t.phi is None:
                continue
            G_val = call_checked(f"G_{t.name}", t.G, (th,), None, finite=False)
            if G_val.ndim == 0:
                G_val = G_val.reshape(1)
            if G_val.ndim != 1:
                raise ValueError(f"G_{t.name}: expected it to return a vector, got shape {G_val.shape}")
            size = G_val.shape[0]
            call_checked(f"phi_{t.name}", t.phi, self._probe_args(t.args), (size,), finite=False)
            sized.append(_Term(t.name, t.phi, t.G, size, t.sign, t.highpass, t.args))
        if not sized:
            raise ValueError("PowerBalance: expected at least one parameterised term (phi with its G), got none")
        for sign, b, args, name in b_low:
            if b is not None:
                call_checked(name, b, self._probe_args(args), (), finite=False)
        if b_S is not None:
            call_checked("b_S", b_S, (np.zeros(self.n),), (), finite=False)
        self.terms = tuple(sized)
        self._b_low = tuple((s, b, a) for s, b, a, _ in b_low if b is not None)
        self.b_S = b_S
        self.sizes = {t.name: t.size for t in sized}
        self.p = sum(t.size for t in sized)
        offsets = np.cumsum([0] + [t.size for t in sized])
        self.slices = {t.name: slice(int(offsets[k]), int(offsets[k + 1])) for k, t in enumerate(sized)}
        if self.p < self.q:
            raise ValueError(f"PowerBalance: A3 needs p >= q, got p = {self.p} < q = {self.q}")

    @property
    def known_terms(self) -> tuple:
        """The known parts ``b`` of the low-pass terms: ``(sign, b, args)`` with ``args`` the
        arguments ``b`` takes (``"all"``: ``(x, u_p, y_p)``), in the order of the regression."""
        return self._b_low

    def G(self, theta) -> np.ndarray:
        """Stacked map ``G(theta) = col(G_s, G_S, G_d)`` of eq. (calg)."""
        return np.concatenate([np.atleast_1d(np.asarray(t.G(theta), dtype=float)) for t in self.terms])

    def _call(self, func, args, x, u_p, y_p):
        return func(x) if args == "x" else func(x, u_p, y_p)

    def lowpass_inputs(self, x, u_p, y_p) -> np.ndarray:
        """Signals filtered by ``F``: signed low-pass regressor blocks then the known part of ``Y``."""
        parts = [t.sign * np.atleast_1d(np.asarray(self._call(t.phi, t.args, x, u_p, y_p), dtype=float))
                 for t in self.terms if not t.highpass]
        b = 0.0
        for sign, func, args in self._b_low:
            b += sign * float(self._call(func, args, x, u_p, y_p))
        parts.append(np.array([b]))
        return np.concatenate(parts)

    def highpass_inputs(self, x) -> np.ndarray:
        """Signals filtered by ``pF``: high-pass regressor blocks then ``b_S``."""
        parts = [t.sign * np.atleast_1d(np.asarray(t.phi(x), dtype=float)) for t in self.terms if t.highpass]
        parts.append(np.array([0.0 if self.b_S is None else float(self.b_S(x))]))
        return np.concatenate(parts)

    def inputs_many(self, x, u_p, y_p):
        """:meth:`lowpass_inputs` and :meth:`highpass_inputs` at N rows at once, or None.

        Each user map is called once with the transposed columns (``x[i]`` is
        then the i-th state over all rows), which numpy-written maps such as
        ``0.5 * x**2`` or ``np.array([x[0] * x[1]])`` broadcast. The result is
        used only if every map returned the expected shape and the values
        match the row-by-row call at 8 rows spread over the record (first,
        last, and six in between); otherwise (branches on values, ``float()``,
        ``np.dot`` ...) None is returned and the caller loops over the rows.

        Returns
        -------
        (V_low (N, n_low), V_high (N, n_high)) or None
        """
        N = x.shape[0]
        xT, uT, yT = x.T, u_p.T, y_p.T

        def on_columns(func, args, size):
            # a numba dispatcher would compile (or fail to compile) a 2-D specialisation: use its Python source
            return _rows(self._call(getattr(func, "py_func", func), args, xT, uT, yT), size, N)

        try:
            with np.errstate(all="ignore"):
                low = [on_columns(t.phi, t.args, t.size) for t in self.terms if not t.highpass]
                b = [on_columns(func, args, 1) for _, func, args in self._b_low]
                high = [on_columns(t.phi, "x", t.size) for t in self.terms if t.highpass]
                high.append(np.zeros((1, N)) if self.b_S is None else on_columns(self.b_S, "x", 1))
        except Exception:  # any failure of a map on columns means: not vectorisable, loop instead
            return None
        if any(a is None for a in low + b + high):
            return None
        signs_low = [t.sign for t in self.terms if not t.highpass]
        signs_high = [t.sign for t in self.terms if t.highpass]
        low = [sg * a for sg, a in zip(signs_low, low)]
        low.append(sum((sg * a for (sg, _, _), a in zip(self._b_low, b)), np.zeros((1, N))))
        high = [sg * a for sg, a in zip(signs_high, high[:-1])] + [high[-1]]
        V_low = np.vstack(low).T
        V_high = np.vstack(high).T
        for k in np.unique(np.linspace(0, N - 1, 8).astype(int)):
            lo, hi = self.lowpass_inputs(x[k], u_p[k], y_p[k]), self.highpass_inputs(x[k])
            if not (_same(V_low[k], lo) and _same(V_high[k], hi)):
                return None
        return np.ascontiguousarray(V_low), np.ascontiguousarray(V_high)

    def evaluate(self, x, u_p, y_p, theta) -> dict:
        """Values of ``s - d`` (net supply) and ``S`` at a point, from the parameterisation."""
        G = self.G(theta)
        out = {}
        low = self.lowpass_inputs(x, u_p, y_p)
        high = self.highpass_inputs(x)
        li = hi = 0
        net = low[-1]
        S = high[-1]
        for t in self.terms:
            blk = G[self.slices[t.name]]
            if t.highpass:
                S += high[hi:hi + t.size] @ blk
                hi += t.size
            else:
                net -= low[li:li + t.size] @ blk
                li += t.size
        out["net_supply"] = float(net)
        out["storage"] = float(S)
        return out


# -- QSR supply rates (remark P2) ---------------------------------------------------------------------------------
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
        q, n, n_p = _positive_int("q", q), _positive_int("n", n), _positive_int("n_p", n_p)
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
                        dep = kind == "matrix" and any(not _same(v[i, j], ok[0][i, j]) for v in ok)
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
