"""Shared mixing and monotone second stage of the G+D family (Lemma 1, eqs. (thet), (aydelt)).

Every estimator here has a *first stage* driven by the regression
``Y = Omega^T G(theta)`` that produces a scalar ``Delta(t)`` and a vector
``calY(t)`` with the property

    calY = Delta G(theta)          whenever  Y = Omega^T G(theta)          (mixing)

and the same *second stage* (eq. (thet)):

    theta_hat' = gamma P T Delta (calY - Delta G(theta_hat))
               = -gamma Delta^2 P T (G(theta_hat) - G(theta)),

which converges when ``T G`` is strongly P-monotone (A4) and ``Delta`` is
not square integrable (interval excitation, A7, for G+D). The effective rate
of the second stage is ``gamma Delta^2``: how the first stage makes ``Delta``
is what distinguishes the estimators:

================================  ===========================================  =====================
class                             first stage                                  ``Delta``
================================  ===========================================  =====================
:class:`~.gd.GDEstimator`         gradient, ``Phi' = -gamma_g Omega Omega^T Phi``  ``det(I - Phi)``
:class:`~.gd.NormalizedGDEstimator`  gradient, gain ``gamma_g / (1 + mu |Omega|^2)``  ``det(I - Phi)``
:class:`~.lsd.LSDEstimator`       least squares, ``F(0) = f0 I``, forgetting   ``det M / det(M + psi I)``
:class:`~.drem.DREMEstimator`     Kreisselmeier extension                      ``det(s Omega_e)``
================================  ===========================================  =====================

Flat state: ``[first stage (n1), theta_hat (q)]``. An optional projection
(:mod:`.projection`) keeps ``theta_hat`` in a convex set.

Compiled-step protocol (see :meth:`AbstractEstimator.compiled_step`): the
kernel of a mixing estimator does first stage, mixing, second stage and
projection in one call and leaves ``aux = [Delta, calY (p)]``.
"""

from __future__ import annotations

import weakref
from typing import Callable

import numpy as np
from numba.core.registry import CPUDispatcher

from .._numba_compat import direct_entry
from .._validation import as_matrix, as_vector, call_checked, positive_definite, positive_scalar, real_array
from . import _fields as FK
from . import _kernels as K
from . import _kernels_ext as KX
from .base import _SAFE_MAGNITUDE, AbstractEstimator
from .projection import Box, _check_inside, as_projection, project_checked, tangent_checked

__all__ = ["MixingEstimator", "CompileFallbackWarning"]


class CompileFallbackWarning(UserWarning):
    """A plain-Python ``G`` could not be compiled for ``update``: the sampled face runs from Python."""

_STEP_CACHE: dict = {}
_ENTRY_CACHE: dict = {}      # compiled entries of update (._kernels_ext.make_gd_entry / make_buffered_entry)
_AUTO_COMPILED: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()   # plain G -> its numba compile
_SAFE = _SAFE_MAGNITUDE      # |y|, |omega_i| above this: the general path, which names the overflow
_F64 = np.dtype(np.float64)
_OK = K.OK


def _entry_point(disp):
    """The compiled entry's wrapper, called without numba's dispatch, or a guarded call of the dispatcher.

    The dispatch (typeof of each argument, overload resolution) cost ~250 ns of a ~1.7 us ``update`` (measured),
    and refuses read-only or unaligned arrays (TypeError: no matching definition) that the entry reads as well
    as any other. :meth:`MixingEstimator.update` passes the wrapper only what its one signature unboxes: the
    buffer, a float64 ndarray of ndim 1, and floats. The wrapper is numba's internal
    (:func:`powerbalance._numba_compat.direct_entry`); without it the dispatcher is called.
    """
    wrapper = direct_entry(disp)
    if wrapper is not disp:
        return wrapper

    def guarded(buf, y, omega, dt):
        try:
            return disp(buf, y, omega, dt)
        except TypeError:
            return K.BAD_INPUT

    return guarded


