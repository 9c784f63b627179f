"""The generated model function of a loop: layout of the state, constants and work array, and its source."""

from __future__ import annotations

import numpy as np

from .._numba_compat import cache_compile_result, cache_wrapper_address
from ..estimators import _fields
from ..estimators import _kernels as K
from ..model import Plant
from ..regression import PBEP, FilteredRegression, StandardLRE
from .codegen import _as_dispatcher, _Codegen, _probe, _probes
from .controller import _ControllerCode
from .calls import model_type as _model_type
from .status import FastCompileError
from .tableaus import _RADAU_A, _RADAU_DD, _RADAU_U1


def _b_name(pb, func) -> str:
    for sign, b, args in pb.known_terms:
        if b is func:
            return "b_sd" if pb.combined_form else ("b_s" if args == "all" else "b_d")
    return "b"


def _emit_inputs(cg: _Codegen, plant: Plant, regression, x0, up0, yp0, high_only: bool, indent=1):
    """Code filling the filter inputs ``v`` (all channels, or the high-pass ones only).

    The compiled counterpart of ``regression.inputs``; returns the list of
    channels that are structurally zero (absent ``b`` terms).
    """
    n, n_p = plant.n, plant.n_p
    zero: list[int] = []
    x_probes = _probes((x0.copy(),))                 # where the variants of functions of x alone are checked
    if isinstance(regression, PBEP):
        pb = regression.power_balance
        k = 0
        for term in (tm for tm in pb.terms if not tm.highpass):
            if not high_only:
                d = _as_dispatcher(f"phi_{term.name}", term.phi)
                args = (x0.copy(),) if term.args == "x" else (x0.copy(), up0.copy(), yp0.copy())
                val = _probe(f"phi_{term.name}", d, args)
                call = "x" if term.args == "x" else "x, up, yp"
                cg.value("_p", "phi_" + term.name, d, call, _probes(args), val, indent)
                cg.copy("v", k, "_p", val.reshape(term.size), sign=term.sign, indent=indent)
            k += term.size
        if pb.known_terms:
            if not high_only:
                cg.emit("_acc = 0.0", indent)
                for sign, func, args in pb.known_terms:
                    name = _b_name(pb, func)
                    d = _as_dispatcher(name, func)
                    pargs = (x0.copy(),) if args == "x" else (x0.copy(), up0.copy(), yp0.copy())
                    val = _probe(name, d, pargs)
                    call = "x" if args == "x" else "x, up, yp"
                    cg.value("_bv", name, d, call, _probes(pargs), val, indent)
                    cg.emit(f"_acc += {sign!r} * {cg.scalar('_bv', val)}", indent)
                cg.emit(f"v[{k}] = _acc", indent)
        else:
            zero.append(k)
            if not high_only:
                cg.emit(f"v[{k}] = 0.0", indent)
        k += 1
        for term in (tm for tm in pb.terms if tm.highpass):
            d = _as_dispatcher(f"phi_{term.name}", term.phi)
            val = _probe(f"phi_{term.name}", d, (x0.copy(),))
            cg.value("_p", "phi_" + term.name, d, "x", x_probes, val, indent)
            cg.copy("v", k, "_p", val.reshape(term.size), sign=term.sign, indent=indent)
            k += term.size
        if pb.b_S is not None:
            d = _as_dispatcher("b_S", pb.b_S)
            val = _probe("b_S", d, (x0.copy(),))
            cg.value("_bv", "b_S", d, "x", x_probes, val, indent)
            cg.emit(f"v[{k}] = {cg.scalar('_bv', val)}", indent)
        else:
            zero.append(k)
            cg.emit(f"v[{k}] = 0.0", indent)
    elif isinstance(regression, StandardLRE):
        nw = regression.n_w
        nW = n * nw
        if not high_only:
            d = _as_dispatcher("w_f", regression.w_f)
            val = _probe("w_f", d, (x0.copy(),))
            cg.value("_w", "w_f", d, "x", x_probes, val, indent)
            cg.copy("v", 0, "_w", val.reshape(n, nw), indent=indent)
            if regression.phi_g is not None:
                d = _as_dispatcher("phi_g", regression.phi_g)
                val = _probe("phi_g", d, (x0.copy(),))
                cg.value("_pg", "phi_g", d, "x", x_probes, val, indent)
                cg.emit(f"for _i in range({n}):", indent)
                cg.emit(f"for _k in range({nw}):", indent + 1)
                cg.emit("_s = 0.0", indent + 2)
                cg.emit(f"for _j in range({n_p}):", indent + 2)
                cg.emit(f"_s += {cg.ix('_pg', '_i', '_j', '_k')} * up[_j]", indent + 3)
                cg.emit(f"v[_i * {nw} + _k] += _s", indent + 2)
            if regression.b_f is not None:
                d = _as_dispatcher("b_f", regression.b_f)
                val = _probe("b_f", d, (x0.copy(),))
                cg.value("_bf", "b_f", d, "x", x_probes, val, indent)
                cg.copy("v", nW, "_bf", val.reshape(n), indent=indent)
            else:
                cg.emit(f"for _i in range({n}):", indent)
                cg.emit(f"v[{nW} + _i] = 0.0", indent + 1)
            if regression.B_g is not None:
                d = _as_dispatcher("B_g", regression.B_g)
                val = _probe("B_g", d, (x0.copy(),))
                cg.value("_Bg", "B_g", d, "x", x_probes, val, indent)
                cg.emit(f"for _i in range({n}):", indent)
                cg.emit(f"for _j in range({n_p}):", indent + 1)
                cg.emit(f"v[{nW} + _i] += {cg.ix('_Bg', '_i', '_j')} * up[_j]", indent + 2)
        if regression.b_f is None and regression.B_g is None:
            zero.extend(range(nW, nW + n))
        cg.emit(f"for _i in range({n}):", indent)
        cg.emit(f"v[{nW + n} + _i] = x[_i]", indent + 1)
    else:
        raise FastCompileError(
            f"engine='fast': regression of type {type(regression).__name__} is not supported (PBEP and StandardLRE "
            "are); use engine='scipy'"
        )
    return zero


