"""Expert data for continuous models: roll a scripted expert out in the model's gymnasium env.

:func:`collect_continuous` makes ``[model] env`` with ``gymnasium.make``
(its ``TimeLimit`` included, or ``max_steps``), runs an expert from start
states and returns a :class:`~factored_reco.data.dataset.Dataset` and a
:class:`CollectSummary`. The expert is any callable ``state -> action`` or
any policy object (``act_batch``/``act``); on the command line it is named
``--expert package.module:function`` (:func:`load_expert`). That imports
code the *user* names on the command line, an explicit choice; a model file
never names code to run.

Start states
------------
- ``"reset"``: the environment's own reset distribution;
- ``"uniform"``: every variable uniform within its declared bounds;
- a box ``{"position": (-0.6, -0.4)}``: the named variables uniform in their
  intervals, the others as the environment's reset left them.

``reset_options`` (``--reset-option KEY=VALUE``) are passed to every
``env.reset(options=...)``: the environment's own ways to vary its starts,
such as gymnasium's classic-control ``low``/``high`` or the bundled
continuous taxi's ``start=anywhere``.

A start other than the reset is set into the environment in one of two ways,
checked on the first episode: ``env.unwrapped.state`` when it exists and
equals the reset observation (gymnasium's classic-control environments:
MountainCar, CartPole), else ``reset(options={"state": s})`` when the
environment answers with that observation (the bundled navigation env).

Observations
------------
An observation is mapped onto the model's variables in order (its length
must be the number of variables). gymnasium's classic-control observations
are float32, so a bound such as ``-1.2`` comes back as
``-1.2000000476837158``: a value within ``1e-6`` of the variable's range (or
two float32 steps) beyond a bound is the bound, the rule data sets follow too
(:func:`~factored_reco.data._arrays.bound_tolerance`); it is set to the bound
and counted in the summary. A value farther out is an error naming the
episode, step and variable.

Examples
--------
>>> from factored_reco import FactoredModel
>>> mc = FactoredModel.from_dict({
...     "model": {"name": "mountain_car", "env": "MountainCar-v0"},
...     "variables": {"position": {"low": -1.2, "high": 0.6}, "velocity": {"low": -0.07, "high": 0.07}},
...     "actions": {"names": ["left", "none", "right"]},
...     "dbn": {"default": {"position": ["position", "velocity"], "velocity": ["position", "velocity"]}},
... })
>>> data, summary = collect_continuous(mc, lambda s: 2 if s[1] >= 0 else 0, 3, seed=0)
>>> summary.episodes, summary.terminated, bool(data.terminated[-1])
(3, 3, True)
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field

import numpy as np

from factored_reco.data._arrays import bound_tolerance, snap_to_bounds
from factored_reco.data.dataset import Dataset
from factored_reco.exceptions import ConfigError, DatasetError, ModelFileError
from factored_reco.model.factored_model import FactoredModel, load_model

__all__ = [
    "collect_continuous",
    "CollectSummary",
    "load_expert",
    "as_policy",
    "parse_start_box",
    "parse_reset_options",
    "make_env",
    "reset_env",
    "StartSetter",
]


@dataclass
class CollectSummary:
    """What :func:`collect_continuous` did.

    Attributes
    ----------
    episodes, transitions : int
    terminated, truncated : int
        Episodes that ended by termination, and by the time limit.
    clipped : dict of str to int
        Observation values within the float32 tolerance outside a bound,
        clipped to it, per variable.
    mean_return : float
    max_steps : int or None
        The episode limit used.
    """

    episodes: int
    transitions: int
    terminated: int
    truncated: int
    clipped: dict = field(default_factory=dict)
    mean_return: float = float("nan")
    max_steps: int | None = None

    def describe(self) -> str:
        """One line for the command line."""
        clip = sum(self.clipped.values())
        what = (
            f"; {clip} observation values within the float32 tolerance of a bound clipped to it ("
            + ", ".join(f"{k} {v}" for k, v in self.clipped.items() if v)
            + ")"
            if clip
            else ""
        )
        return (
            f"collected {self.episodes} trajectories, {self.transitions} transitions "
            f"({self.terminated} terminated, {self.truncated} cut by the time limit {self.max_steps}); "
            f"mean return {self.mean_return:.4g}{what}"
        )


def load_expert(spec: str):
    """The expert named ``package.module:attribute`` (imported: the user's explicit choice).

    A class is instantiated without arguments; the result must be callable or
    have ``act_batch`` or ``act``.

    Examples
    --------
    >>> load_expert("factored_reco.experts:mountain_car_expert")([-0.5, 0.01])
    2
    >>> load_expert("nomodule")
    Traceback (most recent call last):
    ...
    factored_reco.exceptions.ConfigError: --expert 'nomodule': expected package.module:function, e.g. factored_reco.experts:mountain_car_expert
    """
    if not isinstance(spec, str) or spec.count(":") != 1 or not all(spec.split(":")):
        raise ConfigError(
            f"--expert {spec!r}: expected package.module:function, e.g. "
            "factored_reco.experts:mountain_car_expert"
        )
    mod_name, attr = spec.split(":")
    try:
        module = importlib.import_module(mod_name)
    except ImportError as exc:
        raise ConfigError(f"--expert {spec!r}: cannot import {mod_name!r} ({exc})") from None
    obj = module
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ConfigError(f"--expert {spec!r}: module {mod_name!r} has no {attr!r}")
        obj = getattr(obj, part)
    if isinstance(obj, type):
        obj = obj()
    as_policy(obj, spec)
    return obj


def as_policy(expert, name: str = "expert"):
    """A function ``states (n, k) -> actions (n,)`` for a policy object or a callable."""
    if hasattr(expert, "act_batch"):
        return lambda s: np.asarray(expert.act_batch(s))
    if hasattr(expert, "act"):
        return lambda s: np.array([expert.act(x) for x in s])
    if callable(expert):
        return lambda s: np.array([expert(x) for x in s])
    raise ConfigError(
        f"{name}: the expert must be a callable state -> action or have act_batch/act; "
        f"got {type(expert).__name__}"
    )


def parse_start_box(model: FactoredModel, specs) -> dict:
    """``["position=-0.6:-0.4", ...]`` as ``{variable: (low, high)}``, checked against the bounds.

    Examples
    --------
    >>> m = load_model("navigation")
    >>> parse_start_box(m, ["x=10:20", "goal_x=15:15"])
    {'x': (10.0, 20.0), 'goal_x': (15.0, 15.0)}
    >>> parse_start_box(m, ["x=10"])
    Traceback (most recent call last):
    ...
    factored_reco.exceptions.ConfigError: --start-box 'x=10': expected VARIABLE=LOW:HIGH, e.g. x=0.0:60.0
    """
    box = {}
    for spec in specs or ():
        name, _, rng = str(spec).partition("=")
        lo, sep, hi = rng.partition(":")
        try:
            if not sep:
                raise ValueError
            lo_f, hi_f = float(lo), float(hi)
        except ValueError:
            v = model.variables[0]
            raise ConfigError(
                f"--start-box {spec!r}: expected VARIABLE=LOW:HIGH, e.g. {v.name}={v.low}:{v.high}"
            ) from None
        name = name.strip()
        if name not in model.variable_names:
            raise ConfigError(
                f"--start-box {spec!r}: unknown variable {name!r} (variables: {', '.join(model.variable_names)})"
            )
        var = model.variables[model.variable_index(name)]
        if not (np.isfinite(lo_f) and np.isfinite(hi_f) and lo_f <= hi_f):
            raise ConfigError(f"--start-box {spec!r}: need finite LOW <= HIGH")
        if lo_f < var.low or hi_f > var.high:
            raise ConfigError(
                f"--start-box {spec!r}: the box must lie within the bounds of {name} [{var.low}, {var.high}]"
            )
        if name in box:
            raise ConfigError(f"--start-box names {name!r} twice")
        box[name] = (lo_f, hi_f)
    return box


def parse_reset_options(specs) -> dict:
    """``["start=anywhere", "low=-1.0"]`` (or ``"start=anywhere,low=-1.0"``) as ``env.reset`` options.

    Values that read as an integer or a float become one, ``true``/``false``
    become booleans, anything else stays a string. gymnasium's
    classic-control environments take ``low``/``high`` options for their
    reset range; the bundled navigation and continuous-taxi environments a
    ``start`` option.

    Examples
    --------
    >>> parse_reset_options(["start=anywhere", "low=-1.0", "goal=2"])
    {'start': 'anywhere', 'low': -1.0, 'goal': 2}
    >>> parse_reset_options("low=-0.9,high=-0.1")
    {'low': -0.9, 'high': -0.1}
    >>> parse_reset_options(["start"])
    Traceback (most recent call last):
    ...
    factored_reco.exceptions.ConfigError: --reset-option 'start': expected KEY=VALUE, e.g. start=anywhere or low=-1.0
    """
    if isinstance(specs, dict):
        return dict(specs)
    if isinstance(specs, str):
        specs = [x for x in specs.split(",") if x.strip()]
    out = {}
    for spec in specs or ():
        key, sep, text = str(spec).partition("=")
        key, text = key.strip(), text.strip()
        if not sep or not key.isidentifier() or not text:
            raise ConfigError(
                f"--reset-option {spec!r}: expected KEY=VALUE, e.g. start=anywhere or low=-1.0"
            )
        if key in out:
            raise ConfigError(f"--reset-option names {key!r} twice")
        value: object = text
        for conv in (int, float):
            try:
                value = conv(text)
                break
            except ValueError:
                pass
        if isinstance(value, str) and text.lower() in ("true", "false"):
            value = text.lower() == "true"
        out[key] = value
    return out


def make_env(model: FactoredModel, max_steps: int | None = None, *, allow_env_module=None):
    """``gymnasium.make([model] env, **env_kwargs)`` with its ``TimeLimit`` (``max_steps`` overrides it).

    The id is resolved by :func:`factored_reco.envs.make_env`: a module the
    model file names is imported only when ``allow_env_module`` allows it.
    """
    from factored_reco.envs import make_env as make

    extra = {} if max_steps is None else {"max_episode_steps": int(max_steps)}
    env = make(model, allow_env_module=allow_env_module, **extra)
    space = env.observation_space
    shape = getattr(space, "shape", None)
    if shape is None or int(np.prod(shape)) != model.n_variables:
        raise ModelFileError(
            f"{model.source}: env {model.env!r} has observation space {space}; the model declares "
            f"{model.n_variables} variables ({', '.join(model.variable_names)})"
        )
    n = getattr(env.action_space, "n", None)
    if n is None or int(n) != model.n_actions:
        raise ModelFileError(
            f"{model.source}: env {model.env!r} has action space {env.action_space}; the model declares "
            f"{model.n_actions} actions ({', '.join(model.actions)})"
        )
    return env


def reset_env(env, seed: int, options: dict | None, model: FactoredModel):
    """``env.reset(seed=seed, options=options)``; an environment that refuses the options is a ConfigError."""
    if not options:
        return env.reset(seed=seed)
    try:
        return env.reset(seed=seed, options=dict(options))
    except Exception as exc:  # the environment's own error for options it does not take
        raise ConfigError(
            f"{model.source}: env {model.env!r} refuses the reset options {options}: "
            f"{type(exc).__name__}: {exc}"
        ) from None


class StartSetter:
    """Puts a chosen start state into an environment just reset (see the module notes)."""

    def __init__(self, model: FactoredModel):
        self.model = model
        self.how = None

    def __call__(self, env, obs, state, seed):
        s = np.asarray(state, dtype=np.float64)
        if self.how in (None, "state"):
            u = env.unwrapped
            cur = getattr(u, "state", None)
            if (
                cur is not None
                and np.shape(cur) == s.shape
                and np.allclose(
                    np.asarray(cur, dtype=np.float64),
                    np.asarray(obs, dtype=np.float64).ravel(),
                    rtol=1e-5,
                    atol=1e-6,
                )
            ):
                u.state = (
                    np.asarray(s, dtype=np.asarray(cur).dtype)
                    if isinstance(cur, np.ndarray)
                    else tuple(s)
                )
                self.how = "state"
                # what the environment would observe there (float32 for classic control)
                return np.asarray(s, dtype=np.asarray(obs).dtype).astype(np.float64)
            if self.how == "state":
                raise ConfigError(
                    f"{self.model.env}: env.unwrapped.state stopped matching the observation"
                )
        try:
            obs2, _ = env.reset(seed=seed, options={"state": s})
        except Exception:  # the env does not take a state option
            obs2 = None
        if obs2 is not None and np.allclose(
            np.asarray(obs2, dtype=np.float64).ravel(), s, rtol=1e-5, atol=1e-6
        ):
            self.how = "options"
            return np.asarray(obs2, dtype=np.float64).ravel()
        raise ConfigError(
            f"{self.model.source}: env {self.model.env!r} cannot start from a chosen state: it has no "
            "env.unwrapped.state equal to its observation and ignores reset(options={'state': s}); "
            "use --start reset"
        )


def _map_obs(model, obs, tol, clipped, where: str) -> np.ndarray:
    x = np.asarray(obs, dtype=np.float64).ravel()
    if x.shape != (model.n_variables,):
        raise DatasetError(
            f"{where}: observation has shape {np.shape(obs)}; the model has {model.n_variables} variables"
        )
    if not np.all(np.isfinite(x)):
        raise DatasetError(f"{where}: observation {x.tolist()} is not finite")
    lows, highs = model.lows, model.highs
    bad = (x < lows - tol) | (x > highs + tol)
    if bad.any():
        c = int(np.flatnonzero(bad)[0])
        v = model.variables[c]
        raise DatasetError(
            f"{where}: observation {v.name} = {float(x[c])!r} is outside [{v.low}, {v.high}] by more than the "
            f"float32 tolerance ({tol[c]:.3g}); widen the bounds in {model.source}"
        )
    x, snapped = snap_to_bounds(model, x)
    clipped += snapped
    return x


def collect_continuous(
    model: FactoredModel | str,
    expert,
    n_trajectories: int,
    seed: int | None = 0,
    *,
    start="reset",
    max_steps: int | None = None,
    reset_options: dict | None = None,
    allow_env_module=None,
) -> tuple[Dataset, CollectSummary]:
    """Roll ``expert`` out for ``n_trajectories`` episodes of ``[model] env``.

    Parameters
    ----------
    model : FactoredModel or str
        A model with continuous variables and ``[model] env``.
    expert : callable or policy
        ``expert(state) -> action`` (index or action name), or an object with
        ``act_batch(states)`` or ``act(state)``.
    n_trajectories : int
    seed : int or None
        Seeds the episodes' resets and the start states.
    start : "reset", "uniform" or dict
        See the module notes; a dict is a box ``{variable: (low, high)}``.
    max_steps : int, optional
        Episode limit (default: the environment's registered ``TimeLimit``).
    reset_options : dict, optional
        Passed to every ``env.reset(options=...)`` (see :func:`parse_reset_options`).
    allow_env_module : str or sequence of str, optional
        Modules you allow to be imported to register the environment
        (``--allow-env-module``).

    Returns
    -------
    (Dataset, CollectSummary)
    """
    model = load_model(model)
    if model.is_discrete:
        raise ModelFileError(
            f"{model.source}: collect_continuous is for models with continuous variables; "
            "use factored_reco.collect for tabular ones"
        )
    if isinstance(n_trajectories, bool) or int(n_trajectories) < 0:
        raise ConfigError(f"n_trajectories must be an integer >= 0; got {n_trajectories!r}")
    if isinstance(start, str) and start not in ("reset", "uniform"):
        raise ConfigError(f"start must be 'reset', 'uniform' or a box of variables; got {start!r}")
    box = start if isinstance(start, dict) else None
    if box is not None:
        box = parse_start_box(model, [f"{k}={lo}:{hi}" for k, (lo, hi) in box.items()])
    act = as_policy(expert)
    options = parse_reset_options(reset_options) if reset_options else None
    env = make_env(model, max_steps, allow_env_module=allow_env_module)
    limit = getattr(env.spec, "max_episode_steps", None) if env.spec is not None else None
    rng = np.random.default_rng(seed)
    tol = bound_tolerance(model)
    clipped = np.zeros(model.n_variables, dtype=np.int64)
    setter = StartSetter(model)
    log = {k: [] for k in ("s", "a", "s2", "r", "t", "e")}
    n_term = n_trunc = 0
    returns = []
    for ep in range(int(n_trajectories)):
        ep_seed = int(rng.integers(2**31 - 1))
        obs, _ = reset_env(env, ep_seed, options, model)
        where = f"{model.env} episode {ep}"
        if start == "uniform" or box is not None:
            s0 = np.asarray(obs, dtype=np.float64).ravel().copy()
            if start == "uniform":
                s0 = model.lows + rng.random(model.n_variables) * (model.highs - model.lows)
            else:
                for name, (lo, hi) in box.items():
                    s0[model.variable_index(name)] = lo + rng.random() * (hi - lo)
            obs = setter(env, obs, s0, ep_seed)
        s = _map_obs(model, obs, tol, clipped, f"{where}, reset")
        total, t = 0.0, 0
        while True:
            a = act(s[None, :])
            a = a[0] if np.ndim(a) else a
            if isinstance(a, str):
                a = model.action_index(a)
            a = int(a)
            if not 0 <= a < model.n_actions:
                raise ConfigError(
                    f"{where}, step {t}: the expert returned action {a}; expected 0..{model.n_actions - 1} "
                    f"({', '.join(model.actions)})"
                )
            obs, r, term, trunc, _ = env.step(a)
            s2 = _map_obs(model, obs, tol, clipped, f"{where}, step {t}")
            for k, v in zip(log, (s, a, s2, float(r), bool(term), ep)):
                log[k].append(v)
            total += float(r)
            s, t = s2, t + 1
            if term or trunc:
                n_term += bool(term)
                n_trunc += bool(trunc and not term)
                break
        returns.append(total)
    env.close()
    k = model.n_variables
    data = Dataset(
        model,
        np.array(log["s"]).reshape(-1, k),
        np.array(log["a"], dtype=np.int64),
        np.array(log["s2"]).reshape(-1, k),
        np.array(log["r"], dtype=np.float64),
        np.array(log["t"], dtype=bool),
        np.array(log["e"], dtype=np.int64),
        source=f"<collect {model.name} n={n_trajectories}>",
    )
    summary = CollectSummary(
        episodes=int(n_trajectories),
        transitions=len(data),
        terminated=n_term,
        truncated=n_trunc,
        clipped={v: int(c) for v, c in zip(model.variable_names, clipped)},
        mean_return=float(np.mean(returns)) if returns else float("nan"),
        max_steps=limit,
    )
    return data, summary
