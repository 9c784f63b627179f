"""Studies at scale: a sweep engine for any run function, on one machine or a Dask cluster (issue 12).

The package is ``powerbalance.sweeps``; its entry point is the function ``powerbalance.sweep``.

::

    import powerbalance as pb
    ds = pb.sweep({"example": "circuit", "estimator": "gd", "t_final": 20.0,
                   "axes": {"theta0": {"grid": [[0.0, 3.0, 11], [0.0, 3.0, 11]]}}},
                  out="out/region", executor="processes")
    ds.converged.mean()                      # xarray Dataset: dims theta0_0, theta0_1
    ds = pb.load_sweep("out/region")         # the same, read back
    pb.sweep_figures(ds, "out/region")       # figures/*.png, *.svg

    # a model file (TOML) with the controller and the true parameters it does not hold
    ds = pb.sweep({"model": "rig.toml", "estimator": "lsd", "t_final": 10.0,
                   "controller": "b*v + m*(cos(t) - 4*(v - sin(t)))", "params": {"theta": {"m": 2.0, "b": 0.5}},
                   "axes": {"theta0.m": [0.5, 1.0, 3.0]}})       # dimension theta0_m: the model's names

Modules, one concept each: :mod:`.spec` (the specification and its checks), :mod:`.axes`
(parsing an axis, the layout of the points), :mod:`.runs` (one point -> outcomes; the
examples and run functions), :mod:`.modelspec` (what a model file gives and the sweep
adds) and :mod:`.modelrun` (a model file's run), :mod:`.executors` (local, processes,
dask), :mod:`.storage` (the output directory, fragments, Parquet, the Dataset),
:mod:`.core` (:func:`sweep`), :mod:`.figures` (the report). Needs the ``sweep`` extra
(xarray, dask.distributed, tqdm, pyarrow).
"""

from .core import sweep
from .executors import EXECUTORS, SchedulerError
from .figures import sweep_figures
from .runs import OUTCOMES, STATUS_NOT_RUN, STATUS_RAISED, outcomes_of
from .spec import SpecError, SweepSpec
from .storage import SweepError, load_sweep

__all__ = ["sweep", "load_sweep", "sweep_figures", "SweepSpec", "SpecError", "SweepError", "SchedulerError",
           "OUTCOMES", "STATUS_RAISED", "STATUS_NOT_RUN", "EXECUTORS", "outcomes_of"]