def _assembly_maps(regression: FilteredRegression):
    """Linear maps ``Omega = A_low F_low + A_high pF_high``, ``Y = B_low F_low + B_high pF_high``.

    Obtained by probing ``regression.assemble`` with unit vectors (it is linear
    by construction), so any assembly the regression defines is reproduced.
    Returns dense matrices over the full channel list ``(low..., high...)``.
    """
    nl, nh = regression.n_low, regression.n_high
    p, my = regression.p, regression.m
    nch = nl + nh
    Om_map = np.zeros((p * my, nch))
    Y_map = np.zeros((my, nch))
    for c in range(nch):
        Fl, Fh = np.zeros(nl), np.zeros(nh)
        if c < nl:
            Fl[c] = 1.0
        else:
            Fh[c - nl] = 1.0
        Y, Om = regression.assemble(Fl, Fh)
        Om_map[:, c] = np.asarray(Om, dtype=float).reshape(p * my)
        Y_map[:, c] = np.asarray(Y, dtype=float).reshape(my)
    rng = np.random.default_rng(0)
    Fl, Fh = rng.standard_normal(nl), rng.standard_normal(nh)
    Y, Om = regression.assemble(Fl, Fh)
    vv = np.concatenate([Fl, Fh])
    if not (np.allclose(np.asarray(Om).reshape(-1), Om_map @ vv, atol=1e-12)
            and np.allclose(np.asarray(Y).reshape(-1), Y_map @ vv, atol=1e-12)):
        raise FastCompileError("engine='fast': regression.assemble is not linear in the filtered signals; "
                               "use engine='scipy'")
    return Om_map, Y_map


