"""Figures of closed-loop runs and of the paper's §5 (the only module that imports matplotlib).

* :func:`plot_result` -- panels of one :class:`~powerbalance.results.SimulationResult`
  (estimates, states, control, Delta, error); behind ``SimulationResult.plot()``.
* :func:`plot_estimates`, :func:`plot_states`, :func:`plot_control`, :func:`plot_delta`,
  :func:`plot_error` -- one panel each, drawn onto an ``Axes``.
* :func:`example_figures` -- for the circuit of §5.2 the paper's Figs. 2-5 (G+D estimates,
  G+D ``x2`` against ``kappa``, gradient ``Theta_hat``, gradient ``x2``), plus ``Delta(t)``
  and the parameter error of both schemes on a log scale; the same set for §5.1.
* :func:`robustness_figures` -- convergence-region maps and the noise study of
  :mod:`powerbalance.robustness`.

Estimates are solid with their true values dashed in the same colour; states are solid with
the set-point ``x_star`` dashed. Figures made here without an ``ax`` come from pyplot in
:func:`plot_result` (so they show in an interactive session) and from a bare
``matplotlib.figure.Figure`` on an Agg canvas in :func:`example_figures` (no global backend
state: safe in scripts and the CLI; save them with ``fig.savefig``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Mapping, Sequence

import numpy as np

if TYPE_CHECKING:  # for annotations only: results imports plotting lazily (result.plot())
    from .results import SimulationResult

__all__ = ["plot_result", "plot_estimates", "plot_states", "plot_control", "plot_delta", "plot_error",
           "example_figures", "robustness_figures", "PANELS"]

PANELS = ("estimates", "states", "control", "delta", "error")
ERROR_FLOOR = 1e-16  # errors below this are drawn at it: a log axis cannot show 0

_SCHEME = {"gd": "G+D on the PBEP", "gradient": "gradient on the standard LRE", "lsd": "LS+D on the PBEP",
           "drem": "DREM on the PBEP", "ngd": "normalised G+D on the PBEP"}
_ESTIMATES_THETA = ("lsd", "drem", "ngd")  # estimate theta like G+D: same symbols


def _scheme(result: SimulationResult) -> str:
    return result.settings.get("estimator", "")


def _symbol_scheme(result: SimulationResult) -> str:
    scheme = _scheme(result)
    return "gd" if scheme in _ESTIMATES_THETA else scheme


def _symbols(result: SimulationResult) -> dict:
    # the example's symbols (Example.symbols) travel with its results; other systems get generic ones
    return result.settings.get("symbols") or {}


def _estimate_labels(result: SimulationResult):
    k = result.theta_hat.shape[1]
    labels = _symbols(result).get(_symbol_scheme(result))
    if labels is None or len(labels) != k:
        labels = [(rf"$\hat\vartheta_{{{i + 1}}}$", rf"$\vartheta_{{{i + 1}}}$") for i in range(k)]
    return labels


def _state_labels(result: SimulationResult):
    n = result.x.shape[1]
    labels = _symbols(result).get("x")
    if labels is None or len(labels) != n:
        labels = [(f"$x_{{{i + 1}}}$", f"$x_{{{i + 1}}}^*$", f"$x_{{{i + 1}}}$") for i in range(n)]
    return labels


def _title(result: SimulationResult, what: str) -> str:
    scheme = _SCHEME.get(_scheme(result), _scheme(result) or "estimator")
    return f"{scheme}: {what}"


def _new_figure(nrows: int, *, pyplot: bool, height: float = 3.2):
    size = (7.0, 0.6 + height * nrows)
    if pyplot:
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(nrows, 1, sharex=True, squeeze=False, figsize=size, layout="constrained")
    else:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        fig = Figure(figsize=size, layout="constrained")
        FigureCanvasAgg(fig)
        axes = fig.subplots(nrows, 1, sharex=True, squeeze=False)
    return fig, list(axes[:, 0])


def _finish(ax, ylabel: str, title: str | None, legend: bool = True):
    ax.set_xlabel("t [s]")
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    ax.grid(True, alpha=0.3)
    if legend:
        _legend(ax)


def _legend(ax):
    """Legend inside the axes when short, outside on the right when it would hide curves."""
    if len(ax.get_legend_handles_labels()[1]) > 4:
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small", borderaxespad=0.0)
    else:
        ax.legend(loc="best", fontsize="small", framealpha=0.85)


def plot_estimates(result: SimulationResult, ax, *, title: str | None = None):
    """Estimates ``theta_hat(t)`` (solid) and, when known, their true values (dashed, same colour).

    The legend gives the final value of each estimate.
    """
    labels = _estimate_labels(result)
    for i, (hat, true) in enumerate(labels):
        line, = ax.plot(result.t, result.theta_hat[:, i], label=f"{hat} → {result.theta_hat[-1, i]:.4g}")
        if result.theta_true is not None:
            ax.axhline(result.theta_true[i], ls="--", color=line.get_color(), zorder=1.5,
                       label=f"{true} = {result.theta_true[i]:.4g}")
    ylabel = _symbols(result).get(f"{_symbol_scheme(result)}_axis", "estimate")
    _finish(ax, ylabel, _title(result, "parameter estimates") if title is None else title)
    return ax


def plot_states(result: SimulationResult, ax, *, components: Sequence[int] | None = None,
                title: str | None = None):
    """Plant states (solid) against the set-point ``x_star`` (dashed, same colour).

    ``components`` selects states by index (default all).
    """
    labels = _state_labels(result)
    idx = range(result.x.shape[1]) if components is None else components
    for i in idx:
        sym, star, _ = labels[i]
        line, = ax.plot(result.t, result.x[:, i], label=f"{sym} → {result.x[-1, i]:.4g}")
        if result.x_star is not None:
            ax.plot(result.t, result.x_star[:, i], ls="--", color=line.get_color(), zorder=1.5,
                    label=f"{star} = {result.x_star[-1, i]:.4g}")
    ylabel = labels[idx[0]][2] if len(idx) == 1 else "state"
    _finish(ax, ylabel, _title(result, "closed-loop regulation") if title is None else title)
    return ax


def plot_control(result: SimulationResult, ax, *, title: str | None = None):
    """Control input ``u(t)``."""
    for j in range(result.u.shape[1]):
        ax.plot(result.t, result.u[:, j], label=f"$u_{j + 1}$" if result.u.shape[1] > 1 else "$u$")
    _finish(ax, _symbols(result).get("u", "$u$"), _title(result, "control") if title is None else title,
            legend=result.u.shape[1] > 1)
    return ax


def plot_delta(result: SimulationResult, ax, *, title: str | None = None):
    """``Delta(t)`` of a mixing estimator (G+D: ``det(I - Phi(t))``): it rises from 0 as the regressor is excited."""
    if result.delta is None:
        raise ValueError("result: expected a run of a mixing estimator (G+D, LS+D, DREM: it has Delta); "
                         "this run has no Delta")
    ax.plot(result.t, result.delta, color="C3", label=rf"$\Delta$ → {result.delta[-1]:.3g}")
    _finish(ax, r"$\Delta = \det(I - \Phi)$", _title(result, r"excitation $\Delta(t)$") if title is None else title)
    return ax


def _error(result: SimulationResult):
    """``|theta_hat - theta_true|`` along the run, floored for a log axis."""
    if result.theta_true is None:
        raise ValueError("result: expected a run with theta_true (the true value of what it estimates); got None")
    return np.maximum(np.linalg.norm(result.theta_hat - result.theta_true, axis=1), ERROR_FLOOR)


def plot_error(results: SimulationResult | Mapping[str, SimulationResult], ax, *, title: str | None = None):
    """Norm of the parameter error on a log scale, for one run or several (``{label: result}``).

    Each run's error is taken in its own coordinates (``|theta_hat - theta|`` for G+D,
    ``|Theta_hat - Theta|`` for the gradient); when the controller uses a recovered
    ``theta`` (gradient), its error ``|theta_used - theta|`` is drawn dotted as well.
    Errors below ``ERROR_FLOOR`` are drawn at it.
    """
    if not isinstance(results, Mapping):         # one SimulationResult
        results = {_SCHEME.get(_scheme(results), "estimate"): results}
    for i, (label, r) in enumerate(results.items()):
        err = _error(r)
        est = "\\Theta" if _scheme(r) == "gradient" else "\\theta"
        ax.semilogy(r.t, err, color=f"C{i}", label=rf"{label}: $|\hat{est} - {est}|$ → {err[-1]:.2g}")
        theta = r.settings.get("theta_true")
        if theta is not None and (r.theta_used.shape != r.theta_hat.shape or not np.allclose(r.theta_used, r.theta_hat)):
            used = np.maximum(np.linalg.norm(r.theta_used - np.asarray(theta, float), axis=1), ERROR_FLOOR)
            ax.semilogy(r.t, used, color=f"C{i}", ls=":",
                        label=rf"{label}: recovered $|\hat\theta - \theta|$ → {used[-1]:.2g}")
    _finish(ax, "parameter error (2-norm)", "parameter error, log scale" if title is None else title)
    return ax


_PANEL_FUNCS = {"estimates": plot_estimates, "states": plot_states, "control": plot_control,
                "delta": plot_delta, "error": plot_error}


def plot_result(result: SimulationResult, ax=None, which: Sequence[str] = ("estimates", "states"),
                log_error: bool = False):
    """Panels of one run against time, one per entry of ``which``.

    Parameters
    ----------
    result : SimulationResult
    ax : Axes or sequence of Axes, optional
        Where to draw, one per panel; default a new pyplot figure with shared time axis.
    which : sequence of {"estimates", "states", "control", "delta", "error"}
        ``"estimates"``: ``theta_hat`` with true values dashed; ``"states"``: ``x`` with
        ``x_star`` dashed; ``"delta"``: ``Delta(t)`` (G+D only); ``"error"``: log-scale
        parameter error.
    log_error : bool
        Append the ``"error"`` panel if ``which`` does not already have it.

    Returns
    -------
    matplotlib.figure.Figure

    Raises
    ------
    ValueError
        Unknown panel, wrong number of axes, or a panel the run cannot provide
        (``"delta"`` without Delta, ``"error"`` without ``theta_true``).
    """
    panels = [which] if isinstance(which, str) else list(which)
    if log_error and "error" not in panels:
        panels.append("error")
    bad = [p for p in panels if p not in _PANEL_FUNCS]
    if bad or not panels:
        raise ValueError(f"which: expected a non-empty sequence of {PANELS}, got {tuple(panels)!r}")
    if ax is None:
        fig, axes = _new_figure(len(panels), pyplot=True, height=2.6)
    else:
        axes = [ax] if not isinstance(ax, (list, tuple, np.ndarray)) else list(np.ravel(ax))
        if len(axes) != len(panels):
            raise ValueError(f"ax: expected {len(panels)} Axes (one per panel of which={tuple(panels)}), got {len(axes)}")
        fig = axes[0].figure
    for name, a in zip(panels, axes):
        _PANEL_FUNCS[name](result, a)
        if a is not axes[-1] and ax is None:
            a.set_xlabel("")
    return fig


def example_figures(example: str, results: Mapping[str, SimulationResult]) -> dict:
    """The figure set of one paper example from its G+D and gradient runs.

    Parameters
    ----------
    example : {"circuit", "ph"}
        ``"circuit"`` (§5.2) gives the paper's Figs. 2-5; ``"ph"`` (§5.1, no figure in
        the paper) the analogous set.
    results : mapping with keys ``"gd"`` and ``"gradient"``

    Returns
    -------
    dict of ``file stem -> matplotlib.figure.Figure`` (Agg canvases), in display order:
    G+D estimates, G+D states, gradient estimates, gradient states, ``gd_delta``, ``error_log``.
    """
    missing = [k for k in ("gd", "gradient") if k not in results]
    if missing:
        raise ValueError(f"results: expected the keys 'gd' and 'gradient', missing {missing}")
    gd, gr = results["gd"], results["gradient"]
    figs = {}

    def one(stem, func, result, **kw):
        fig, (ax,) = _new_figure(1, pyplot=False)
        func(result, ax, **kw)
        figs[stem] = fig
        return ax

    if example == "circuit":
        one("fig2_gd_estimates", plot_estimates, gd, title="Fig. 2: G+D estimator (PBEP), estimated parameters")
        one("fig3_gd_x2", plot_states, gd, components=[1], title="Fig. 3: G+D estimator, regulation of $x_2$")
        ax = one("fig4_gradient_estimates", plot_estimates, gr,
                 title=r"Fig. 4: gradient estimator (standard LRE), $\hat\Theta$")
        reported = (1.00, 0.17, 0.25)  # §5.2: "Theta_hat(t) -> col(1.00, 0.17, 0.25)"
        ax.plot([gr.t[-1]] * 3, reported, "kx", ms=8, mew=2, clip_on=False, zorder=5,
                label=r"paper: $\hat\Theta \to$ (1.00, 0.17, 0.25)")
        _legend(ax)
        one("fig5_gradient_x2", plot_states, gr, components=[1], title="Fig. 5: gradient estimator, regulation of $x_2$")
    elif example == "ph":
        one("gd_estimates", plot_estimates, gd, title=r"§5.1: G+D estimator (PBEP), $\hat\theta$")
        one("gd_states", plot_states, gd, title="§5.1: G+D estimator, regulation to $x = 0$")
        one("gradient_estimates", plot_estimates, gr, title=r"§5.1: gradient estimator (standard LRE), $\hat\Theta$")
        one("gradient_states", plot_states, gr, title="§5.1: gradient estimator, regulation to $x = 0$")
    else:
        raise ValueError(f"example: expected 'circuit' or 'ph', got {example!r}")
    one("gd_delta", plot_delta, gd, title=r"G+D estimator: $\Delta(t) = \det(I - \Phi(t))$")
    one("error_log", plot_error, {"G+D": gd, "gradient": gr},
        title="parameter error of both schemes (log scale)")
    return figs


def robustness_figures(study: Mapping) -> dict:
    """Figures of a :func:`powerbalance.robustness.robustness_study` (Agg canvases).

    * ``convergence_<grid>``: one map per estimator of the time to 1% over the grid of
      starts (grey cross: not converged within ``t_final``);
    * ``noise``: bias (solid) and spread (dashed) of the final estimate, 1-norm, against the
      SNR, one panel per filter.

    Returns
    -------
    dict of file stem -> matplotlib.figure.Figure
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.colors import LogNorm
    from matplotlib.figure import Figure

    figs = {}
    for grid, res in study["grids"].items():
        names = list(res["runs"])
        fig = Figure(figsize=(3.0 * len(names) + 1.0, 3.4), layout="constrained")
        FigureCanvasAgg(fig)
        axes = fig.subplots(1, len(names), squeeze=False)[0]
        at = np.array(res["starts"], dtype=float)
        t_final = res["t_final"]
        norm = LogNorm(vmin=0.05, vmax=t_final)
        sc = None
        for ax, name in zip(axes, names):
            t1 = np.array([r["t1"] for r in res["runs"][name]], dtype=float)
            ok = np.isfinite(t1)
            sc = ax.scatter(at[ok, 0], at[ok, 1], c=np.clip(t1[ok], 0.05, t_final), norm=norm, cmap="viridis",
                            s=36, marker="s")
            ax.scatter(at[~ok, 0], at[~ok, 1], color="0.55", marker="x", s=30)
            s = res["summary"][name]
            ax.set_title(f"{name}: {s['converged']}/{s['n']}", fontsize="medium")
            ax.set_xlabel(res["axes"][0][0])
            ax.set_ylabel(res["axes"][1][0])
        if sc is not None:
            fig.colorbar(sc, ax=list(axes), label="time to 1% [s] (x: not converged)")
        fig.suptitle(f"{study['example']}: convergence region, {res['what']}", fontsize="small")
        figs[f"convergence_{grid}"] = fig
    noise = study.get("noise")
    if noise:
        filters = noise["filters"]
        fig = Figure(figsize=(5.0 * len(filters), 3.8), layout="constrained")
        FigureCanvasAgg(fig)
        axes = fig.subplots(1, len(filters), squeeze=False, sharey=True)[0]
        names = sorted({r["estimator"] for r in noise["rows"]}, key=[r["estimator"] for r in noise["rows"]].index)
        for ax, fname in zip(axes, filters):
            for i, name in enumerate(names):
                rows = [r for r in noise["rows"] if r["filter"] == fname and r["estimator"] == name and r["bias"]]
                if not rows:
                    continue
                snr = [r["snr_db"] for r in rows]
                bias = [max(float(np.abs(r["bias"]).sum()), ERROR_FLOOR) for r in rows]
                ax.semilogy(snr, bias, "o-", color=f"C{i}", label=f"{name}: |bias|")
                sd = [(r["snr_db"], max(float(np.abs(r["sd"]).sum()), ERROR_FLOOR)) for r in rows if r["sd"]]
                if sd:
                    ax.semilogy(*zip(*sd), "s--", color=f"C{i}", alpha=0.7, label=f"{name}: sd")
            ax.set_title(f"filter {fname}")
            ax.set_xlabel("SNR [dB]")
            ax.grid(True, alpha=0.3)
        axes[0].set_ylabel(r"final error, 1-norm over components")
        _legend(axes[-1])
        fig.suptitle(f"{study['example']}: measurement noise, theta_hat({noise['t_final']:g} s) over "
                     f"{len(noise['seeds'])} seeds", fontsize="small")
        figs["noise"] = fig
    return figs


