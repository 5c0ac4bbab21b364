"""Make the environment a model file names (and its tabular dynamics), without running code the file names.

``[model] env`` may only name an id that is registered with gymnasium once
gymnasium itself and :mod:`factored_reco.envs` (the toolkit's own ids) are
imported. gymnasium's ``"module:Env-v0"`` form, which imports ``module``
(from the current directory, under ``python -m``), is refused: a model file
is data and must never run code. A user who needs a third-party
registration opts in explicitly, naming the module: ``--allow-env-module
MODULE`` on the command line, ``allow_env_module="MODULE"`` in Python. The
allowed modules are imported (their code runs) before the id is looked up,
and only they may appear as a prefix. See ``docs/robustness.md`` ("Code from
model files").

Examples
--------
>>> from factored_reco import load_model
>>> resolve_env_id(load_model("taxi"))
'Taxi-v4'
>>> doc = load_model("taxi").to_dict()
>>> doc["model"]["env"] = "evil_module:Taxi-v4"
>>> from factored_reco.model.factored_model import FactoredModel
>>> resolve_env_id(FactoredModel.from_dict(doc, source="m.toml"))
Traceback (most recent call last):
...
factored_reco.exceptions.ModelFileError: m.toml: [model] env 'evil_module:Taxi-v4' names the Python module 'evil_module', which gymnasium would import (running its code); a model file may not run code. If you trust that module, allow it: --allow-env-module evil_module (Python: allow_env_module='evil_module')
"""

from __future__ import annotations

import difflib
import importlib
import importlib.util
import os
import sys
from collections.abc import Iterable

import gymnasium as gym

from factored_reco.envs.tabular import TabularDynamics
from factored_reco.exceptions import ModelFileError, ParameterError
from factored_reco.model.factored_model import load_model

__all__ = [
    "PROJECT_ENV_MODULES",
    "allowed_modules",
    "resolve_env_id",
    "make_env",
    "dynamics_for",
    "quiet_legacy_gym",
    "import_allowed_module",
]


def quiet_legacy_gym() -> None:
    """Import the legacy ``gym`` package, when it is installed, without its "unmaintained" banner.

    The toolkit never uses ``gym``: it is installed only as a dependency of
    d3rlpy (the ``peers`` extra). But stable-baselines3 and d3rlpy import it
    whenever it is installed, and its first import prints a four-line banner
    ("Gym has been unmaintained since 2022 ...", from ``gym_notices``) on
    standard error, so every command that fits continuous RECO or a d3rlpy
    agent printed it. Call this before importing either: ``gym`` is imported
    once with that notice table empty (restored at once), so later imports
    are silent; nothing else ``gym`` or anyone prints is hidden.
    """
    if "gym" in sys.modules or importlib.util.find_spec("gym") is None:
        return
    try:
        import gym_notices.notices as table
    except ImportError:
        table = None
    saved = dict(getattr(table, "notices", {}) or {})
    if table is not None:
        table.notices.clear()
    try:
        import gym  # noqa: F401 - imported here so that its banner is not printed later
    except Exception:  # noqa: BLE001 - a broken gym install: stable-baselines3 copes without it
        sys.modules.pop("gym", None)
    finally:
        if table is not None:
            table.notices.update(saved)


#: The toolkit's own modules that register gymnasium ids; a prefix naming one
#: of them is accepted (generated grid-taxi model files use it).
PROJECT_ENV_MODULES = (
    "factored_reco.envs",
    "factored_reco.envs.grid_taxi",
    "factored_reco.envs.hazard_grid",
)


def allowed_modules(allow_env_module: str | Iterable[str] | None) -> tuple[str, ...]:
    """The opt-in as a tuple of module names (one name, several, or none).

    Raises
    ------
    ParameterError
        Not a string or an iterable of strings, or a name that is not a dotted
        Python module name.
    """
    if allow_env_module is None:
        return ()
    names = [allow_env_module] if isinstance(allow_env_module, str) else list(allow_env_module)
    for name in names:
        if not isinstance(name, str) or not all(part.isidentifier() for part in name.split(".")):
            raise ParameterError(
                f"allow_env_module must name Python modules (such as 'my_envs' or "
                f"'pkg.envs'); got {name!r}"
            )
    return tuple(dict.fromkeys(names))


def import_allowed_module(name: str):
    """Import a module the user allowed, found on the import path or in the current folder.

    ``python -m factored_reco`` has the current folder on the import path,
    the ``factored-reco`` script does not; a module of your own next to your
    model file (``my_envs.py``) is found by both. The current folder is tried
    last (appended to ``sys.path``), so it never shadows an installed module.
    """
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as exc:
        top = name.split(".")[0]
        here = os.getcwd()
        if exc.name not in (top, name) or here in sys.path or "" in sys.path:
            raise
        if not (
            os.path.isfile(os.path.join(here, f"{top}.py"))
            or os.path.isdir(os.path.join(here, top))
        ):
            raise
        sys.path.append(here)
        return importlib.import_module(name)


def _hint(module: str) -> str:
    return (
        f"If you trust that module, allow it: --allow-env-module {module} "
        f"(Python: allow_env_module={module!r})"
    )