class _Layout:
    """Sizes and offsets of the state ``a``, the constants ``P`` and the work array ``W``."""

    def __init__(self, plant, regression, gd, n_est, q_used, ch_src, ch_high, n_params=2, o_out=0, nb=None,
                 n_c=0):
        """``n_est``: size of the estimator state carried in ``a`` (``q`` for G+D, ``p`` for the gradient,
        the whole state for an estimator inside the block); ``n_params``: its constants in ``P`` (G+D: set
        here); ``o_out``: offset of the estimate (what the controller sees) within it; ``nb``: size of
        a partitioned first stage (G+D: ``p + p^2``; required when ``gd``); ``n_c``: states of a dynamic
        controller, rows ``n_x:n`` of ``a`` right after the plant's (``n = n_x + n_c`` is what the driver
        calls the plant rows)."""
        self.n_x, self.n_c = plant.n, n_c
        self.n, self.m, self.n_p, self.nE = plant.n + n_c, plant.m, plant.n_p, plant.n_sources
        self.q_pl = plant.q
        self.r = regression.filter.order
        self.p, self.my = regression.p, regression.m
        self.nch_full = regression.n_low + regression.n_high
        self.ch_src, self.ch_high = ch_src, ch_high
        self.nch = ch_src.size
        self.nz = self.nch * self.r
        self.gd = gd
        self.q = n_est if gd else 0
        self.ne = n_est                                    # estimate held in a
        self.o_out = o_out
        self.nb = nb if gd else 0                          # partitioned first stage, e.g. (theta_g, Phi)
        self.na = self.n + self.nz + self.ne
        self.q_used = q_used
        o = 0
        self.o_theta = o; o += self.q_pl
        self.o_E = o; o += self.nE
        self.o_A = o; o += self.r * self.r
        self.o_B = o; o += self.r
        self.o_C = o; o += self.r
        self.o_est = o
        o += n_params
        self.nP = o
        w = 0
        self.o_u = w; w += self.m
        self.o_up = w; w += self.n_p
        self.o_yp = w; w += self.n_p
        self.o_dx = w; w += self.n                         # dx/dt, then dxc/dt
        self.o_v = w; w += self.nch_full
        self.o_thu = w; w += q_used
        self.o_Y = w; w += self.my
        self.o_Om = w; w += self.p * self.my
        self.o_F = w; w += self.nch
        self.nW = w


def _generate(plant, regression, controller, sources, est0, x0, theta, gd, G_disp, Om_map, Y_map, field=None,
              n_params=None, n_proj=0):
    """Generate and compile the model, filter and assembly code for these objects.

    Functions (structure as literals, numbers in the constant array ``P``):

    * ``model_eval(t, x, [xc,] est, theta, E, u, up, yp, dx, v, th_used)`` -- control,
      ports, outputs, plant (and controller) field and filter inputs (``ClosedLoop.rhs`` up to the filters);
    * ``high_inputs(x, v)`` -- the high-pass filter inputs only;
    * ``plant_rows(t, y, P, W, out)`` -- rows of ``x``, ``xc`` and ``z`` of the smooth block;
    * ``signals(y, out, P, W)`` -- ``F[.]``, ``pF[.]`` and the assembly of ``(Y, Omega)``;
    * ``signals_rate(y, F, P, sd)`` -- ``d/dt (Y, Omega)`` along the field ``F``;
    * ``est_rows(y, P, bd, W, out)`` -- the estimate rows (eq. (thet) with
      ``bd = (Delta, calY)``, eq. (graest), or the whole field of an estimator
      inside the block, ``field = (kernel, mix, params, n1)`` of
      :meth:`~powerbalance.estimators.mixing.MixingEstimator.compiled_field`);
    * ``delta_at(y, P, W, out)`` -- ``Delta`` of the estimator state into ``out[0]``;
    * ``model(op, t, y, P, bd, W, out)`` -- the single entry the driver calls,
      dispatching on ``op`` to the functions above (compiled with an explicit
      signature; the others are inlined into it).

    The smooth state is ``y = [x, xc, z, estimator]``: the states ``xc`` of a
    dynamic controller (none for a static one) follow the plant's, and the
    layout's ``n`` counts both (:mod:`.controller`).
    """
    cg = _Codegen()
    x0 = np.ascontiguousarray(x0, dtype=float)
    est0 = np.ascontiguousarray(est0, dtype=float)
    theta = np.ascontiguousarray(theta, dtype=float)
    ctl = _ControllerCode(controller, plant.m, x0, est0)
    E0, zero = _emit_plant_side(cg, plant, regression, ctl, sources, x0, theta)
    # channels that are integrated: used by the assembly and not structurally zero
    used = (np.any(Om_map != 0.0, axis=0) | np.any(Y_map != 0.0, axis=0))
    used[zero] = False
    ch_src = np.flatnonzero(used).astype(np.int64)
    L = _layout_of(plant, regression, gd, est0, ctl, ch_src, field, n_params, n_proj)
    g = _Gen(cg, L, plant.n, plant.n + ctl.n_c, L.nz, L.ne, ctl)
    _emit_plant_rows(g, plant)
    _emit_signals(g, Om_map[:, ch_src], Y_map[:, ch_src])
    _emit_est_rows(g, gd, field, G_disp, est0, n_proj)
    _emit_first_stage(g, gd, field, est0)
    _emit_delta_at(g, gd, field, est0)
    _emit_dispatch(cg)
    model_t = _model_type()
    names = ["model_eval", "control", "high_inputs", "plant_rows", "control_at", "signals", "signals_rate", "est_rows",
             "first_stage", "delta_at", "model"]
    cg.const("_SCR0", L.nW)            # scratch buffers of the allocation-free calls follow the fixed layout
    L.nW += cg.scratch_size
    funcs, src = cg.compile(names, inline=("model_eval", "control", "high_inputs", "plant_rows", "control_at",
                                           "signals", "signals_rate", "est_rows", "first_stage", "delta_at"),
                            signatures={"model": model_t.signature})
    cache_wrapper_address(funcs["model"], model_t.signature)
    cache_compile_result(funcs["model"], model_t.signature)     # unboxed at every run (_numba_compat)
    info = dict(zero_channels=zero, E0=E0, source=src, th_used0=ctl.th_used0, n_c=ctl.n_c,
                autonomous=ctl.time_invariant(sources if callable(sources) and plant.n_sources else None))
    return funcs, L, info


