"""What a sweep runs and varies: :class:`SweepSpec`, its settings and checks.

A specification is a mapping (a Python dict or a TOML file) with

* the run: ``example = "circuit" | "ph"`` (the run is
  ``powerbalance.examples.<name>.simulate(estimator, **point)``), ``model = "file.toml"``
  (a model file, :func:`powerbalance.load_model`, with the ``controller`` or ``input``,
  ``sources``, ``x_star`` the file does not hold, and ``theta`` among the params or axes:
  :mod:`powerbalance.sweeps.modelspec`), or ``run = callable``
  (Python only: ``run(**point)`` returns a :class:`~powerbalance.SimulationResult`
  or a dict of scalar outcomes);
* ``[axes]``: what varies, one entry per argument of the run::

      theta0 = { grid = [[0.0, 3.0, 11], [0.0, 3.0, 11]] }   # one dimension per component: theta0_0, theta0_1
      gamma = { grid = [1.0, 100.0, 5], log = true }          # a scalar grid (geometric with log = true)
      x0 = { values = [[0.0, 0.0], [10.0, 5.0]] }             # explicit values (a bare list works too)
      estimator = ["gd", "lsd"]                               # estimator kind as an axis
      theta0 = { uniform = [[0.0, 3.0], [0.0, 3.0]], n = 50, seed = 1 }   # random draws (also normal, loguniform)
      snr_db = [60.0, 40.0]                                   # examples: measurement noise level ...
      noise_seed = [1, 2, 3]                                  # ... and seed

* ``zip``: groups of axes that vary together instead of being crossed,
  ``zip = [["x0", "theta0"]]`` (dimension ``x0_theta0``) or ``zip = { trial = ["x0", "theta0"] }``;
  the members must have the same length and be one-dimensional (values, random draws, scalar grids);
* ``[params]``: fixed arguments of the run (gains, ``x0``, ...);
* settings: ``estimator`` (``"gd"``), ``t_final``, ``engine`` (``"auto"``, ``"fast"``, ``"scipy"``),
  ``tol`` (0.01), ``seed`` (0), ``n_points`` (401), ``rtol`` / ``atol`` (scipy: 1e-7 / 1e-10),
  ``snr_db`` / ``noise_seed`` / ``noise_rate`` (fixed noise), ``noise_rms`` (the scale of the noise,
  ``sigma_i = noise_rms_i / 10^(SNR/20)``; default the RMS of each state along a noise-free run), ``name``.

The axis parsing and the layout of the points are :mod:`powerbalance.sweeps.axes`.
Axes are crossed in the order they are given; the points are numbered in C order over
the dimensions. Every value is computed here, in the process that builds the
specification, so a point is the same whichever executor runs it. Random draws
without their own ``seed`` use one derived from the specification's ``seed`` and
the axis name.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from .axes import Layout, SpecError, _number, _plain, layout, parse_axis

__all__ = ["SweepSpec", "SpecError", "Layout", "as_spec", "point_seed", "EXAMPLE_SETTINGS", "NOISE_AXES",
           "MODEL_SETTINGS"]

#: Top-level keys of a specification besides ``axes``, ``zip``, ``params`` and the run.
EXAMPLE_SETTINGS = ("estimator", "t_final", "engine", "n_points", "rtol", "atol", "snr_db", "noise_seed", "noise_rate")
#: Axis names the example runs understand on top of :meth:`Example.simulate`'s arguments and the gains.
NOISE_AXES = ("snr_db", "noise_seed", "noise_rate")
#: Keys of a model file's sweep only (:mod:`powerbalance.sweeps.modelspec`).
MODEL_SETTINGS = ("controller", "input", "sources", "x_star")
_KEYS = ("example", "model", "run", "axes", "zip", "params", "tol", "seed", "name", "noise_rms", *EXAMPLE_SETTINGS,
         *MODEL_SETTINGS)
ENGINES = ("auto", "fast", "scipy")


def point_seed(seed: int, index: int) -> int:
    """The seed of point ``index`` (noise realisation, ``seed`` of a run function): from the spec's seed and index."""
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1)[0])


def _fixed(v):
    """A fixed argument as the run gets it: a list becomes a float array (a ragged one, ``(num, den)``, a tuple)."""
    if not isinstance(v, (list, tuple)):
        return v
    try:
        return np.asarray(v, dtype=float)
    except ValueError:
        return tuple(_fixed(x) for x in v)