def plot_identification(ident, level: float = 0.95, *, pyplot: bool = False, max_points: int = 4000):
    """Figure of an :class:`~powerbalance.identification.Identification`: estimates, regression fit, residuals.

    Panels: (1) each parameter's interval at ``level`` relative to its
    estimate (percent), labelled by the parameter names; (2) the regression
    ``Y`` against ``Omega^T G_hat`` (eq. (lre)); (3) the residuals: the
    output-error residual per state when the method simulated the model,
    else the regression residual.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    if pyplot:
        import matplotlib.pyplot as plt

        fig = plt.figure(figsize=(7.0, 9.0), layout="constrained")
    else:
        fig = Figure(figsize=(7.0, 9.0), layout="constrained")
        FigureCanvasAgg(fig)
    ax_p, ax_y, ax_r = fig.subplots(3, 1)
    ci = ident.ci(level)
    th = ident.theta
    rel_lo = 100.0 * (ci["lower"] / th - 1.0)
    rel_hi = 100.0 * (ci["upper"] / th - 1.0)
    ypos = np.arange(len(th))
    ax_p.errorbar(np.zeros(len(th)), ypos, xerr=[-rel_lo.to_numpy(), rel_hi.to_numpy()], fmt="o", capsize=4)
    ax_p.set_yticks(ypos, [f"{k} = {v:.5g}" for k, v in th.items()])
    ax_p.axvline(0.0, color="0.6", lw=0.8)
    ax_p.set_xlabel(f"{int(round(100 * level))} % interval relative to the estimate [%]")
    ax_p.set_title(f"{ident.model}: {ident.method.get('name')} from {ident.n_samples} samples")
    ax_p.grid(True, alpha=0.3)
    fit = ident.fit
    step = max(1, len(fit) // max_points)
    f = fit.iloc[::step]
    ax_y.plot(f.index, f["Y"], lw=1.0, label="Y (measured)")
    ax_y.plot(f.index, f["Omega^T G_hat"], lw=1.0, ls="--", label=r"$\Omega^\top G(\hat\theta)$")
    _finish(ax_y, "Y", "power-balance regression (eq. (lre))")
    res = ident.residuals.iloc[::step]
    cols = [c for c in res.columns if c != "regression"] or ["regression"]
    for c in cols:
        ax_r.plot(res.index, res[c], lw=0.6, label=c if c == "regression" else f"{c} - {c} (simulated)")
    _finish(ax_r, "residual", "residuals")
    return fig