class _Gen:
    """What the emitters of :func:`_generate` share: the code generator, the layout, the rows of ``y`` and the
    controller's arguments as slices of ``y = [x, xc, z, estimate]``."""

    def __init__(self, cg, L, n, nx, nz, ne, ctl):
        self.cg, self.L, self.n, self.nx, self.nz, self.ne = cg, L, n, nx, nz, ne
        self.o_e = nx + nz + L.o_out                # the estimate (controller's input) in y
        self.ctl_args = ", ".join([f"y[0:{n}]"] + ([f"y[{n}:{nx}]"] if ctl.n_c else [])
                                  + [f"y[{self.o_e}:{nx + nz + ne}]"])

    @staticmethod
    def sl(name, o, k):
        return f"{name}[{o}:{o + k}]"


def _emit_plant_side(cg, plant, regression, ctl, sources, x0, theta):
    """``model_eval`` (control, ports, outputs, plant and controller field, filter inputs), ``control`` and
    ``high_inputs``; returns the sources at t = 0 and the structurally zero channels."""
    n, m, n_p, nE = plant.n, plant.m, plant.n_p, plant.n_sources
    cg.emit(f"def model_eval(t, {ctl.args}, theta, E, u, up, yp, dx, v, th_used, _S):", 0)
    # controller: th_used = recover(est); u = beta(x, th_used, t), law(t, x, th_used) or h_c(t, x, xc, th_used)
    ctl.emit_control(cg)
    u0 = ctl.u0
    cg.emit(f"for _i in range({m}):")
    cg.emit("up[_i] = u[_i]", 2)
    # sources E(t): constant (in P) or compiled callable
    if nE:
        if callable(sources):
            src_fn = _as_dispatcher("sources", sources)
            E0 = _probe("sources", src_fn, (0.0,))
            if E0.size != nE:
                raise FastCompileError(f"engine='fast': sources returned shape {E0.shape}; expected ({nE},)")
            cg.value("_E", "sources", src_fn, "t", _probes((0.0,)), E0)
            cg.copy("up", m, "_E", E0 if E0.ndim <= 1 else E0.reshape(nE))
            E0 = np.asarray(E0, dtype=float).reshape(nE)
        else:
            E0 = np.asarray(sources, dtype=float).reshape(nE)
            cg.emit(f"for _i in range({nE}):")
            cg.emit(f"up[{m} + _i] = E[_i]", 2)
    else:
        E0 = np.zeros(0)
    up0 = np.concatenate([u0, E0])
    # outputs y_p = h(x, theta) + j(x, theta) u_p
    xt_probes = _probes((x0.copy(), theta.copy()))    # where the variants of h, j, f, g are checked
    if plant.h is not None:
        h = _as_dispatcher("h", plant.h)
        yp0 = _probe("h", h, (x0.copy(), theta.copy()))
        cg.value("_h", "h", h, "x, theta", xt_probes, yp0)
        cg.copy("yp", 0, "_h", yp0.reshape(n_p))
        yp0 = np.asarray(yp0, dtype=float).reshape(n_p)
    else:
        yp0 = np.zeros(n_p)
        cg.emit(f"for _i in range({n_p}):")
        cg.emit("yp[_i] = 0.0", 2)
    if plant.j is not None:
        j = _as_dispatcher("j", plant.j)
        j0 = _probe("j", j, (x0.copy(), theta.copy()))
        cg.value("_jm", "j", j, "x, theta", xt_probes, j0)
        cg.emit(f"for _i in range({n_p}):")
        cg.emit("_s = 0.0", 2)
        cg.emit(f"for _k in range({n_p}):", 2)
        cg.emit(f"_s += {cg.ix('_jm', '_i', '_k')} * up[_k]", 3)
        cg.emit("yp[_i] += _s", 2)
        yp0 = yp0 + np.asarray(j0, dtype=float).reshape(n_p, n_p) @ up0
    # plant dx = f(x, theta) + g(x, theta) u_p
    f = _as_dispatcher("f", plant.f)
    g = _as_dispatcher("g", plant.g)
    f0 = _probe("f", f, (x0.copy(), theta.copy()))
    g0 = _probe("g", g, (x0.copy(), theta.copy()))
    cg.value("_fx", "f", f, "x, theta", xt_probes, f0)
    cg.value("_gx", "g", g, "x, theta", xt_probes, g0)
    cg.emit(f"for _i in range({n}):")
    cg.emit("_s = _fx[_i]", 2)
    cg.emit(f"for _k in range({n_p}):", 2)
    cg.emit(f"_s += {cg.ix('_gx', '_i', '_k')} * up[_k]", 3)
    cg.emit("dx[_i] = _s", 2)
    ctl.emit_field(cg, n)                 # dx[n:nx] = f_c(t, x, xc, th_used)
    zero = _emit_inputs(cg, plant, regression, x0, up0, yp0, high_only=False)
    cg.emit("return")
    cg.emit("", 0)
    cg.emit(f"def control(t, {ctl.args}, u, th_used, _S):", 0)
    ctl.emit_control(cg)
    cg.emit("return")
    cg.emit("", 0)
    cg.emit("def high_inputs(x, v, _S):", 0)
    _emit_inputs(cg, plant, regression, x0, up0, yp0, high_only=True)
    cg.emit("return")

    return E0, zero


