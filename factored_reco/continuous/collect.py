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

from dataclasses import dataclass, field

import numpy as np

from factored_reco._validation import as_rng
from factored_reco.data._arguments import TransitionBudget, check_collect_arguments
from factored_reco.data._arrays import bound_tolerance, snap_to_bounds
from factored_reco.data.dataset import Dataset
from factored_reco.data.failures import label_failures
from factored_reco.data.user_expert import CheckedExpert, load_expert
from factored_reco.exceptions import ConfigError, DatasetError, ExpertError, ModelFileError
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
    "check_reset_options",
    "StartSetter",
    "draw_start",
    "probe_start",
]


#: Memory a logged transition takes (Python lists of arrays, then the data set's arrays).
_LOGGED_BYTES = 600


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
    #: Steps whose action was drawn uniformly (``epsilon``), and the epsilon.
    explored: int = 0
    epsilon: float = 0.0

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
        explored = f", {self.explored} explored: epsilon {self.epsilon:g}" if self.epsilon else ""
        return (
            f"collected {self.episodes} trajectories, {self.transitions} transitions{explored} "
            f"({self.terminated} terminated, {self.truncated} cut by the time limit {self.max_steps}); "
            f"mean return {self.mean_return:.4g}{what}"
        )


def as_policy(expert, name: str = "expert", model=None):
    """A function ``states (n, k) -> actions (n,)`` for a policy object or a callable.

    With ``model``, the answers are checked
    (:class:`~factored_reco.data.user_expert.CheckedExpert`: one action per
    state, in range); without, they are passed on as they come (the
    toolkit's own agents, whose ``act_batch`` is checked by their tests).
    """
    if model is not None:
        return CheckedExpert(expert, model, name).act_batch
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