def _normalise(v):
    """A JSON-able, canonical copy of a spec value (for the spec key and spec.json)."""
    if isinstance(v, dict):
        return {str(k): _normalise(x) for k, x in v.items()}
    if isinstance(v, (list, tuple, np.ndarray)):
        return [_normalise(x) for x in v]
    if callable(v):
        return f"{getattr(v, '__module__', '?')}:{getattr(v, '__qualname__', repr(v))}"
    if isinstance(v, (float, np.floating)):
        f = float(v)
        return f if math.isfinite(f) else repr(f)
    return _plain(v)


def check_arguments(spec, known, context: str, expected: str) -> None:
    """SpecError naming the first axis or fixed argument of ``spec`` not in ``known`` (for ``context``, which
    expects ``expected``), or a fixed argument that is one of the spec's own settings."""
    for where, names in (("axes", spec.axes), ("params", spec.params)):
        bad = [n for n in names if n not in known]
        if bad:
            raise SpecError(f"{where}: unknown axis {bad[0]!r} for {context} (expected {expected})")
    clash = [n for n in EXAMPLE_SETTINGS if n in spec.params]
    if clash:
        raise SpecError(f"params: {clash[0]!r} is a setting of the spec; give it at the top level or as an axis")


def _axis_values(ax) -> list:
    """The values of a one-dimensional parsed axis."""
    return [float(v) for v in ax.values[0]] if ax.kind == "grid" else list(ax.values)