def _layout_of(plant, regression, gd, est0, ctl, ch_src, field, n_params, n_proj):
    """The layout of the loop's arrays for the estimator's scheme (G+D, gradient, partitioned, in the block)."""
    ch_high = ch_src >= regression.n_low
    pq = regression.p
    nq = ctl.th_used0.size
    if field is None and gd:    # G+D: [gamma_g, gamma, PT, theta_g0]; normalised G+D: then mu
        base = n_params if n_params is not None else 2 + est0.size * pq + pq
        L = _Layout(plant, regression, gd, est0.size, nq, ch_src, ch_high, n_params=base + n_proj,
                    nb=pq + pq * pq, n_c=ctl.n_c)
    elif field is None:         # gradient: [unused, gamma]
        base = 2
        L = _Layout(plant, regression, gd, est0.size, nq, ch_src, ch_high, n_params=base + n_proj,
                    n_c=ctl.n_c)
    elif gd:       # partitioned: the estimator's first stage outside the block (ops 7, 8)
        base = field.params.size
        L = _Layout(plant, regression, gd, est0.size, nq, ch_src, ch_high,
                    n_params=base + n_proj, nb=field.n1, n_c=ctl.n_c)
    else:          # the whole estimator state in the block
        base = field.params.size
        L = _Layout(plant, regression, gd, field.n1 + est0.size, nq, ch_src, ch_high,
                    n_params=base + n_proj, o_out=field.n1, n_c=ctl.n_c)
    L.o_proj = L.o_est + base               # the projection's constants (compiled_projection) follow
    return L