class _ReadOptions(dict):
    """Reset options that remember which keys the environment looked up."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.read: set = set()

    def __getitem__(self, key):
        self.read.add(key)
        return super().__getitem__(key)

    def get(self, key, default=None):
        self.read.add(key)
        return super().get(key, default)

    def __contains__(self, key):
        self.read.add(key)
        return super().__contains__(key)

    def pop(self, key, *default):
        self.read.add(key)
        return super().pop(key, *default)

    def setdefault(self, key, default=None):
        self.read.add(key)
        return super().setdefault(key, default)

    def _all(self):
        self.read.update(super().keys())

    def __iter__(self):
        self._all()
        return super().__iter__()

    def keys(self):
        self._all()
        return super().keys()

    def items(self):
        self._all()
        return super().items()

    def values(self):
        self._all()
        return super().values()

    def copy(self):
        self._all()
        return dict(super().items())


def reset_env(env, seed: int, options: dict | None, model: FactoredModel, *, check_read=False):
    """``env.reset(seed=seed, options=options)``; an environment that refuses the options is a ConfigError.

    With ``check_read`` (the first reset of a run), an option the environment's
    reset never looks up is refused too: a mistyped key (``--reset-option
    lwo=-1.0`` for MountainCar's ``low``) would otherwise be silently ignored.
    An environment that reads its options in any way (``options.get(key)``,
    ``key in options``, iterating them) reads the keys it uses.
    """
    if not options:
        return env.reset(seed=seed)
    tracked = _ReadOptions(options)
    try:
        out = env.reset(seed=seed, options=tracked)
    except Exception as exc:  # the environment's own error for options it does not take
        raise ConfigError(
            f"{model.source}: env {model.env!r} refuses the reset options {dict(options)}: "
            f"{type(exc).__name__}: {exc}"
        ) from None
    unread = [k for k in options if k not in tracked.read]
    if check_read and unread:
        seen = sorted(str(k) for k in tracked.read)
        raise ConfigError(
            f"--reset-option {', '.join(map(str, unread))}: env {model.env!r} did not read "
            f"{'this option' if len(unread) == 1 else 'these options'} at reset (it looked up: "
            f"{', '.join(seen) or 'no option'}); a mistyped key would be ignored"
        )
    return out


def check_reset_options(model: FactoredModel, options, *, allow_env_module=None) -> dict:
    """Parse ``options`` and check, with one reset, that the environment reads every key.

    Examples
    --------
    >>> check_reset_options("mountain_car", ["low=-0.6", "high=-0.4"])
    {'low': -0.6, 'high': -0.4}
    >>> check_reset_options("mountain_car", ["lwo=-0.6"])
    Traceback (most recent call last):
    ...
    factored_reco.exceptions.ConfigError: --reset-option lwo: env 'MountainCar-v0' did not read this option at reset (it looked up: high, low); a mistyped key would be ignored
    """
    model = load_model(model)
    parsed = parse_reset_options(options) if options else {}
    if parsed:
        env = make_env(model, allow_env_module=allow_env_module)
        try:
            reset_env(env, 0, parsed, model, check_read=True)
        finally:
            env.close()
    return parsed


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


def draw_start(model: FactoredModel, obs, start, rng: np.random.Generator) -> np.ndarray:
    """The chosen start state of an episode whose reset observed ``obs`` (``start`` not ``"reset"``)."""
    s0 = np.asarray(obs, dtype=np.float64).ravel().copy()
    if start == "uniform":
        return model.lows + rng.random(model.n_variables) * (model.highs - model.lows)
    for name, (lo, hi) in start.items():
        s0[model.variable_index(name)] = lo + rng.random() * (hi - lo)
    return s0


def probe_start(
    model: FactoredModel,
    expert,
    start,
    *,
    reset_options: dict | None = None,
    max_steps: int | None = None,
    allow_env_module=None,
    seed: int = 0,
    setting: str = "--start",
) -> None:
    """Check, before any work, that episodes can start as asked and the expert answers there.

    One environment is made, reset (with ``reset_options``), set to a start
    state drawn by ``start`` (``reset``, ``uniform`` or a box), its
    observation mapped onto the variables, and the expert asked once: the
    errors collection would meet in its first episode, at once. ``setting``
    names the option in the message (``--start``, ``test_start``).

    Raises
    ------
    ConfigError
        The environment refuses the reset options, or cannot start from a
        chosen state (the message says to use ``reset``).
    ExpertError, DatasetError, ModelFileError
        As collection would.
    """
    env = make_env(model, max_steps, allow_env_module=allow_env_module)
    try:
        options = parse_reset_options(reset_options) if reset_options else None
        obs, _ = reset_env(env, seed, options, model)
        if start != "reset":
            s0 = draw_start(model, obs, start, np.random.default_rng(seed))
            try:
                obs = StartSetter(model)(env, obs, s0, seed)
            except ConfigError as exc:
                shown = "a box" if isinstance(start, dict) else repr(start)
                raise ConfigError(f"{setting} {shown}: {exc}") from None
        clipped = np.zeros(model.n_variables, dtype=np.int64)
        state = _map_obs(model, obs, bound_tolerance(model), clipped, f"{model.env}, reset")
        CheckedExpert(expert, model).act_batch(state[None, :])
    finally:
        env.close()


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
    epsilon: float = 0.0,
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
    epsilon : float
        Epsilon-greedy exploration, in [0, 1], as for tabular models
        (:func:`~factored_reco.data.collection.collect`): with probability
        ``epsilon`` a step takes a uniformly drawn action instead of the
        expert's, and the data set's ``explored`` column marks it. The draws
        come from a stream of their own per episode, so the episodes' starts
        are the same for every ``epsilon``.

    Returns
    -------
    (Dataset, CollectSummary)

    Raises
    ------
    ParameterError
        ``n_trajectories`` (0..10^7), ``max_steps`` (1..10^7), ``epsilon`` or
        ``seed`` out of range.
    CapacityError
        Even one step per trajectory would not fit in memory.
    ConfigError
        A start, a reset option the environment does not read, or an action
        outside the model's.
    """
    model = load_model(model)
    if model.is_discrete:
        raise ModelFileError(
            f"{model.source}: collect_continuous is for models with continuous variables; "
            "use factored_reco.collect for tabular ones"
        )
    n_trajectories, max_steps, epsilon = check_collect_arguments(n_trajectories, max_steps, epsilon)
    if isinstance(start, str) and start not in ("reset", "uniform"):
        raise ConfigError(f"start must be 'reset', 'uniform' or a box of variables; got {start!r}")
    box = start if isinstance(start, dict) else None
    if box is not None:
        box = parse_start_box(model, [f"{k}={lo}:{hi}" for k, (lo, hi) in box.items()])
    expert = CheckedExpert(expert, model)
    options = parse_reset_options(reset_options) if reset_options else None
    env = make_env(model, max_steps, allow_env_module=allow_env_module)
    limit = getattr(env.spec, "max_episode_steps", None) if env.spec is not None else None
    rng = as_rng(seed)
    tol = bound_tolerance(model)
    clipped = np.zeros(model.n_variables, dtype=np.int64)
    setter = StartSetter(model)
    log = {k: [] for k in ("s", "a", "s2", "r", "t", "e", "x")}
    n_term = n_trunc = 0
    returns = []
    budget = TransitionBudget(f"{model.env}", bytes_per_transition=_LOGGED_BYTES)
    for ep in range(int(n_trajectories)):
        ep_seed = int(rng.integers(2**31 - 1))
        obs, _ = reset_env(env, ep_seed, options, model, check_read=ep == 0)
        where = f"{model.env} episode {ep}"
        explore = np.random.default_rng([ep_seed, 1]) if epsilon > 0 else None
        if start == "uniform" or box is not None:
            obs = setter(env, obs, draw_start(model, obs, box or start, rng), ep_seed)
        s = _map_obs(model, obs, tol, clipped, f"{where}, reset")
        total, t = 0.0, 0
        while True:
            try:
                a = int(expert.act_batch(s[None, :])[0])
            except ExpertError as exc:
                raise ExpertError(f"{where}, step {t}: {exc}") from exc.__cause__
            budget.add(1, t)
            explored = explore is not None and explore.random() < epsilon
            if explored:
                a = int(explore.integers(model.n_actions))
            obs, r, term, trunc, _ = env.step(a)
            s2 = _map_obs(model, obs, tol, clipped, f"{where}, step {t}")
            for k, v in zip(log, (s, a, s2, float(r), bool(term), ep, explored)):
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
        explored=np.array(log["x"], dtype=bool) if epsilon > 0 else None,
        source=f"<collect {model.name} n={n_trajectories}"
        + (f" epsilon={epsilon:g}" if epsilon else "")
        + ">",
    )
    data = label_failures(data)
    summary = CollectSummary(
        episodes=int(n_trajectories),
        transitions=len(data),
        terminated=n_term,
        truncated=n_trunc,
        clipped={v: int(c) for v, c in zip(model.variable_names, clipped)},
        mean_return=float(np.mean(returns)) if returns else float("nan"),
        max_steps=limit,
        explored=data.n_explored,
        epsilon=epsilon,
    )
    return data, summary