@dataclass
class SweepSpec:
    """A study: the run, the axes it varies and its settings (see the module docstring for every key)."""

    axes: dict
    example: str | None = None
    run: Callable | None = None
    model: str | Path | None = None
    zip: object = ()
    params: dict = field(default_factory=dict)
    estimator: str = "gd"
    t_final: float | None = None
    engine: str = "auto"
    tol: float = 0.01
    seed: int = 0
    n_points: int = 401
    rtol: float = 1e-7
    atol: float = 1e-10
    snr_db: float | None = None
    noise_seed: int | None = None
    noise_rate: float = 50.0
    noise_rms: list | None = None
    name: str = ""
    controller: object = None
    input: object = None
    sources: object = None
    x_star: object = None

    def __post_init__(self):
        given = [k for k in ("example", "model", "run") if getattr(self, k) is not None]
        if len(given) != 1:
            raise SpecError(f"example / model / run: give exactly one: example = \"circuit\" | \"ph\", model = "
                            f"\"file.toml\" (a model file), or run = a callable; got "
                            f"{' and '.join(given) if given else 'none'}")
        if self.model is None:
            extra = [k for k in MODEL_SETTINGS if getattr(self, k) is not None]
            if extra:
                raise SpecError(f"{extra[0]}: a setting of a model file's sweep (model = \"file.toml\"); the "
                                f"{'example' if self.example is not None else 'run function'} brings its own")
        if self.run is not None and not callable(self.run):
            raise SpecError(f"run: expected a callable run(**point), got {self.run!r}")
        if self.example is not None:
            from ..examples import EXAMPLES

            if self.example not in EXAMPLES:
                raise SpecError(f"example: expected one of {sorted(EXAMPLES)}, got {self.example!r}")
        if not isinstance(self.axes, dict):
            raise SpecError(f"axes: expected a table of axes, got {self.axes!r}")
        if not isinstance(self.params, dict):
            raise SpecError(f"params: expected a table of fixed arguments, got {self.params!r}")
        self.tol = _number("tol", self.tol, positive=True)
        self.seed = _number("seed", self.seed, integer=True)
        if self.seed < 0:
            raise SpecError(f"seed: expected an integer >= 0, got {self.seed}")
        self.n_points = _number("n_points", self.n_points, integer=True, positive=True)
        if self.n_points < 2:
            raise SpecError(f"n_points: expected an integer >= 2, got {self.n_points}")
        self.rtol = _number("rtol", self.rtol, positive=True)
        self.atol = _number("atol", self.atol, positive=True)
        self.noise_rate = _number("noise_rate", self.noise_rate, positive=True)
        if self.t_final is not None:
            self.t_final = _number("t_final", self.t_final, positive=True)
        if self.snr_db is not None and not (isinstance(self.snr_db, float) and self.snr_db == math.inf):
            self.snr_db = _number("snr_db", self.snr_db)      # inf: noise-free
        if self.noise_seed is not None:
            self.noise_seed = _number("noise_seed", self.noise_seed, integer=True)
        if self.noise_rms is not None:
            if not isinstance(self.noise_rms, (list, tuple, np.ndarray)) or not len(self.noise_rms):
                raise SpecError(f"noise_rms: expected a list of numbers (one per state), got {self.noise_rms!r}")
            self.noise_rms = [_number(f"noise_rms[{i}]", v, positive=True) for i, v in enumerate(self.noise_rms)]
        if self.engine not in ENGINES:
            raise SpecError(f"engine: expected one of {ENGINES}, got {self.engine!r}")
        if not isinstance(self.name, str):
            raise SpecError(f"name: expected a string, got {self.name!r}")
        if self.example is not None:
            from ..examples._common import ESTIMATORS

            if self.estimator not in ESTIMATORS:
                raise SpecError(f"estimator: expected one of {ESTIMATORS}, got {self.estimator!r}")
        zips = self.zip
        if isinstance(zips, (list, tuple)):
            if zips and all(isinstance(z, str) for z in zips):
                zips = [zips]
            groups = {}
            for z in zips:
                if not isinstance(z, (list, tuple)) or len(z) < 2 or not all(isinstance(n, str) for n in z):
                    raise SpecError(f"zip: expected groups of at least two axis names, got {z!r}")
                groups["_".join(z)] = list(z)
            zips = groups
        elif isinstance(zips, dict):
            for g, z in zips.items():
                if not isinstance(z, (list, tuple)) or len(z) < 2 or not all(isinstance(n, str) for n in z):
                    raise SpecError(f"zip.{g}: expected at least two axis names, got {z!r}")
            zips = {str(g): list(z) for g, z in zips.items()}
        else:
            raise SpecError(f"zip: expected a list of groups of axis names or a table name = [axes], got {zips!r}")
        for g, z in zips.items():
            for n in z:
                if n not in self.axes:
                    raise SpecError(f"zip {g!r}: {n!r} is not an axis (axes: {sorted(self.axes)})")
        self._zips = zips
        self.model_setup = None
        if self.model is not None:
            from .modelspec import ModelSetup

            self.model_setup = ModelSetup.from_spec(self)      # checks the names; components by name
            self.model = self.model_setup.path
        else:
            self._check_names()
        both = sorted(set(self.axes) & set(self.params))
        if both:
            raise SpecError(f"params: {both} are also axes; give each argument either as an axis or fixed")
        parsed = {str(n): parse_axis(str(n), raw, self.seed) for n, raw in self.axes.items()}
        if not parsed:
            raise SpecError("axes: empty; a sweep needs at least one axis, e.g. [axes] theta0 = { grid = ... }")
        if self.run is None:
            self._check_noise(parsed)
            if self.example is not None and "estimator" in parsed:
                from ..examples._common import ESTIMATORS

                bad = [v for v in _axis_values(parsed["estimator"]) if v not in ESTIMATORS]
                if bad:
                    raise SpecError(f"axes.estimator: expected values among {ESTIMATORS}, got {bad[0]!r}")
        labels = {}
        if self.model_setup is not None:
            self.model_setup.check_parsed(parsed)
            labels = self.model_setup.labels
        self._layout = layout(parsed, zips, labels)

    def _check_noise(self, parsed):
        """Seeds and rates of measurement noise need a noise level; a seed is an integer >= 0."""
        level = "snr_db" in parsed or (self.snr_db is not None and math.isfinite(self.snr_db))
        given = [n for n in ("noise_seed", "noise_rate") if n in parsed] + (
            ["noise_seed"] if self.noise_seed is not None and "noise_seed" not in parsed else [])
        if given and not level:
            raise SpecError(f"{given[0]}: {'seeds' if given[0] == 'noise_seed' else 'a rate'} of measurement noise, "
                            "but the spec has no noise level: give snr_db = <dB> (or an axis of levels; inf is "
                            "noise-free), else every run is the same noise-free run")
        if self.noise_seed is not None and self.noise_seed < 0:
            raise SpecError(f"noise_seed: expected an integer >= 0, got {self.noise_seed}")
        if "noise_seed" in parsed:
            ax = parsed["noise_seed"]
            if ax.kind == "random" or ax.vector:
                raise SpecError("axes.noise_seed: expected a list of integer seeds (values = [...] or a grid of "
                                f"integers), got a {ax.kind} axis")
            for v in _axis_values(ax):
                if isinstance(v, (bool, str)) or not float(v).is_integer() or v < 0:
                    raise SpecError(f"axes.noise_seed: expected integers >= 0, got {v!r}")

    def _check_names(self):
        if self.example is not None:
            from .runs import example_arguments

            known = example_arguments(self.example)
            check_arguments(self, known, f"example {self.example!r}",
                            f"arguments of its simulate, estimator gains or noise: {', '.join(sorted(known))}")
        else:
            from .runs import callable_arguments

            accepted, required, var_kw = callable_arguments(self.run)
            given = set(self.axes) | set(self.params)
            if not var_kw:
                bad = [n for n in list(self.axes) + list(self.params) if n not in accepted]
                if bad:
                    raise SpecError(f"axes: unknown axis {bad[0]!r}: the run function "
                                    f"{_normalise(self.run)} takes {sorted(accepted)}")
            missing = [n for n in required if n not in given and n != "seed"]
            if missing:
                raise SpecError(f"params: the run function's argument {missing[0]!r} has no value; "
                                f"give it as an axis or in params")

    @property
    def layout(self) -> Layout:
        return self._layout

    @property
    def n_runs(self) -> int:
        return self._layout.n_runs

    def point(self, index: int) -> dict:
        """The run's arguments at point ``index``: fixed ``params`` and the axis values."""
        p = {k: _fixed(v) for k, v in self.params.items()}
        p.update(self._layout.point(index))
        return p

    def to_dict(self) -> dict:
        """The specification as JSON-able data (the run function by ``module:qualname``)."""
        d = {"example": self.example, "run": self.run, "axes": self.axes, "zip": self._zips, "params": self.params,
             "tol": self.tol, "seed": self.seed, "name": self.name}
        if self.example is not None or self.model is not None:
            d.update(estimator=self.estimator, t_final=self.t_final, engine=self.engine, n_points=self.n_points,
                     rtol=self.rtol, atol=self.atol, snr_db=self.snr_db, noise_seed=self.noise_seed,
                     noise_rate=self.noise_rate, noise_rms=self.noise_rms)
        if self.model_setup is not None:
            d["model"] = self.model_setup.to_dict()
        return _normalise({k: v for k, v in d.items() if v is not None})

    @property
    def key(self) -> str:
        """A digest of :meth:`to_dict` (without ``name``, and of a model file its content, not its path)."""
        d = dict(self.to_dict())
        d.pop("name", None)
        if isinstance(d.get("model"), dict):
            d["model"] = {k: v for k, v in d["model"].items() if k != "path"}
        text = json.dumps(d, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:24]

    @classmethod
    def from_dict(cls, d: dict, *, where: str = "spec") -> "SweepSpec":
        if not isinstance(d, dict):
            raise SpecError(f"{where}: expected a table of settings, got {type(d).__name__}")
        bad = sorted(set(d) - set(_KEYS))
        if bad:
            raise SpecError(f"unknown key {bad[0]!r} (expected {', '.join(_KEYS)})")
        if "axes" not in d:
            raise SpecError("axes: missing; a sweep needs at least one axis, e.g. [axes] theta0 = { grid = ... }")
        return cls(**d)

    @classmethod
    def from_toml(cls, path) -> "SweepSpec":
        """Read a TOML file (``tomllib``: data only, nothing is evaluated)."""
        import tomllib

        path = Path(path)
        try:
            text = path.read_bytes()
        except FileNotFoundError:
            raise SpecError(f"{str(path)!r}: no such file") from None
        except OSError as exc:
            raise SpecError(f"{str(path)!r}: cannot read ({exc.strerror or exc})") from None
        try:
            data = tomllib.loads(text.decode())
        except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
            raise SpecError(f"{str(path)!r}: not valid TOML ({exc})") from None
        if "run" in data:
            raise SpecError(f"{str(path)!r}: run: a run function is given from Python only "
                            f"(powerbalance.sweep({{'run': f, ...}})); use example = \"circuit\" | \"ph\" or "
                            f"model = \"file.toml\"")
        model = data.get("model")
        if isinstance(model, str) and not Path(model).expanduser().is_absolute():
            data["model"] = str(path.parent / model)          # relative to the configuration file
        return cls.from_dict(data, where=str(path))


def as_spec(spec) -> SweepSpec:
    """A :class:`SweepSpec` from a spec, a dict or the path of a TOML file."""
    if isinstance(spec, SweepSpec):
        return spec
    if isinstance(spec, dict):
        return SweepSpec.from_dict(spec)
    if isinstance(spec, (str, Path)):
        return SweepSpec.from_toml(spec)
    raise SpecError(f"spec: expected a SweepSpec, a dict or a TOML file, got {type(spec).__name__}")