def _emit_plant_rows(g, plant):
    """``plant_rows`` (rows of ``x``, ``xc`` and ``z``) and ``control_at``."""
    cg, L, nx, ctl_args, sl = g.cg, g.L, g.nx, g.ctl_args, g.sl
    m, n_p, nE, r = plant.m, plant.n_p, plant.n_sources, L.r
    # plant_rows
    cg.emit("", 0)
    cg.emit("def plant_rows(t, y, P, W, out):", 0)
    cg.emit(f"model_eval(t, {ctl_args}, {sl('P', L.o_theta, L.q_pl)}, {sl('P', L.o_E, nE)}, "
            f"{sl('W', L.o_u, m)}, {sl('W', L.o_up, n_p)}, {sl('W', L.o_yp, n_p)}, {sl('W', L.o_dx, nx)}, "
            f"{sl('W', L.o_v, L.nch_full)}, {sl('W', L.o_thu, L.q_used)}, W)")
    cg.emit(f"for _i in range({nx}):")
    cg.emit(f"out[_i] = W[{L.o_dx} + _i]", 2)
    for c, src in enumerate(L.ch_src):
        base = nx + c * r
        cg.emit(f"_vc = W[{L.o_v + int(src)}]")
        cg.emit(f"for _i in range({r}):")
        cg.emit(f"_s = P[{L.o_B} + _i] * _vc", 2)
        cg.emit(f"for _k in range({r}):", 2)
        cg.emit(f"_s += P[{L.o_A} + _i * {r} + _k] * y[{base} + _k]", 3)
        cg.emit(f"out[{base} + _i] = _s", 2)
    cg.emit("return")

    cg.emit("", 0)
    cg.emit("def control_at(t, y, P, W):", 0)
    cg.emit(f"control(t, {ctl_args}, {sl('W', L.o_u, m)}, {sl('W', L.o_thu, L.q_used)}, W)")
    cg.emit("return")



def _emit_signals(g, Om_u, Y_u):
    """``signals`` (filtered values and the assembly of ``(Y, Omega)``, coefficients ``Om_u``, ``Y_u`` of the
    integrated channels) and ``signals_rate`` (their rates)."""
    cg, L, n, nx = g.cg, g.L, g.n, g.nx
    r = L.r
    # signals: filtered values and assembly
    cg.emit("", 0)
    cg.emit("def signals(y, out, P, W):", 0)
    for c in range(L.nch):
        base = nx + c * r
        srcarr = "out" if L.ch_high[c] else "y"
        cg.emit("_s = 0.0")
        cg.emit(f"for _i in range({r}):")
        cg.emit(f"_s += P[{L.o_C} + _i] * {srcarr}[{base} + _i]", 2)
        cg.emit(f"W[{L.o_F + c}] = _s")
    for dst in range(L.p * L.my):
        terms = [f"{Om_u[dst, c]!r} * W[{L.o_F + c}]" for c in range(L.nch) if Om_u[dst, c] != 0.0]
        cg.emit(f"W[{L.o_Om + dst}] = {' + '.join(terms) if terms else '0.0'}")
    for dst in range(L.my):
        terms = [f"{Y_u[dst, c]!r} * W[{L.o_F + c}]" for c in range(L.nch) if Y_u[dst, c] != 0.0]
        cg.emit(f"W[{L.o_Y + dst}] = {' + '.join(terms) if terms else '0.0'}")
    cg.emit("return")

    # signals_rate: d/dt (Y, Omega) along the flow, from the filter rows (exact) and the
    # high-pass inputs' rate (central difference of high_inputs along dx/dt)
    cg.emit("", 0)
    cg.emit("def signals_rate(y, F, P, _S, sd):", 0)
    cg.emit(f"_vp = {cg.buffer('rate_vp', L.nch_full)}")
    cg.emit(f"_vm = {cg.buffer('rate_vm', L.nch_full)}")
    cg.emit(f"_xp = {cg.buffer('rate_xp', n)}")
    cg.emit(f"_xm = {cg.buffer('rate_xm', n)}")
    cg.emit("_fm = 0.0")
    cg.emit("_xa = 1.0")
    cg.emit(f"for _i in range({n}):")
    cg.emit("_fm = max(_fm, abs(F[_i]))", 2)
    cg.emit("_xa = max(_xa, abs(y[_i]))", 2)
    cg.emit("_dl = 6.0554544523933395e-06 * _xa / _fm if _fm > 0.0 else 1.0")
    cg.emit(f"for _i in range({n}):")
    cg.emit("_xp[_i] = y[_i] + _dl * F[_i]", 2)
    cg.emit("_xm[_i] = y[_i] - _dl * F[_i]", 2)
    cg.emit("high_inputs(_xp, _vp, _S)")
    cg.emit("high_inputs(_xm, _vm, _S)")
    for c, src in enumerate(L.ch_src):
        base = nx + c * r
        cg.emit(f"_r{c} = 0.0")
        if L.ch_high[c]:
            cg.emit(f"_vd = (_vp[{int(src)}] - _vm[{int(src)}]) / (2.0 * _dl)")
            cg.emit(f"for _i in range({r}):")
            cg.emit(f"_d = P[{L.o_B} + _i] * _vd", 2)
            cg.emit(f"for _k in range({r}):", 2)
            cg.emit(f"_d += P[{L.o_A} + _i * {r} + _k] * F[{base} + _k]", 3)
            cg.emit(f"_r{c} += P[{L.o_C} + _i] * _d", 2)
        else:
            cg.emit(f"for _i in range({r}):")
            cg.emit(f"_r{c} += P[{L.o_C} + _i] * F[{base} + _i]", 2)
    for dst in range(L.my):
        terms = [f"{Y_u[dst, c]!r} * _r{c}" for c in range(L.nch) if Y_u[dst, c] != 0.0]
        cg.emit(f"sd[{dst}] = {' + '.join(terms) if terms else '0.0'}")
    for dst in range(L.p * L.my):
        terms = [f"{Om_u[dst, c]!r} * _r{c}" for c in range(L.nch) if Om_u[dst, c] != 0.0]
        cg.emit(f"sd[{L.my + dst}] = {' + '.join(terms) if terms else '0.0'}")
    cg.emit("return")


