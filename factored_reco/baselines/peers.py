"""Peer baselines from d3rlpy: DiscreteBC, DiscreteCQL and DiscreteBCQ on one-hot factored states.

The offline-RL and behaviour-cloning library users compare against:
`d3rlpy <https://github.com/takuseno/d3rlpy>`_ 2.8.1 (the optional extra
``peers``). :class:`D3rlpyPolicy` trains one of its discrete offline
algorithms in this process on exactly a :class:`~factored_reco.data.dataset.Dataset`
(the factored state one-hot encoded per variable) and acts greedily through
the project's policy protocol. It never requests: where its data has nothing
to say it acts anyway, which is what the experiments' ``frac_episodes_failed``
and reward measure.

Fixed settings (:data:`SETTINGS`), chosen once on taxi and used everywhere:

- every algorithm: d3rlpy's default encoder (two hidden layers of 256 ReLU
  units), Adam, learning rate 1e-3, the network seeded from ``seed``;
- ``bc`` (``DiscreteBCConfig``): batch 100, beta 0.5 (its defaults), 3000 steps;
- ``cql`` (``DiscreteCQLConfig``): batch 32, gamma 0.99, alpha 1, a target
  update every 100 steps (the default, 8000, is tuned for Atari), 5000 steps;
- ``bcq`` (``DiscreteBCQConfig``): batch 32, gamma 0.99, beta 0.01 (the
  default 0.5 regularizes the imitator's logits so much that every taxi
  action passes the 0.3 action filter), a target update every 100 steps,
  5000 steps.

Installing: d3rlpy 2.8.1 pins ``gymnasium==1.0.0``, which has no ``Taxi-v4``;
install it without its dependencies so that the project's gymnasium stays,
and its real runtime dependencies from the extra::

    pip install 'factored_reco[peers]'
    pip install --no-deps d3rlpy==2.8.1

(``make test`` does both.) d3rlpy saves models with pickle; nothing here
loads a d3rlpy file: models are trained in-process only.

Examples
--------
>>> from factored_reco.data.collection import collect
>>> if available():
...     pi = D3rlpyPolicy("taxi", "bc", n_steps=20, seed=0).fit(collect("taxi", 2, seed=0))
...     acts = pi.act_batch([[0, 0, 0, 1], [4, 4, 2, 0]])
... else:
...     acts = np.zeros(2, dtype=np.int64)
>>> acts.shape, acts.dtype
((2,), dtype('int64'))
"""

from __future__ import annotations

import contextlib
import importlib.util
import logging
import random
import time

import numpy as np

from factored_reco.base import BasePolicy
from factored_reco.exceptions import ConfigError, DatasetError
from factored_reco.model.factored_model import FactoredModel, load_model, require_same_model
from factored_reco.model.space import FactoredSpace

__all__ = [
    "D3rlpyPolicy",
    "PEER_AGENTS",
    "SETTINGS",
    "D3RLPY_VERSION",
    "available",
    "require",
    "one_hot",
    "episodes_of",
]

#: The d3rlpy release the settings were chosen with (the ``peers`` extra pins it).
D3RLPY_VERSION = "2.8.1"

#: Experiment agent names -> algorithm.
PEER_AGENTS = {"d3rlpy_bc": "bc", "d3rlpy_cql": "cql", "d3rlpy_bcq": "bcq"}

#: Per algorithm: the d3rlpy config class, its fixed parameters and the training steps.
SETTINGS = {
    "bc": ("DiscreteBCConfig", {"learning_rate": 1e-3, "batch_size": 100, "beta": 0.5}, 3000),
    "cql": (
        "DiscreteCQLConfig",
        {
            "learning_rate": 1e-3,
            "batch_size": 32,
            "gamma": 0.99,
            "alpha": 1.0,
            "target_update_interval": 100,
        },
        5000,
    ),
    "bcq": (
        "DiscreteBCQConfig",
        {
            "learning_rate": 1e-3,
            "batch_size": 32,
            "gamma": 0.99,
            "beta": 0.01,
            "action_flexibility": 0.3,
            "target_update_interval": 100,
        },
        5000,
    ),
}