def resolve_env_id(model, allow_env_module: str | Iterable[str] | None = None) -> str:
    """The registered gymnasium id that ``[model] env`` names, importing only allowed modules.

    Parameters
    ----------
    model : FactoredModel
    allow_env_module : str or iterable of str, optional
        Modules the user allows to be imported to register environments.

    Returns
    -------
    str
        The id without any module prefix; ``gymnasium.make`` of it imports nothing
        the model file chose.

    Raises
    ------
    ModelFileError
        ``[model] env`` is missing, names a module that is not allowed, or names
        an id that is not registered.
    """
    # the toolkit's ids are registered: importing this module ran factored_reco.envs first
    allowed = allowed_modules(allow_env_module)
    env = model.env
    if not env:
        raise ModelFileError(
            f"{model.source}: [model] env is not set; name the gymnasium id the model describes"
        )
    module, sep, env_id = env.rpartition(":")
    if sep and module not in PROJECT_ENV_MODULES and module not in allowed:
        raise ModelFileError(
            f"{model.source}: [model] env {env!r} names the Python module {module!r}, which "
            f"gymnasium would import (running its code); a model file may not run code. "
            f"{_hint(module)}"
        )
    for name in allowed:
        try:
            import_allowed_module(name)
        except Exception as exc:  # the user's module: any error it raises
            raise ModelFileError(
                f"{model.source}: --allow-env-module {name}: the module cannot be imported "
                f"({type(exc).__name__}: {exc})"
            ) from None
    if not env_id or env_id not in gym.registry:
        close = difflib.get_close_matches(env_id, list(gym.registry), n=3)
        hints = [f"did you mean {' or '.join(close)}?"] if close else []
        if not allowed:
            hints.append(
                "an environment registered by another package needs that package allowed "
                "(--allow-env-module PACKAGE)"
            )
        raise ModelFileError(
            f"{model.source}: [model] env {env!r} is not a registered gymnasium id"
            + "".join(f"; {h}" for h in hints)
        )
    return env_id


def make_env(
    model,
    render_mode: str | None = None,
    *,
    allow_env_module: str | Iterable[str] | None = None,
    **kwargs,
):
    """``gymnasium.make`` of the id ``[model] env`` names, with ``[model] env_kwargs``.

    ``render_mode`` is passed to ``gymnasium.make`` only when the environment
    lists it in its ``metadata["render_modes"]`` (ask for ``"ansi"`` and get
    text where the environment has it, no rendering elsewhere).

    Parameters
    ----------
    model : FactoredModel or str
    render_mode : str, optional
    allow_env_module : str or iterable of str, optional
        Modules you allow to be imported to register the environment (the
        ``--allow-env-module`` opt-in); see :func:`resolve_env_id`.
    **kwargs
        Passed to ``gymnasium.make`` after the model's ``env_kwargs``.

    Raises
    ------
    ModelFileError
        As :func:`resolve_env_id`, or the environment cannot be made.

    Examples
    --------
    >>> env = make_env("taxi")
    >>> env.spec.id
    'Taxi-v4'
    >>> make_env("taxi", render_mode="ansi").render_mode, make_env("hazard_grid", "ansi").render_mode
    ('ansi', None)
    """
    model = load_model(model)
    env_id = resolve_env_id(model, allow_env_module)

    def make(**extra):
        try:
            return gym.make(env_id, **{**model.env_kwargs, **kwargs, **extra})
        except Exception as exc:  # gymnasium and the environments raise several kinds
            raise ModelFileError(
                f"{model.source}: [model] env {model.env!r} cannot be made: {type(exc).__name__}: {exc}"
            ) from None

    env = make()
    if render_mode is not None and render_mode in env.metadata.get("render_modes", []):
        env.close()
        env = make(render_mode=render_mode)
    return env


def dynamics_for(model, *, allow_env_module: str | Iterable[str] | None = None):
    """The true tabular dynamics of the gymnasium environment a model names (``[model] env``).

    The environment is made by :func:`make_env`. The registered
    ``max_episode_steps`` is kept (:attr:`TabularDynamics.max_episode_steps
    <factored_reco.envs.tabular.TabularDynamics.max_episode_steps>`).

    Parameters
    ----------
    model : FactoredModel or str
    allow_env_module : str or iterable of str, optional
        See :func:`make_env`.

    Returns
    -------
    TabularDynamics

    Raises
    ------
    ModelFileError
        As :func:`make_env`; and an environment that has no ``P`` table, or
        whose state or action count differs from the model's.

    Examples
    --------
    >>> dyn = dynamics_for("taxi")
    >>> dyn.n_states, dyn.n_actions, dyn.max_episode_steps
    (500, 6, 200)
    """

    model = load_model(model)
    model.require_discrete("collecting expert data")
    env = make_env(model, allow_env_module=allow_env_module)
    if not hasattr(env.unwrapped, "P"):
        raise ModelFileError(
            f"{model.source}: [model] env {model.env!r} has no P table (a tabular toy-text environment is needed)"
        )
    dyn = TabularDynamics.from_gymnasium(env)
    if dyn.n_states != model.n_states or dyn.n_actions != model.n_actions:
        raise ModelFileError(
            f"{model.source}: env {model.env!r} has {dyn.n_states} states and {dyn.n_actions} actions; "
            f"the model declares {model.n_states} and {model.n_actions}"
        )
    return dyn