def _emit_est_rows(g, gd, field, G_disp, est0, n_proj):
    """``est_rows``: the estimate's rows (eq. (thet) with ``bd = (Delta, calY)``, eq. (graest), or the whole
    field of an estimator inside the block), projected smoothly onto a box if ``n_proj``."""
    cg, L, nx, nz, ne, o_e, sl = g.cg, g.L, g.nx, g.nz, g.ne, g.o_e, g.sl
    cg.emit("", 0)
    cg.emit("def est_rows(y, P, bd, W, out):", 0)
    p, my, q = L.p, L.my, L.q
    if gd:
        cg.const("_second_stage_field_into", K.second_stage_field_inline)
        G0 = _probe("G", G_disp, (est0.copy(),))
        cg.emit("_S = W")
        if not cg.value("_Gh", "G", G_disp, f"y[{nx + nz}:{nx + nz + ne}]", _probes((est0.copy(),)), G0):
            cg.emit("_Gh = np.asarray(_Gh, dtype=np.float64)")
        cg.emit(f"_second_stage_field_into(bd[0], bd[1:{1 + p}], _Gh, P[{L.o_est + 2}:{L.o_est + 2 + q * p}], "
                f"np.int64({q}), P[{L.o_est + 1}], out[{nx + nz}:{nx + nz + ne}])")
        th_rows = (nx + nz, nx + nz + ne)
    elif field is None:
        cg.const("_gradient_field_into", K.gradient_field_into)
        cg.emit(f"_gradient_field_into(y[{nx + nz}:{nx + nz + ne}], W[{L.o_Y}:{L.o_Y + my}], "
                f"W[{L.o_Om}:{L.o_Om + p * my}], {my}, P[{L.o_est + 1}], out[{nx + nz}:{nx + nz + ne}])")
    else:
        q_e = est0.size
        cg.const("_est_field", field[0])
        G0 = _probe("G", G_disp, (est0.copy(),))
        cg.emit("_S = W")
        if not cg.value("_Gh", "G", G_disp, f"y[{o_e}:{nx + nz + ne}]", _probes((est0.copy(),)), G0):
            cg.emit("_Gh = np.asarray(_Gh, dtype=np.float64)")
        cg.emit(f"_est_field(y[{nx + nz}:{nx + nz + ne}], W[{L.o_Y}:{L.o_Y + my}], W[{L.o_Om}:{L.o_Om + p * my}], "
                f"{sl('P', L.o_est, field[2].size)}, {p}, {my}, {q_e}, _Gh, {cg.buffer('mix', _fields.SCRATCH(p))}, "
                f"out[{nx + nz}:{nx + nz + ne}])")
        th_rows = (o_e, nx + nz + ne)
    if n_proj:     # the smooth projection of the estimate's field (Box.tangent), as in MixingEstimator.rhs
        q_e = est0.size
        cg.const("_box_tangent", _fields.box_tangent_flat)
        cg.emit(f"_box_tangent(y[{th_rows[0]}:{th_rows[1]}], out[{th_rows[0]}:{th_rows[1]}], "
                f"{sl('P', L.o_proj, n_proj)}, {q_e}, {cg.buffer('proj', _fields.PROJ_SCRATCH(q_e))})")
    cg.emit("return")


