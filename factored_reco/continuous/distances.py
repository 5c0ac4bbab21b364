"""How far a state is from the data: weighted L1 (the paper) and a density score.

Continuous RECO asks two questions (Definitions 6 and 7):

- ``d(s, D) < zeta_D``: is ``s`` close to a state of the data? Then the
  imitation policy is trusted, and the recovery simulator pays 1.
- ``d_a((s_bar, a), D_bar) < zeta_mu``: was action ``a`` taken from an
  abstract state close to ``s_bar``? Then the recovery simulator may take it.

Both are answered by an *out-of-distribution measure* with ``fit``,
``score`` (lower = closer to the data) and ``near`` (``score < threshold``):

- :class:`WeightedL1` (name ``"l1"``): the weighted L1 distance to the
  nearest data point, by a ``scipy.spatial.cKDTree`` over the points scaled
  by their weights (L1 metric), so one query answers many states;
  ``threshold`` is ``zeta`` itself.
- :class:`DensityScore` (name ``"density"``): minus the log-likelihood under
  a pomegranate ``GeneralMixtureModel`` of diagonal normals fit on the data
  (scaled by the weights); ``threshold`` is the ``quantile`` of the training
  points' scores, so ``near`` rejects that share of the data itself and
  everything less likely.

With ``actions``, both fit one index per action, over the points from which
that action was taken (``d_a``).

Examples
--------
>>> pts = np.array([[0.0, 0.0], [10.0, 0.0]])
>>> d = WeightedL1(weights=[1.0, 0.5], threshold=3.0).fit(pts)
>>> d.score([[1.0, 2.0], [10.0, 10.0]]).tolist()      # 1 + 0.5 * 2; 0.5 * 10
[2.0, 5.0]
>>> d.near([[1.0, 2.0], [10.0, 10.0]]).tolist()
[True, False]
>>> da = WeightedL1([1.0, 1.0], 3.0).fit(pts, actions=[0, 1], n_actions=3)
>>> da.score([[1.0, 0.0]] * 3, actions=[0, 1, 2]).tolist()   # action 2 never taken
[1.0, 9.0, inf]
"""

from __future__ import annotations

import numpy as np

from factored_reco._validation import check_positive_float
from factored_reco.base import BaseEstimator
from factored_reco.continuous._mlp import fit_mlp, mlp_forward, scale_to_unit
from factored_reco.exceptions import ConfigError, NotFittedError

__all__ = [
    "WeightedL1",
    "DensityScore",
    "EnsembleDisagreement",
    "make_measure",
    "MEASURES",
    "SCALES",
    "scaled_weights",
    "heldout_nn_distances",
]

#: Names accepted by :func:`make_measure`.
MEASURES = ("l1", "density", "ensemble")
#: How a variable's weight is applied: ``"range"`` (per unit of its range
#: ``high - low``: unit-free, the default of the agents) or ``"raw"`` (per unit
#: of the variable itself, as in the paper).
SCALES = ("range", "raw")


def scaled_weights(weights, lows, highs, scale: str = "range") -> np.ndarray:
    """The per-column factors of the weighted L1 distance.

    ``"range"`` divides each weight by its variable's range, so that a
    difference of the whole range counts ``weight``, whatever the variable's
    units (multiplying a variable and its bounds by 1000 changes nothing);
    ``"raw"`` uses the weights as they are (per unit of the variable).

    Examples
    --------
    >>> scaled_weights([1.0, 2.0], [0.0, -1.0], [10.0, 1.0]).tolist()
    [0.1, 1.0]
    >>> scaled_weights([1.0, 2.0], [0.0, -1.0], [10.0, 1.0], "raw").tolist()
    [1.0, 2.0]
    """
    w = np.asarray(weights, dtype=np.float64)
    if scale == "raw":
        return w.copy()
    if scale != "range":
        raise ConfigError(f"unknown scale {scale!r} (allowed: {', '.join(SCALES)})")
    span = np.asarray(highs, dtype=np.float64) - np.asarray(lows, dtype=np.float64)
    return w / np.where(span > 0, span, 1.0)