def _fd_jacobian_py(G, theta, G0):
    q = theta.size
    J = np.empty((G0.size, q))
    for k in range(q):
        hk = np.finfo(float).eps ** (1 / 3) * max(1.0, abs(theta[k]))
        tp, tm = theta.copy(), theta.copy()
        tp[k] += hk
        tm[k] -= hk
        J[:, k] = (np.asarray(G(tp), dtype=float) - np.asarray(G(tm), dtype=float)) / (2 * hk)
    return J


class MixingEstimator(AbstractEstimator):
    """Abstract base: a first stage producing ``(Delta, calY)``, then eq. (thet) and an optional projection.

    Subclasses call :meth:`_init_second_stage` and :meth:`_finish_init`, and define

    * ``_n1`` (first-stage size), ``_params`` (``[rate, gamma, PT, ...]``, see
      :mod:`._kernels_ext`), ``_first_stage_kernel`` (compiled exact held-signal
      step of the first stage, which also writes ``aux = [Delta, calY]``) and
      ``_mix_kernel`` (compiled ``(work, params, p, q, calY) -> Delta``);
    * :meth:`_first_initial` (first-stage state at t = 0) and
      :meth:`_first_field` (its continuous-time vector field).

    Attributes
    ----------
    theta_hat : ndarray (q,)
    delta : float               ``Delta`` of the current state
    calY : ndarray (p,)
    effective_rate : float      ``gamma Delta^2``, the rate of the second stage (times rho of A4)
    projection : ConvexSet or None
    backend : {"numba", "python"}
        ``"python"`` until the first :meth:`update` compiles a plain-Python ``G``
        (see :meth:`_auto_compile`; ``compile_G = False`` keeps Python).
    compile_G : bool
    """

    _n1: int
    _params: np.ndarray
    _first_stage_kernel: Callable
    _mix_kernel: Callable
    #: compiled entry of ``update``: None (around the compiled step), "gd" or "ngd" (:func:`._kernels_ext.make_gd_entry`)
    _entry_kind: str | None = None

    # -- construction --------------------------------------------------
    def _init_second_stage(self, *, G, T, P, gamma, theta0, p=None, p_name="G", G_jacobian=None):
        """Validate and store ``G, T, P, gamma, theta0, G_jacobian``; ``p`` from the caller or from ``G(theta0)``."""
        if not callable(G):
            raise TypeError(f"G: expected a callable theta -> (p,), got {type(G).__name__}")
        theta0 = as_vector("theta0", theta0)
        q = theta0.size
        if q == 0:
            raise ValueError("theta0: expected at least one parameter, got an empty vector")
        G0 = call_checked("G", G, (theta0.copy(),), None)
        p_G = np.atleast_1d(G0).size
        if p is not None and p != p_G:
            raise ValueError(f"{p_name}, G: G(theta0) returns {p_G} value(s) but {p_name} has {p}; expected a "
                             f"{p_name} of shape ({p_G},) or a G returning shape ({p},)")
        p = p_G
        if G0.shape != (p,) and not (G0.ndim == 0 and p == 1):
            call_checked("G", G, (theta0.copy(),), (p,))        # raises the shape error
        if p < q:
            raise ValueError(f"{p_name}: A3 needs p >= q = {q}, got p = {p} (theta0 has {q} entries, "
                             f"G(theta0) {p}); expected a theta0 of at most {p} parameters or a G of at least {q} values")
        T_arr = real_array("T", T)
        if T_arr.ndim == 2 and T_arr.shape[1] == p and T_arr.shape[0] != q:
            raise ValueError(f"theta0, T: theta0 has length {q} but T has {T_arr.shape[0]} rows (T G maps theta to "
                             f"R^q, q = len(theta0)); expected a T of shape ({q}, {p}) or a theta0 of length "
                             f"{T_arr.shape[0]}")
        T = as_matrix("T", T_arr, (q, p))
        P = positive_definite("P", P, q)
        self.gamma = positive_scalar("gamma", gamma)
        if G_jacobian is not None:
            call_checked("G_jacobian", G_jacobian, (theta0.copy(),), (p, q))
        self.G, self.G_jacobian, self.T, self.P = G, G_jacobian, T, P
        self.p, self.q = p, q
        self.theta0 = theta0
        self._PT = P @ T
        # Metric of the projection: Euclidean, that of V = |e|^2 / 2, which A4 in the P-form
        # (a - b)^T P (W(a) - W(b)) >= rho |a - b|^2 makes decrease (see .projection).
        self._W = np.eye(q)

    def _finish_init(self, projection):
        """Set the projection, the state and the backend (after ``_params`` is set)."""
        self.projection = as_projection(projection, self.q)
        if self.projection is not None:
            _check_inside(self.projection, self.theta0)
        self._aux = np.zeros(1 + self.p)
        # The state lives at the start of the buffer of the compiled entry of update (laid out by _make_entry)
        state = self.initial_state()
        self._n_state = state.size
        self._buf = state.copy()
        self._bind_views()
        compiled_G = isinstance(self.G, CPUDispatcher) and (
            self.G_jacobian is None or isinstance(self.G_jacobian, CPUDispatcher))
        compiled_set = self.projection is None or type(self.projection) is Box
        self.backend = "numba" if compiled_G and compiled_set else "python"
        self._G_kernels = (self.G, self.G_jacobian)      # what the compiled step calls
        #: compile a plain-Python ``G`` (and ``G_jacobian``) with numba at the first ``update`` (False: keep Python)
        self.compile_G = True
        self._auto_pending = not compiled_G and compiled_set
        self._entry = None           # compiled entry of update, set by the first compiled step (_step)

    def _bind_views(self) -> None:
        self._sview = self._buf[:self._n_state]
        self._theta_view = self._buf[self._n1:self._n_state]

    @property
    def _state(self) -> np.ndarray:
        """The flat state: a view of the buffer of the compiled entry (assigning copies into it)."""
        return self._sview

    @_state.setter
    def _state(self, value) -> None:
        value = np.asarray(value, dtype=float)
        if value.shape != self._sview.shape:
            raise ValueError(f"state: expected shape {self._sview.shape}, got {value.shape}")
        self._sview[:] = value

    def __getstate__(self):
        # views do not survive pickle or deepcopy (they become copies): rebuilt by __setstate__; the entry is
        # found again (or compiled) at the next update
        d = self.__dict__.copy()
        for k in ("_sview", "_theta_view", "_entry_kernel"):
            d.pop(k, None)
        d["_buf"] = self._sview.copy()
        d["_entry"] = None
        return d

    def __setstate__(self, d) -> None:
        self.__dict__.update(d)
        self._bind_views()

    # -- layout --------------------------------------------------------
    def initial_state(self) -> np.ndarray:
        return np.concatenate([self._first_initial(), self.theta0])

    def _first_initial(self) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def _first_field(self, first, y, omega) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def output(self, state) -> np.ndarray:
        return state[self._n1:]

    @property
    def theta_hat(self) -> np.ndarray:
        """Current estimate of ``theta`` (eq. (thet))."""
        return self._state[self._n1:].copy()

    def _mix(self, state):
        calY = np.empty(self.p)
        delta = self._mix_kernel(np.ascontiguousarray(state, dtype=float), self._params, self.p, self.q, calY)
        return float(delta), calY

    def delta_of(self, state) -> float:
        return self._mix(state)[0]

    @property
    def delta(self) -> float:
        """``Delta`` of the current state."""
        return self.delta_of(self._state)

    @property
    def calY(self) -> np.ndarray:
        """``calY`` of the current state (``= Delta G(theta)`` for exact regression data)."""
        return self._mix(self._state)[1]

    @property
    def effective_rate(self) -> float:
        """``gamma Delta^2``: the rate of the second stage (eq. (thet)); the error decays like ``exp(-rho int gamma Delta^2)``."""
        return self.gamma * self.delta ** 2

    def jacobian_G(self, theta) -> np.ndarray:
        """``dG/dtheta`` at ``theta``: the user's Jacobian or central differences."""
        if self.G_jacobian is not None:
            return np.asarray(self.G_jacobian(theta), dtype=float)
        return _fd_jacobian_py(self.G, theta, np.asarray(self.G(theta), dtype=float))

    # -- continuous-time face ------------------------------------------
    def rhs(self, state, y, omega) -> np.ndarray:
        """Vector field of the first stage and of eq. (thet) (projected when a set is given).

        ``y`` has shape (m,), ``omega`` shape (p, m).
        """
        state = np.ascontiguousarray(state, dtype=float)
        n1 = self._n1
        d_first = self._first_field(state[:n1], y, omega)
        delta, calY = self._mix(state)
        th = state[n1:]
        G_hat = np.asarray(self.G(th), dtype=float)
        d_th = K.second_stage_field(delta, calY, G_hat, self._PT, self.gamma)
        if self.projection is not None:
            d_th = tangent_checked(self.projection, th, d_th, self._W)
        return np.concatenate([d_first, d_th])

    @property
    def constants(self) -> np.ndarray:
        """Copy of the constants the compiled kernels take (``[rate, gamma, P T, ...]``, layouts in
        :mod:`._kernels_ext`)."""
        return self._params.copy()

    #: compiled continuous field and mixing of the state (:mod:`._fields`), None where the engine has none
    _field_kernel = None
    _field_mix = None
    _field_first_step = None

    def compiled_field(self):
        """:class:`~powerbalance.estimators._fields.CompiledField`: what the compiled engine integrates.

        ``field(state, y, omega, params, p, m, q, G_hat, scratch, out) -> Delta``
        writes :meth:`rhs` (first stage and eq. (thet)) into ``out``,
        ``mix(state, params, p, q, scratch) -> Delta`` leaves ``calY`` in the
        scratch, and ``first_step`` is the collocation step of the first stage
        alone (signatures and scratch size in :mod:`powerbalance.estimators._fields`);
        ``params`` is a copy of the estimator's constants and ``n1`` the size
        of the first stage (``theta_hat`` is ``state[n1:]``).

        Raises
        ------
        TypeError
            The estimator has no compiled field (G+D runs in its own partitioned
            scheme) or has a parameter projection.
        """
        if self._field_kernel is None:
            raise TypeError(f"{type(self).__name__} has no compiled continuous field")
        return FK.CompiledField(self._field_kernel, self._field_mix, self._params.copy(), self._n1,
                                self._field_first_step)

    def compiled_projection(self):
        """Constants of the projection's continuous face for the compiled engine, or None without one.

        ``[lower, upper, layer, P]`` of a :class:`~.projection.Box`, applied to
        the field of ``theta_hat`` by :func:`._fields.box_tangent_flat` exactly
        as :meth:`rhs` applies :meth:`Box.tangent`.

        Raises
        ------
        TypeError
            A projection set other than a Box (it runs from Python).
        """
        if self.projection is None:
            return None
        if type(self.projection) is not Box:
            raise TypeError(f"the projection {self.projection!r} has no compiled face (a Box has)")
        return self.projection.continuous_tail(self._W)

    # -- sampled-data face ---------------------------------------------
    def _box_offset(self) -> int:
        return self._params.size if type(self.projection) is Box else -1

    def compiled_step(self):
        """``(kernel, params, aux)`` of the compiled-step protocol (see :meth:`AbstractEstimator.compiled_step`).

        ``kernel`` does first stage, mixing, second stage and projection; after
        a call ``aux[0] = Delta`` and ``aux[1:1 + p] = calY``. ``params`` is
        ``_params`` followed by the projection tail ``[lower, upper, W]`` (``W = I``, see :mod:`.projection`)
        when the projection is a :class:`Box`.

        Raises
        ------
        TypeError
            ``G`` (or ``G_jacobian``) is not a numba ``@njit`` function, or the
            projection is a Python :class:`ConvexSet`: the step then runs from Python.
        """
        if self.backend != "numba":
            raise TypeError(f"compiled_step: {type(self).__name__} needs G (and G_jacobian) compiled with numba "
                            "@njit and no projection or a Box; this one runs from Python (backend 'python')")
        return self._step_kernel(), self._step_params(), np.zeros(1 + self.p)

    def _step_params(self) -> np.ndarray:
        """``_params`` and the projection's tail, for the current projection."""
        if self._box_offset() < 0:
            return self._params.copy()
        return np.ascontiguousarray(np.concatenate([self._params, self.projection.tail(self._W)]))

    def _step_kernel(self):
        G, G_jac = self._G_kernels
        key = (self._first_stage_kernel, self._n1, self.p, self.q, G, G_jac, self._box_offset())
        if key not in _STEP_CACHE:
            _STEP_CACHE[key] = KX.make_mixing_step(self._first_stage_kernel, self._n1, self.p, self.q, G, G_jac,
                                                   key[-1])
        return _STEP_CACHE[key]

    def _make_entry(self) -> None:
        """Set ``_entry``, the compiled ``entry(buf, y, omega, dt) -> status`` of :meth:`update` (one per kernel
        and sizes), and lay out its buffer ``_buf`` (:func:`._kernels_ext.entry_layout`) around the state."""
        G, G_jac = self._G_kernels
        box_offset, params = self._box_offset(), self._step_params()
        n_params = params.size
        if self._entry_kind is None:
            kernel = self._step_kernel()
            key = (kernel, self._n1, self.p, self.q, n_params)
            if key not in _ENTRY_CACHE:
                _ENTRY_CACHE[key] = KX.make_buffered_entry(kernel, self.p, self.q, self._n1, n_params, _SAFE)
        else:
            normalized = self._entry_kind == "ngd"
            key = ("gd", self.p, self.q, n_params, G, G_jac, box_offset, normalized)
            if key not in _ENTRY_CACHE:
                _ENTRY_CACHE[key] = KX.make_gd_entry(self.p, self.q, n_params, G, G_jac, box_offset, normalized, _SAFE)
        lay = KX.entry_layout(self.p, self.q, self._n1, n_params, self._entry_kind is not None)
        buf = np.zeros(lay["size"])
        buf[:self._n_state] = self._sview
        buf[lay["params"]:lay["params"] + n_params] = params
        self._buf = buf
        self._bind_views()
        # the kernel for a (p, m > 1) omega, with the constants the entry reads (a projection set later is not seen)
        self._entry_kernel = (self._step_kernel(), buf[lay["params"]:lay["params"] + n_params])
        self._entry = _entry_point(_ENTRY_CACHE[key])

    def update(self, y, omega, dt) -> np.ndarray:
        """Advance by ``dt`` with ``y``, ``omega`` held; return the new estimate (see :meth:`AbstractEstimator.update`).

        Fast path (compiled backend, after the first call): a float ``y`` with a float64 ``omega`` of shape
        ``(p,)``, or the one-output rows of a result or of :meth:`SampledRegression.step` (``y`` of shape
        ``(1,)``, ``omega`` of shape ``(p, 1)``), and a float ``dt`` go straight to the compiled entry
        (:func:`._kernels_ext.make_gd_entry`), which checks ranges and finiteness itself and commits the state
        only on success; anything else, and any failure, takes the general path, which names what is wrong.
        Either way the result is a new array.
        """
        entry = self._entry
        if entry is not None and type(omega) is np.ndarray and omega.dtype is _F64 and type(dt) is float:
            if omega.ndim == 1:
                if isinstance(y, float) and entry(self._buf, y, omega, dt) == _OK:
                    return self._theta_view.copy()
            elif (omega.ndim == 2 and omega.shape[1] == 1 and type(y) is np.ndarray and y.shape == (1,)
                  and y.dtype is _F64 and entry(self._buf, float(y[0]), omega[:, 0], dt) == _OK):
                return self._theta_view.copy()
        return super().update(y, omega, dt)

    def _auto_compile(self) -> None:
        """Compile a plain-Python ``G`` (and ``G_jacobian``) with numba for the sampled face, once.

        Accepted only where the compiled function returns what the user's does
        (to 1e-12 relative) at ``theta0`` and two points around it; otherwise, or
        when numba cannot compile it, :class:`CompileFallbackWarning` says so and
        ``update`` runs from Python (~4x slower). The continuous face
        (:meth:`rhs`) keeps calling the user's functions.
        """
        self._auto_pending = False
        if not self.compile_G:
            return
        from numba import njit

        th0 = self.theta0
        pts = [th0, th0 * (1.0 + 1e-3) + 1e-3, th0 * (1.0 - 2e-3) - 1e-3]
        compiled = []
        for label, fn in (("G", self.G), ("G_jacobian", self.G_jacobian)):
            if fn is None or isinstance(fn, CPUDispatcher):
                compiled.append(fn)
                continue
            try:
                disp = _AUTO_COMPILED.get(fn)
                if disp is None:
                    disp = njit(fn)
                for th in pts:
                    want = np.asarray(fn(th.copy()), dtype=float)
                    got = np.asarray(disp(th.copy()), dtype=float)
                    if got.shape != want.shape or not np.allclose(got, want, rtol=1e-12, atol=1e-300):
                        raise ValueError(f"the compiled {label} returns {got.tolist()} at {th.tolist()}, "
                                         f"the function {want.tolist()}")
            except Exception as exc:  # noqa: BLE001 -- any refusal of numba's: run from Python, say why
                import warnings

                warnings.warn(f"{type(self).__name__}.update: {label} could not be compiled by numba "
                              f"({type(exc).__name__}: {str(exc).splitlines()[0][:200]}); update runs from "
                              "Python. Decorate it with numba.njit, or set compile_G = False to silence this",
                              CompileFallbackWarning, stacklevel=4)
                return
            compiled.append(disp)
            try:
                _AUTO_COMPILED[fn] = disp        # one compile per function for every estimator using it
            except TypeError:                    # not weak-referenceable
                pass
        self._G_kernels = (compiled[0], compiled[1])
        self.backend = "numba"

    def _step(self, y, omega, dt) -> int:
        if self._auto_pending:
            self._auto_compile()
        p, q, n1 = self.p, self.q, self._n1
        if self.backend == "numba":
            if self._entry is None:
                self._make_entry()
            if omega.shape[1] == 1:
                status = self._entry(self._buf, float(y[0]), omega[:, 0], dt)
                if status != K.BAD_INPUT:      # BAD_INPUT: |omega|^2 above the entry's bound, the kernel takes it
                    return status
        work = self._state.copy()
        if self.backend == "numba":
            kernel, params = self._entry_kernel
            status = kernel(work, params, y, omega, np.float64(dt), self._aux)
        else:
            status = self._first_stage_kernel(work, self._params, y, omega, dt, p, q, self._aux)
            if status == K.OK:
                th = work[n1:].copy()
                G_hat = np.asarray(self.G(th), dtype=float)
                J_G = self.jacobian_G(th)
                if G_hat.shape != (p,) or J_G.shape != (p, q):
                    raise ValueError(f"G: expected shapes ({p},) and Jacobian ({p}, {q}), got {G_hat.shape} and {J_G.shape}")
                status = KX.second_stage(work, self._params, n1, G_hat, J_G, dt, p, q, self._aux)
            if status == K.OK and self.projection is not None:
                work[n1:] = project_checked(self.projection, work[n1:], self._W)
        if status == K.OK:
            self._state = work
        return status