def _emit_first_stage(g, gd, field, est0):
    """``first_stage``: an estimator's own partitioned first stage (op 7: its mixing, op 8: its Radau step)."""
    cg, L, sl = g.cg, g.L, g.sl
    p, my = L.p, L.my
    cg.emit("", 0)
    cg.emit("def first_stage(op, t, y, P, bd, W, out):", 0)
    if field is not None and gd:
        npar = field.params.size
        cg.const("_fs_mix", field.mix)
        cg.const("_fs_step", field.first_step)
        cg.const("_RA", _RADAU_A)
        cg.const("_RDD", _RADAU_DD)
        cg.emit("_S = W")
        cg.emit("if op == 7:")
        buf = cg.buffer("fs_mix", _fields.SCRATCH(p))
        cg.emit(f"out[0] = _fs_mix(y, {sl('P', L.o_est, npar)}, {p}, {est0.size}, {buf})", 2)
        cg.emit(f"for _i in range({p}):", 2)
        cg.emit(f"out[1 + _i] = {buf}[{2 * p * p + p} + _i]", 3)
        cg.emit("else:")
        cg.emit(f"_fs_step(y, t, bd, {sl('P', L.o_est, npar)}, {p}, {my}, {est0.size}, _RA, _RDD, "
                f"{_RADAU_U1!r}, out)", 2)
    cg.emit("return")


def _emit_delta_at(g, gd, field, est0):
    """``delta_at``: ``Delta`` of the estimator state (inside the block) into ``out[0]``."""
    cg, L, nz, nx, ne, sl = g.cg, g.L, g.nz, g.nx, g.ne, g.sl
    p = L.p
    cg.emit("", 0)
    cg.emit("def delta_at(y, P, W, out):", 0)
    if field is None or gd:
        cg.emit("out[0] = 0.0")
    else:
        cg.const("_est_mix", field[1])
        cg.emit("_S = W")
        cg.emit(f"out[0] = _est_mix(y[{nx + nz}:{nx + nz + ne}], {sl('P', L.o_est, field[2].size)}, {p}, "
                f"{est0.size}, {cg.buffer('mix_d', _fields.SCRATCH(p))})")
    cg.emit("return")


def _emit_dispatch(cg):
    """``model(op, t, y, P, bd, W, out)``, the one function the driver calls, dispatching on ``op``."""
    # the one function the driver calls: model(op, t, y, P, bd, W, out)
    cg.emit("", 0)
    cg.emit("def model(op, t, y, P, bd, W, out):", 0)
    # each piece is called at one site: the pieces are inlined at numba IR level, and a second call site compiles
    # its code twice (measured on the circuit: the model's compile 3.8-4.0 -> 2.2 s for G+D, 6.1-6.7 -> 2.6 s for
    # LS+D, the same run times)
    cg.emit("if op <= 3:        # 0: the field of the smooth block (u, th_used, v, Y, Omega left in W)")
    cg.emit("if op <= 1:       # 0, 1: plant and filter rows", 2)
    cg.emit("plant_rows(t, y, P, W, out)", 3)
    cg.emit("if op == 0 or op == 2:   # (Y, Omega) from the filter states in y and their rates in out", 2)
    cg.emit("signals(y, out, P, W)", 3)
    cg.emit("if op == 0 or op == 3:   # estimate rows, with (Delta, calY) = bd", 2)
    cg.emit("est_rows(y, P, bd, W, out)", 3)
    cg.emit("elif op == 4:      # d/dt (Y, Omega) into out, along the field passed as bd")
    cg.emit("signals_rate(y, bd, P, W, out)", 2)
    cg.emit("elif op == 6:      # Delta of the estimator state into out[0]")
    cg.emit("delta_at(y, P, W, out)", 2)
    cg.emit("elif op == 7 or op == 8:   # partitioned first stage: mixing of b = y / Radau step of length t")
    cg.emit("first_stage(op, t, y, P, bd, W, out)", 2)
    cg.emit("else:              # control and th_used into W")
    cg.emit("control_at(t, y, P, W)", 2)
    cg.emit("return")