def heldout_nn_distances(points, weights, groups=None, folds: int = 20) -> np.ndarray:
    """Weighted L1 distance from every point to the nearest point of *other* episodes.

    The episodes (``groups``) are split into at most ``folds`` folds; a point's
    distance is to the nearest point outside its fold, so that a
    demonstration is compared with the others, not with its own neighbouring
    steps. Without groups (or with one), each point is compared with all
    other points. These distances are how far a fresh demonstration of the
    same expert typically lies from the data: their upper quantiles are the
    data-relative thresholds ``zeta_D`` and ``zeta_mu``.

    Examples
    --------
    >>> pts = np.array([[0.0], [0.1], [5.0], [5.2]])
    >>> heldout_nn_distances(pts, [1.0], groups=[0, 0, 1, 1]).round(2).tolist()
    [5.0, 4.9, 4.9, 5.1]
    >>> heldout_nn_distances(pts, [1.0]).round(2).tolist()
    [0.1, 0.1, 0.2, 0.2]
    """
    from scipy.spatial import cKDTree

    x = _as_points(points) * np.asarray(weights, dtype=np.float64)
    n = len(x)
    out = np.full(n, np.inf)
    if n < 2:
        return out
    g = np.zeros(n, dtype=np.int64) if groups is None else np.asarray(groups)
    _, gid = np.unique(g, return_inverse=True)
    n_groups = int(gid.max()) + 1
    if n_groups < 2:
        d, _ = cKDTree(x).query(x, k=2, p=1)
        return np.asarray(d[:, 1], dtype=np.float64)
    fold = gid % max(2, min(int(folds), n_groups))
    for f in np.unique(fold):
        sel = fold == f
        d, _ = cKDTree(x[~sel]).query(x[sel], k=1, p=1)
        out[sel] = d
    return out


def _as_points(x) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    return a[None, :] if a.ndim == 1 else a


class _Measure(BaseEstimator):
    """Shared logic: one index over all points, or one per action."""

    def _check(self) -> None:
        if not hasattr(self, "parts_"):
            raise NotFittedError(
                f"this {type(self).__name__} is not fitted yet; call fit(points) first"
            )

    def fit(self, points, actions=None, n_actions: int | None = None):
        """Index ``points`` (``(n, d)``); with ``actions``, one index per action.

        Returns self.
        """
        pts = _as_points(points)
        w = np.asarray(self.weights, dtype=np.float64)
        if pts.shape[1] != len(w):
            raise ConfigError(
                f"{type(self).__name__}: points have {pts.shape[1]} columns but {len(w)} weights"
            )
        if actions is None:
            self.per_action_ = False
            self.parts_ = [self._fit_part(pts)]
        else:
            acts = np.asarray(actions, dtype=np.int64)
            if len(acts) != len(pts):
                raise ConfigError(
                    f"{type(self).__name__}: {len(pts)} points but {len(acts)} actions"
                )
            k = int(n_actions if n_actions is not None else (acts.max() + 1 if len(acts) else 0))
            self.per_action_ = True
            self.parts_ = [self._fit_part(pts[acts == a]) for a in range(k)]
        self.n_points_ = len(pts)
        return self

    def fit_dataset(self, data, columns=None, per_action: bool = False):
        """Fit on a :class:`~factored_reco.data.dataset.Dataset`: its states (``columns`` of them).

        With ``per_action``, one index per action (``d_a`` on ``D_bar``). Returns self.
        """
        cols = np.arange(data.model.n_variables) if columns is None else np.asarray(columns)
        pts = data.states[:, cols]
        if per_action:
            return self.fit(pts, actions=data.actions, n_actions=data.model.n_actions)
        return self.fit(pts)

    def score(self, points, actions=None) -> np.ndarray:
        """Distance-like score of every point (lower = closer to the data; ``inf`` without data)."""
        self._check()
        pts = _as_points(points)
        if not self.per_action_:
            return self._score_part(self.parts_[0], pts)
        if actions is None:
            raise ConfigError(f"this {type(self).__name__} was fit per action; pass actions=")
        acts = np.broadcast_to(np.asarray(actions, dtype=np.int64), (len(pts),))
        out = np.full(len(pts), np.inf)
        for a, part in enumerate(self.parts_):
            sel = np.flatnonzero(acts == a)
            if len(sel):
                out[sel] = self._score_part(part, pts[sel])
        return out

    def near(self, points, actions=None) -> np.ndarray:
        """``score < threshold`` for every point."""
        return self.score(points, actions) < self.thresholds(actions, len(_as_points(points)))

    def thresholds(self, actions=None, n: int = 1) -> np.ndarray:
        """The threshold of each point (per action for a per-action density)."""
        self._check()
        return np.full(n, float(self.threshold))


