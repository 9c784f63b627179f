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

import functools
import inspect
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ._validation import as_vector, call_checked, positive_int, reject_unknown, same_values, time_first
from .qsr import QSRSupply

__all__ = ["Plant", "PowerBalance"]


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
        self.n = positive_int("n", n)
        self.m = positive_int("m", m)
        self.q = positive_int("q", q)
        self.n_p = self.m if n_p is None else positive_int("n_p", n_p)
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

    def __init_subclass__(cls, **kwargs):
        """An override of :meth:`dynamics` or :meth:`output` in the old order ``(x, u_p, theta)`` fails, when
        called ``(t, x, u_p, theta)``, with its argument-count error and the order that changed."""
        super().__init_subclass__(**kwargs)
        for name in ("dynamics", "output"):
            method = cls.__dict__.get(name)
            params = inspect.signature(method).parameters.values() if inspect.isfunction(method) else ()
            if len(params) == 4 and all(p.kind is p.POSITIONAL_OR_KEYWORD for p in params):   # self, x, u_p, theta
                setattr(cls, name, _order_hint(method, f"plant.{name}(t, x, u_p, theta)"))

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


def _order_hint(method, call: str):
    """``method`` whose error for a call ``(t, x, u_p, theta)`` (one argument too many for it) names ``call``."""
    @functools.wraps(method)
    def hinted(self, *args, **kwargs):
        try:
            return method(self, *args, **kwargs)
        except TypeError as exc:
            if len(args) + len(kwargs) < 4:     # not a call in the new order: the error is the method's own
                raise
            raise TypeError(f"{exc} -- the order changed from (x, u_p, theta) to {call}, time first as in "
                            "python-control's updfcn(t, x, u, params)") from exc
    return hinted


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
        self.q = positive_int("q", q)
        self.n = positive_int("n", n)
        self.n_p = positive_int("n_p", n_p)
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
            if not (same_values(V_low[k], lo) and same_values(V_high[k], hi)):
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