_INSTALL = (
    "pip install 'factored_reco[peers]' and pip install --no-deps d3rlpy==2.8.1 "
    "(d3rlpy pins gymnasium 1.0.0, which has no Taxi-v4; --no-deps keeps the project's)"
)


def available() -> bool:
    """Whether d3rlpy can be imported (without importing it)."""
    return importlib.util.find_spec("d3rlpy") is not None


def require(what: str = "the d3rlpy agents"):
    """Import d3rlpy (quietly) or raise a ConfigError saying how to install it."""
    if not available():
        raise ConfigError(f"{what} need the optional extra 'peers': {_INSTALL}")
    # d3rlpy imports gym, whose first import prints a banner: gym is imported quietly first
    # (only its notice is silenced); d3rlpy's own logging is silenced per fit
    from factored_reco.envs._make import quiet_legacy_gym

    quiet_legacy_gym()
    import d3rlpy

    return d3rlpy


def one_hot(model: FactoredModel, states) -> np.ndarray:
    """``(n, sum of domain sizes)`` float32 features: one one-hot block per variable.

    Examples
    --------
    >>> one_hot(load_model("hazard_grid"), [[1, 0, 1]]).astype(int).tolist()
    [[0, 1, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0, 1]]
    """
    states = np.asarray(states, dtype=np.int64)
    states = states[None, :] if states.ndim == 1 else states
    sizes = np.asarray(model.sizes, dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    out = np.zeros((len(states), int(sizes.sum())), dtype=np.float32)
    rows = np.repeat(np.arange(len(states)), len(sizes))
    out[rows, (states + offsets).ravel()] = 1.0
    return out


def episodes_of(data) -> list[tuple[np.ndarray, bool]]:
    """Split a data set into runs of contiguous transitions: ``(row indices, terminated)``.

    A run ends where the episode id changes, where a transition terminates,
    or where the next transition does not start in this one's ``s'`` (data
    joined from several sources). A run that does not terminate ends in a
    timeout, so d3rlpy sees its last ``s'`` as an observation.
    """
    T = len(data)
    if T == 0:
        return []
    term = np.zeros(T, dtype=bool) if data.terminated is None else data.terminated
    cut = np.zeros(T, dtype=bool)
    cut[-1] = True
    if T > 1:
        cut[:-1] = (
            (data.episode[1:] != data.episode[:-1])
            | term[:-1]
            | np.any(data.next_states[:-1] != data.states[1:], axis=1)
        )
    ends = np.flatnonzero(cut)
    starts = np.concatenate([[0], ends[:-1] + 1])
    return [(np.arange(a, b + 1), bool(term[b])) for a, b in zip(starts, ends)]


@contextlib.contextmanager
def _isolated_seed(seed: int):
    """Seed Python's, numpy's and torch's global generators (d3rlpy samples from them), then restore."""
    import torch

    py_state, np_state = random.getstate(), np.random.get_state()  # noqa: NPY002
    with torch.random.fork_rng(devices=[]):
        random.seed(seed)
        np.random.seed(seed)  # noqa: NPY002 - d3rlpy samples minibatches from it
        torch.manual_seed(seed)
        try:
            yield
        finally:
            random.setstate(py_state)
            np.random.set_state(np_state)  # noqa: NPY002


@contextlib.contextmanager
def _quiet():
    """d3rlpy logs through structlog to standard output; keep warnings and errors only."""

    import structlog

    old = structlog.get_config()
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))
    try:
        yield
    finally:
        structlog.configure(**old)