class WeightedL1(_Measure):
    """Weighted L1 distance to the nearest data point (the paper's ``d`` and ``d_a``).

    Parameters
    ----------
    weights : array_like
        One weight per column (the model's variable weights, or those of the
        abstraction's variables).
    threshold : float
        ``near`` means ``distance < threshold`` (``zeta_D`` or ``zeta_mu``).

    Attributes
    ----------
    parts_ : list of cKDTree or None
        One tree (or one per action; ``None`` for an action never taken).
    """

    name = "l1"

    def __init__(self, weights, threshold: float = 10.0):
        self.weights = weights
        self.threshold = check_positive_float("WeightedL1: threshold", threshold)

    def _fit_part(self, pts: np.ndarray):
        from scipy.spatial import cKDTree

        if len(pts) == 0:
            return None
        return cKDTree(pts * np.asarray(self.weights, dtype=np.float64))

    def _score_part(self, tree, pts: np.ndarray) -> np.ndarray:
        if tree is None:
            return np.full(len(pts), np.inf)
        d, _ = tree.query(pts * np.asarray(self.weights, dtype=np.float64), k=1, p=1)
        return np.asarray(d, dtype=np.float64)


class DensityScore(_Measure):
    """Minus the log-likelihood under a Gaussian mixture fit on the data (pomegranate).

    Parameters
    ----------
    weights : array_like
        Columns are multiplied by their weights before fitting (a weight of 0
        drops the column), so that important variables separate the data as
        they do in the weighted L1 distance.
    quantile : float
        ``threshold_`` is this quantile of the training points' scores.
    n_components : int
        Mixture components (fewer when there are few points).
    min_cov : float, optional
        Variance (in weighted units) of the jitter added to the training
        points and to every component's initial variances: the resolution of
        the density. Default: ``(median weighted range / 120) ** 2`` over the
        columns, where a column's weighted range is that of its points (0.25
        for the navigation task with the paper's weights).
    max_iter : int
        EM iterations.
    seed : int
        Initialization (k-means) of the mixture.

    Attributes
    ----------
    parts_ : list of (dict or None, ndarray, float)
        The fitted mixture's parameters (``means``, ``covs``, ``log_priors``,
        scored with numpy, and the pomegranate ``GeneralMixtureModel`` itself
        as ``mixture``), the
        center subtracted before fitting, and the threshold; for all points
        or per action.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> pts = rng.normal(size=(400, 2))
    >>> d = DensityScore([1.0, 1.0], quantile=0.05, n_components=2).fit(pts)
    >>> d.near([[0.0, 0.0], [6.0, 6.0]]).tolist()
    [True, False]
    """

    name = "density"

    def __init__(
        self,
        weights,
        quantile: float = 0.02,
        n_components: int = 8,
        min_cov: float | None = None,
        max_iter: int = 50,
        seed: int = 0,
    ):
        self.weights = weights
        self.quantile = quantile
        self.n_components = n_components
        self.min_cov = min_cov
        self.max_iter = max_iter
        self.seed = seed

    @property
    def threshold(self) -> float:
        """The threshold of the (single) mixture."""
        self._check()
        return self.parts_[0][2]

    def _cols(self) -> np.ndarray:
        return np.asarray(self.weights, dtype=np.float64) > 0

    def _fit_part(self, pts: np.ndarray):
        if not 0.0 < self.quantile < 1.0:
            raise ConfigError(f"DensityScore: quantile must be in (0, 1); got {self.quantile}")
        if len(pts) < 2:
            return (None, 0.0, -np.inf)
        import torch
        from pomegranate.distributions import Normal
        from pomegranate.gmm import GeneralMixtureModel
        from scipy.cluster.vq import kmeans2

        torch.set_num_threads(1)
        rng = np.random.default_rng(int(self.seed))
        x = self._weighted(pts)
        center = x.mean(axis=0)
        # pomegranate 1.x applies no variance floor in EM: centering plus a jitter of
        # variance min_cov keeps every component's variances positive (a constant column
        # such as the goal within one cluster would otherwise give zero variance)
        min_cov = self.min_cov
        if min_cov is None:
            spread = np.ptp(x, axis=0) if len(x) else np.ones(x.shape[1])
            min_cov = float(np.median(spread) / 120.0) ** 2 or 1e-12
        self.min_cov_ = min_cov
        x = x - center + rng.normal(0.0, np.sqrt(min_cov), size=x.shape)
        k = int(max(1, min(self.n_components, len(x) // 10)))
        while True:
            gmm = self._em(x, k, min_cov, rng, kmeans2, Normal, GeneralMixtureModel, torch)
            if gmm is not None or k == 1:
                break
            # pomegranate 1.x has no variance floor in EM: a component that collapses onto
            # (nearly) identical points, such as demonstration starts at rest, gets a zero
            # variance and the fit raises; one component fewer (the same generator, so the
            # retry is as deterministic as the first fit)
            k -= 1
        if gmm is None:
            raise ConfigError(
                f"DensityScore: the mixture of one component cannot be fit on {len(x)} points "
                "(a variable with no spread?); use distance='l1'"
            )
        # scored with numpy from the fitted parameters: exact, and fast on small batches
        params = {
            "means": np.stack([d.means.detach().double().numpy() for d in gmm.distributions]),
            "covs": np.stack([d.covs.detach().double().numpy() for d in gmm.distributions]),
            "log_priors": np.log(gmm.priors.detach().double().numpy()),
            "mixture": gmm,
        }
        part = (params, center, 0.0)
        train = self._score_part(part, pts)
        return (params, center, float(np.quantile(train, 1.0 - self.quantile)))

    def _em(self, x, k, min_cov, rng, kmeans2, Normal, GeneralMixtureModel, torch):
        """EM of a ``k``-component diagonal mixture from k-means++; ``None`` when it collapses."""
        _, labels = kmeans2(x, k, seed=rng, minit="++")
        comps = []
        for c in np.unique(labels):
            xs = x[labels == c]
            if len(xs) >= 2:
                comps.append(
                    Normal(
                        means=xs.mean(axis=0),
                        covs=xs.var(axis=0) + min_cov,
                        covariance_type="diag",
                    )
                )
        if not comps:
            comps = [
                Normal(means=x.mean(axis=0), covs=x.var(axis=0) + min_cov, covariance_type="diag")
            ]
        gmm = GeneralMixtureModel(comps, max_iter=self.max_iter, tol=1e-2)
        try:
            gmm.fit(torch.as_tensor(x, dtype=torch.float64))
        except ValueError as exc:  # "Variances must be positive." from a collapsed component
            if "positive" not in str(exc):
                raise
            return None
        covs = [d.covs.detach().double().numpy() for d in gmm.distributions]
        if not all(np.all(np.isfinite(c)) and np.all(c > 0) for c in covs):
            return None
        return gmm

    def _weighted(self, pts: np.ndarray) -> np.ndarray:
        cols = self._cols()
        return pts[:, cols] * np.asarray(self.weights, dtype=np.float64)[cols]

    def _score_part(self, part, pts: np.ndarray) -> np.ndarray:
        from scipy.special import logsumexp

        params, center, _ = part
        if params is None:
            return np.full(len(pts), np.inf)
        x = self._weighted(pts) - center
        m, c = params["means"], params["covs"]
        diff = x[:, None, :] - m[None]
        log_comp = -0.5 * (
            np.sum(diff * diff / c[None], axis=2) + np.sum(np.log(2 * np.pi * c), axis=1)[None]
        )
        return -logsumexp(log_comp + params["log_priors"][None], axis=1)

    def thresholds(self, actions=None, n: int = 1) -> np.ndarray:
        self._check()
        if not self.per_action_:
            return np.full(n, self.parts_[0][2])
        acts = np.broadcast_to(np.asarray(actions, dtype=np.int64), (n,))
        table = np.array([p[2] for p in self.parts_])
        return np.where(
            (acts >= 0) & (acts < len(table)), table[np.clip(acts, 0, len(table) - 1)], -np.inf
        )


class EnsembleDisagreement(_Measure):
    """How much an ensemble of networks fit on the data disagrees: an uncertainty-aware ``d``.

    For ``d(s, D)`` the members are imitation classifiers (each on a bootstrap
    resample of the episodes) and the score of a state is the spread of their
    action scores: the standard deviation across members of each action's
    logit (centered per member and state, since adding a constant to every
    logit changes nothing), averaged over the actions. It is small where the
    members were taught to agree and grows as they extrapolate away from the
    data. (The mutual information of the predicted *probabilities* does not
    work for this: ReLU networks saturate off the data and agree on a
    confident answer, while near the expert's decision boundaries they
    disagree; on the navigation task it ranked held-out demonstrations
    *above* unvisited states, AUC 0.35, against 0.84 for the logit spread.) For
    ``d_a`` (``per_action=True``) the members are transition regressors of
    ``s_bar' - s_bar`` from ``(s_bar, a)`` and the score is the mean weighted
    L1 distance of the members' predictions to their mean, in the weighted
    units of :class:`WeightedL1` (the disagreement of ``phi_T`` at that
    abstract state and action). A state is near the data when its score is
    below the ``1 - quantile`` quantile of the data's own scores (per action
    for ``d_a``).

    Parameters
    ----------
    weights : array_like
        Per-column factors (see :func:`scaled_weights`); inputs are scaled
        to ``[-1, 1]`` by the bounds of the data's model.
    quantile : float
        Share of the data's own points counted as out of distribution.
    n_members : int
        Networks in the ensemble.
    hidden, epochs, lr : int, int, float
        Each member: one hidden layer, full-batch Adam.
    seed : int

    Examples
    --------
    >>> from factored_reco.data.collection import collect_navigation
    >>> from factored_reco.envs.navigation import NavigationParams, sample_starts
    >>> from factored_reco.experts import NavigationExpert
    >>> data = collect_navigation(NavigationExpert(), n_trajectories=30, seed=0)
    >>> m = data.model
    >>> d = EnsembleDisagreement(scaled_weights(m.weights, m.lows, m.highs), n_members=4,
    ...                          epochs=200).fit_dataset(data)
    >>> fresh = collect_navigation(NavigationExpert(), n_trajectories=10, seed=7).states
    >>> s = sample_starts(NavigationParams(), 500, seed=8)
    >>> unvisited = s[(s[:, 0] < 30) != (s[:, 4] < 30)]    # the half no demonstration of the goal saw
    >>> bool(np.median(d.score(fresh)) < np.median(d.score(unvisited)))
    True
    """

    name = "ensemble"

    def __init__(
        self,
        weights,
        quantile: float = 0.02,
        n_members: int = 5,
        hidden: int = 100,
        epochs: int = 300,
        lr: float = 1e-2,
        seed: int = 0,
    ):
        self.weights = weights
        self.quantile = quantile
        self.n_members = n_members
        self.hidden = hidden
        self.epochs = epochs
        self.lr = lr
        self.seed = seed

    def _check(self) -> None:
        if not hasattr(self, "members_"):
            raise NotFittedError(
                f"this {type(self).__name__} is not fitted yet; call fit_dataset(data) first"
            )

    def fit(self, points, actions=None, n_actions=None):
        raise ConfigError(
            "EnsembleDisagreement learns from actions (or next states) as well as states; "
            "call fit_dataset(data, columns, per_action) instead of fit(points)"
        )

    def fit_dataset(self, data, columns=None, per_action: bool = False):
        if not 0.0 < self.quantile < 1.0:
            raise ConfigError(
                f"EnsembleDisagreement: quantile must be in (0, 1); got {self.quantile}"
            )
        if int(self.n_members) < 2:
            raise ConfigError(f"EnsembleDisagreement: n_members must be >= 2; got {self.n_members}")
        model = data.model
        cols = np.arange(model.n_variables) if columns is None else np.asarray(columns)
        self.columns_ = cols
        self.lows_, self.highs_ = model.lows[cols], model.highs[cols]
        self.n_actions_ = model.n_actions
        self.per_action_ = bool(per_action)
        w = np.asarray(self.weights, dtype=np.float64)
        if len(w) != len(cols):
            raise ConfigError(f"EnsembleDisagreement: {len(cols)} columns but {len(w)} weights")
        s = data.states[:, cols]
        x = self._inputs(s, data.actions)
        rng = np.random.default_rng(int(self.seed))
        episodes = np.unique(data.episode)
        self.members_ = []
        for m in range(int(self.n_members)):
            pick = rng.choice(episodes, size=len(episodes), replace=True)
            idx = np.concatenate([np.flatnonzero(data.episode == e) for e in pick])
            if per_action:
                y = (data.next_states[:, cols] - s) * w
                self.target_scale_ = np.maximum(np.abs(y).std(axis=0), 1e-12)
                net = fit_mlp(
                    x[idx],
                    y[idx] / self.target_scale_,
                    task="regress",
                    hidden=self.hidden,
                    epochs=self.epochs,
                    lr=self.lr,
                    seed=int(self.seed) + m,
                )
            else:
                net = fit_mlp(
                    x[idx],
                    data.actions[idx],
                    task="classify",
                    hidden=self.hidden,
                    epochs=self.epochs,
                    lr=self.lr,
                    seed=int(self.seed) + m,
                    n_outputs=model.n_actions,
                )
            self.members_.append(net)
        train = self._raw_score(s, data.actions)
        if per_action:
            self.thresholds_ = np.array(
                [
                    float(np.quantile(train[data.actions == a], 1.0 - self.quantile))
                    if np.any(data.actions == a)
                    else -np.inf
                    for a in range(model.n_actions)
                ]
            )
        else:
            self.thresholds_ = np.array([float(np.quantile(train, 1.0 - self.quantile))])
        self.n_points_ = len(s)
        self.parts_ = self.members_
        return self

    def _inputs(self, s, actions=None):
        x = scale_to_unit(s, self.lows_, self.highs_)
        if self.per_action_:
            onehot = np.eye(self.n_actions_)[np.asarray(actions, dtype=np.int64)]
            x = np.hstack([x, onehot])
        return x

    def _raw_score(self, s, actions=None) -> np.ndarray:
        x = self._inputs(s, actions)
        outs = np.stack([mlp_forward(m, x) for m in self.members_])  # (M, n, d)
        if self.per_action_:
            pred = outs * self.target_scale_
            return np.abs(pred - pred.mean(axis=0)).sum(axis=2).mean(axis=0)
        centered = outs - outs.mean(axis=2, keepdims=True)
        return centered.std(axis=0).mean(axis=1)

    def score(self, points, actions=None) -> np.ndarray:
        self._check()
        pts = _as_points(points)
        if not self.per_action_:
            return self._raw_score(pts)
        if actions is None:
            raise ConfigError(f"this {type(self).__name__} was fit per action; pass actions=")
        acts = np.broadcast_to(np.asarray(actions, dtype=np.int64), (len(pts),))
        out = self._raw_score(pts, np.clip(acts, 0, self.n_actions_ - 1))
        return np.where((acts >= 0) & (acts < self.n_actions_), out, np.inf)

    def thresholds(self, actions=None, n: int = 1) -> np.ndarray:
        self._check()
        if not self.per_action_:
            return np.full(n, self.thresholds_[0])
        acts = np.broadcast_to(np.asarray(actions, dtype=np.int64), (n,))
        ok = (acts >= 0) & (acts < self.n_actions_)
        return np.where(ok, self.thresholds_[np.clip(acts, 0, self.n_actions_ - 1)], -np.inf)

    @property
    def threshold(self) -> float:
        self._check()
        return float(self.thresholds_[0])


def make_measure(
    name: str, weights, *, threshold: float, quantile: float = 0.02, seed: int = 0, **kwargs
):
    """An out-of-distribution measure by name: ``"l1"``, ``"density"`` or ``"ensemble"``.

    ``threshold`` is the L1 measure's ``zeta``; ``quantile`` the density's and
    the ensemble's.

    Examples
    --------
    >>> type(make_measure("l1", [1.0], threshold=2.0)).__name__
    'WeightedL1'
    >>> make_measure("cosine", [1.0], threshold=2.0)
    Traceback (most recent call last):
    ...
    factored_reco.exceptions.ConfigError: unknown distance 'cosine' (allowed: l1, density, ensemble)
    """
    if name == "l1":
        return WeightedL1(weights, threshold)
    if name == "density":
        return DensityScore(weights, quantile=quantile, seed=seed, **kwargs)
    if name == "ensemble":
        return EnsembleDisagreement(weights, quantile=quantile, seed=seed, **kwargs)
    raise ConfigError(f"unknown distance {name!r} (allowed: {', '.join(MEASURES)})")