class D3rlpyPolicy(BasePolicy):
    """A d3rlpy discrete offline algorithm trained on a data set, acting on factored states.

    Parameters
    ----------
    model : FactoredModel or str
        A tabular model.
    algo : {"bc", "cql", "bcq"}
        DiscreteBC, DiscreteCQL or DiscreteBCQ (settings: :data:`SETTINGS`).
    n_steps : int, optional
        Gradient steps (default: the algorithm's in :data:`SETTINGS`).
    seed : int
        Seeds the network initialization and minibatch sampling (the global
        generators are restored afterwards), so a fixed seed gives the same
        policy.
    **params
        Overrides of the d3rlpy config parameters.

    Attributes
    ----------
    algo_ : d3rlpy algorithm
        The trained model.
    fit_seconds_ : float
        Wall-clock training time.
    """

    def __init__(
        self,
        model: FactoredModel | str,
        algo: str = "bc",
        n_steps: int | None = None,
        seed: int = 0,
        **params,
    ):
        self.model = load_model(model)
        if algo not in SETTINGS:
            raise ConfigError(f"algo must be one of {', '.join(SETTINGS)}; got {algo!r}")
        if n_steps is not None and int(n_steps) < 1:
            raise ConfigError(f"n_steps must be >= 1; got {n_steps}")
        self.algo = algo
        self.n_steps = n_steps
        self.seed = int(seed)
        self.params = params

    def fit(self, data) -> D3rlpyPolicy:
        """Train on ``data`` (every transition, one-hot states); returns self.

        Raises
        ------
        ConfigError
            d3rlpy is not installed, or the model is continuous.
        DatasetError
            The data set is empty, belongs to another model, or (``cql``,
            ``bcq``) has no rewards.
        """
        d3rlpy = require(f"agent 'd3rlpy_{self.algo}'")
        import torch
        from d3rlpy.constants import ActionSpace
        from d3rlpy.dataset import Episode, InfiniteBuffer, ReplayBuffer
        from d3rlpy.logging import NoopAdapterFactory

        model = self.model
        model.require_discrete("the d3rlpy agents")
        require_same_model(data.model, model, where=data.source)
        if len(data) == 0:
            raise DatasetError(f"{data.source}: the data set has no transitions to train on")
        if self.algo != "bc" and data.rewards is None:
            raise DatasetError(
                f"{data.source}: d3rlpy_{self.algo} learns from rewards, and the data set has none"
            )
        rewards = np.zeros(len(data)) if data.rewards is None else data.rewards
        episodes = []
        for rows, terminated in episodes_of(data):
            obs = data.states[rows]
            acts = data.actions[rows]
            rew = rewards[rows]
            if not terminated:  # the last s' as an observation: its transition is kept
                obs = np.vstack([obs, data.next_states[rows[-1]][None, :]])
                acts = np.append(acts, 0)
                rew = np.append(rew, 0.0)
            episodes.append(
                Episode(
                    observations=one_hot(model, obs),
                    actions=acts.reshape(-1, 1).astype(np.int64),
                    rewards=rew.reshape(-1, 1).astype(np.float32),
                    terminated=terminated,
                )
            )
        name, fixed, steps = SETTINGS[self.algo]
        steps = int(self.n_steps or steps)
        config = getattr(d3rlpy.algos, name)(**{**fixed, **self.params})
        torch.set_num_threads(1)
        t0 = time.perf_counter()
        with _isolated_seed(self.seed), _quiet():
            buffer = ReplayBuffer(
                InfiniteBuffer(),
                episodes=episodes,
                action_space=ActionSpace.DISCRETE,
                action_size=model.n_actions,
            )
            algo = config.create(device="cpu:0")
            algo.fit(
                buffer,
                n_steps=steps,
                n_steps_per_epoch=steps,
                logger_adapter=NoopAdapterFactory(),
                show_progress=False,
                save_interval=steps + 1,
                with_timestamp=False,
            )
        self.fit_seconds_ = time.perf_counter() - t0
        self.algo_ = algo
        self.space_ = FactoredSpace(model.sizes)
        return self

    def act_batch(self, states) -> np.ndarray:
        """Greedy actions (never :data:`~factored_reco.recovery.mdp.REQUEST`)."""
        self._check_fitted("algo_")
        import torch

        with torch.no_grad():
            out = self.algo_.predict(one_hot(self.model, states))
        return np.asarray(out, dtype=np.int64).reshape(-1)

    def act_ids(self, ids) -> np.ndarray:
        """Greedy actions of flat state ids."""
        return self.act_batch(self.space_.decode(ids))

    def explain(self, state) -> str:
        """What the policy does: it always acts."""
        return f"d3rlpy {SETTINGS[self.algo][0][:-6]}: always acts (never requests)"

    def __repr__(self) -> str:
        return f"D3rlpyPolicy(model={self.model.name!r}, algo={self.algo!r}, seed={self.seed})"
