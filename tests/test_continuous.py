"""Continuous RECO: distances against brute force, Definition 6 on constructed cases, PPO, Definition 7, persistence."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from factored_reco import Dataset, NavigationExpert, load_model
from factored_reco.continuous.agent import (
    FALLBACK,
    IMITATION,
    RECOVERY,
    ContinuousImitationAgent,
    ContinuousReco,
)
from factored_reco.continuous.distances import DensityScore, WeightedL1, make_measure
from factored_reco.continuous.imitation import ContinuousImitation
from factored_reco.continuous.recovery import PPORecovery
from factored_reco.continuous.simulator import RecoveryEnv, RecoverySimulator, make_recovery_vec_env
from factored_reco.continuous.transition import AbstractTransition
from factored_reco.data.collection import collect_navigation
from factored_reco.envs.navigation import ACTIONS, DIRECTIONS, NavigationParams, sample_starts
from factored_reco.exceptions import ConfigError, NotFittedError, PersistenceError

N, S, W, E = (ACTIONS.index(a) for a in ("north", "south", "west", "east"))
ABS = ["x", "y", "dx", "dy"]


@pytest.fixture(scope="module")
def model():
    return load_model("navigation")


@pytest.fixture(scope="module")
def demos():
    """40 expert demonstrations from the goal's half, seed 0."""
    return collect_navigation(NavigationExpert(), 40, seed=0)


# ------------------------------------------------------------------ distances


def brute_l1(points, data, w):
    return (
        np.min(np.abs(points[:, None, :] - data[None, :, :]) @ w, axis=1)
        if len(data)
        else np.full(len(points), np.inf)
    )


def test_weighted_l1_equals_brute_force(model, rng):
    data = rng.uniform(model.lows, model.highs, size=(300, 6))
    q = rng.uniform(model.lows, model.highs, size=(200, 6))
    d = WeightedL1(model.weights, threshold=10.0).fit(data)
    ref = brute_l1(q, data, model.weights)
    np.testing.assert_allclose(d.score(q), ref, rtol=1e-12)
    np.testing.assert_array_equal(d.near(q), ref < 10.0)
    np.testing.assert_array_equal(d.score(data), np.zeros(len(data)))


def test_per_action_distance_equals_brute_force(model, rng):
    w = model.weights[:4]
    pts = rng.uniform(model.lows[:4], model.highs[:4], size=(250, 4))
    acts = rng.integers(0, 3, size=250)  # action 3 never taken
    q = rng.uniform(model.lows[:4], model.highs[:4], size=(120, 4))
    qa = rng.integers(0, 4, size=120)
    d = WeightedL1(w, threshold=6.0).fit(pts, actions=acts, n_actions=4)
    ref = np.array([brute_l1(q[i : i + 1], pts[acts == qa[i]], w)[0] for i in range(len(q))])
    np.testing.assert_allclose(d.score(q, qa), ref, rtol=1e-12)
    assert np.all(np.isinf(d.score(q[qa == 3], qa[qa == 3])))
    np.testing.assert_array_equal(d.near(q, qa), ref < 6.0)
    with pytest.raises(ConfigError, match="pass actions="):
        d.score(q)


def test_density_score_is_the_pomegranate_log_likelihood(model, demos):
    import torch

    d = DensityScore(model.weights, quantile=0.05, seed=0).fit(demos.states)
    params, center, thr = d.parts_[0]
    q = sample_starts(NavigationParams(), 300, seed=1)
    ref = -params["mixture"].log_probability(torch.as_tensor(q * model.weights - center)).numpy()
    np.testing.assert_allclose(d.score(q), ref, rtol=1e-5, atol=1e-5)
    # the threshold rejects about the quantile of the data itself
    assert abs(np.mean(~d.near(demos.states)) - 0.05) < 0.02
    # a state with the goal of another half, far from that goal's demonstrations, is out of distribution
    s = demos.states[:1].copy()
    s[0, 4:] = [45.0, 12.0] if s[0, 4] < 30 else [15.0, 48.0]
    assert not d.near(s)[0]
    assert d.score(demos.states[:1])[0] < d.score(s)[0]


def test_density_score_is_deterministic(model, demos):
    a = DensityScore(model.weights, seed=3).fit(demos.states)
    b = DensityScore(model.weights, seed=3).fit(demos.states)
    q = sample_starts(NavigationParams(), 50, seed=2)
    np.testing.assert_array_equal(a.score(q), b.score(q))


def test_density_fit_survives_a_collapsing_component(model, monkeypatch):
    """pomegranate 1.x has no variance floor in EM: on the navigation experiment's data of 25
    trajectories, trial 3, one action's mixture collapsed ("Variances must be positive") and
    the experiment stopped. The fit now retries with one component fewer."""
    from pomegranate.gmm import GeneralMixtureModel

    data = collect_navigation(
        NavigationExpert(),
        25,
        np.random.default_rng(np.random.SeedSequence(0, spawn_key=(25, 3, 0))),
        "goal_half",
        model,
    )
    sizes, fit = [], GeneralMixtureModel.fit

    def spy(self, X, *args, **kwargs):
        sizes.append(len(self.distributions))
        return fit(self, X, *args, **kwargs)

    monkeypatch.setattr(GeneralMixtureModel, "fit", spy)
    cols = [model.variable_index(v) for v in ABS]
    d = DensityScore(model.weights[cols], seed=1065850485).fit_dataset(data, cols, per_action=True)
    assert len(sizes) > 4  # four actions, one mixture each, and at least one retry
    for params, _, thr in d.parts_:
        assert np.all(params["covs"] > 0) and np.isfinite(thr)
    again = DensityScore(model.weights[cols], seed=1065850485).fit_dataset(
        data, cols, per_action=True
    )
    q = data.states[:20, cols]
    np.testing.assert_array_equal(d.score(q, data.actions[:20]), again.score(q, data.actions[:20]))


def test_measures_by_name_and_errors(model):
    assert isinstance(make_measure("l1", model.weights, threshold=1.0), WeightedL1)
    assert isinstance(make_measure("density", model.weights, threshold=1.0), DensityScore)
    with pytest.raises(
        ConfigError, match=r"unknown distance 'knn' \(allowed: l1, density, ensemble\)"
    ):
        make_measure("knn", model.weights, threshold=1.0)
    with pytest.raises(NotFittedError, match="not fitted yet"):
        WeightedL1(model.weights).score(np.zeros((1, 6)))
    with pytest.raises(ConfigError, match="3 columns but 6 weights"):
        WeightedL1(model.weights).fit(np.zeros((4, 3)))


# ------------------------------------------------------------------ learners


def test_imitation_learns_the_expert_and_round_trips(demos, tmp_path):
    pi = ContinuousImitation(epochs=600, seed=0).fit(demos)
    assert np.mean(pi.act_batch(demos.states) == demos.actions) > 0.9
    pi.save(tmp_path / "pi.npz")
    back = ContinuousImitation.load(tmp_path / "pi.npz")
    np.testing.assert_array_equal(back.logits(demos.states), pi.logits(demos.states))
    again = ContinuousImitation(epochs=600, seed=0).fit(demos)
    np.testing.assert_array_equal(
        again.weights_["w1"], pi.weights_["w1"]
    )  # same seed, same network
    with pytest.raises(NotFittedError, match="call fit"):
        ContinuousImitation().act_batch(demos.states)
    with pytest.raises(PersistenceError, match="no such file"):
        ContinuousImitation.load(tmp_path / "missing.npz")


def test_transition_model_learns_the_abstract_dynamics(demos, rng):
    """The true motion is v' = 0.5 v + 2 dir(a), p' = p + v': phi_T must predict it off the data too."""
    phi = AbstractTransition("xyv", seed=0).fit(demos)
    assert phi.variables_ == tuple(ABS)
    s = demos.states[:, :4]
    err = np.abs(phi.predict(s, demos.actions) - demos.next_states[:, :4])
    assert np.median(err) < 0.3
    q = sample_starts(NavigationParams(), 200, seed=4)[:, :4]
    q[:, 2:] = rng.uniform(-3.0, 3.0, size=(200, 2))
    a = rng.integers(4, size=200)
    v = 0.5 * q[:, 2:] + 2.0 * DIRECTIONS[a]
    truth = np.hstack([q[:, :2] + v, v])
    assert np.median(np.abs(phi.predict(q, a) - truth)) < 1.0
    full = np.hstack([q, np.tile([15.0, 48.0], (200, 1))])
    stepped = phi.step(full, a)
    np.testing.assert_array_equal(stepped[:, 4:], full[:, 4:])  # only the abstract variables move


# ------------------------------------------------------------------ simulator (Definition 6)


class ExactMotion:
    """The navigation motion without walls: a transition model with known outputs for constructed cases."""

    def predict(self, abstract_states, actions):
        s = np.asarray(abstract_states, dtype=np.float64)
        v = 0.5 * s[:, 2:4] + 2.0 * DIRECTIONS[np.asarray(actions)]
        return np.hstack([s[:, :2] + v, v])


@pytest.fixture(scope="module")
def tiny(model):
    """D: two eastward moves at y = 10 towards goal (45, 12), and one north move at x = 30, y = 40."""
    g = [45.0, 12.0]
    s = np.array(
        [[10.0, 10.0, 0.0, 0.0, *g], [12.0, 10.0, 2.0, 0.0, *g], [30.0, 40.0, 0.0, 0.0, *g]]
    )
    nxt = np.array(
        [[12.0, 10.0, 2.0, 0.0, *g], [15.0, 10.0, 3.0, 0.0, *g], [30.0, 42.0, 0.0, 2.0, *g]]
    )
    data = Dataset(model, s, [E, E, N], nxt)
    return RecoverySimulator.from_data(
        data, "xyv", ExactMotion(), zeta_d=10.0, zeta_mu=6.0, max_steps=3
    )


def test_reward_one_when_the_next_state_is_near_the_data(tiny):
    # from (30, 40) going north ends at (30, 42): distance 2 + 0.2 to (30, 42, 0, 2)'s source (30, 40, 0, 0)
    nxt, r, done = tiny.step([[30.0, 40.0, 0.0, 0.0, 45.0, 12.0]], [N])
    assert r.tolist() == [1.0] and done.tolist() == [True]
    np.testing.assert_allclose(nxt[0], [30.0, 42.0, 0.0, 2.0, 45.0, 12.0])


def test_reward_zero_for_a_supported_move_away_from_the_data(tiny):
    # (30, 30) is 10 from (30, 40) in x + y: not near D (needs < 10); moving north to (30, 32) is 8 away -> +1
    _, r, _ = tiny.step([[30.0, 30.0, 0.0, 0.0, 45.0, 12.0]], [N])
    assert r.tolist() == [1.0]
    # (30, 25) -> (30, 27): 13 from (30, 40) and 18 + 0.2 from (12, 10) -> not near; north was taken at
    # (30, 40), which is 15 away in the abstract space -> unsupported -> -1
    _, r, done = tiny.step([[30.0, 25.0, 0.0, 0.0, 45.0, 12.0]], [N])
    assert r.tolist() == [-1.0] and done.tolist() == [True]
    # (30, 36) moving west: next (28, 36) is 2 + 4 + 0.2 = 6.2 from (30, 40, 0, 0)... near D -> +1;
    # the same move with another goal is far from D (goal weight 10) but north from (30, 36) is supported
    other = [15.0, 48.0]
    _, r, done = tiny.step([[30.0, 36.0, 0.0, 0.0, *other]], [N])
    assert r.tolist() == [0.0] and done.tolist() == [False]
    _, r, _ = tiny.step([[30.0, 36.0, 0.0, 0.0, *other]], [S])  # south was never taken
    assert r.tolist() == [-1.0]


def test_support_uses_the_state_before_the_move(tiny):
    """d_a is measured at (s_bar_t, a_t): east was taken at (10, 10, 0, 0) and (12, 10, 2, 0)."""
    other = [15.0, 48.0]  # another goal: the next states are far from D whatever they are
    s = np.array(
        [
            [15.0, 11.0, 2.0, 0.0, *other],
            [17.0, 12.0, 2.0, 0.0, *other],
            [15.0, 11.0, 2.0, 0.0, *other],
        ]
    )
    nxt, r, _ = tiny.step(s, [E, E, N])
    # 3 + 1 = 4 < 6 from (12, 10, 2, 0): supported; 5 + 2 = 7: not; north was taken only at (30, 40)
    assert r.tolist() == [0.0, -1.0, -1.0]
    np.testing.assert_allclose(nxt[0], [18.0, 11.0, 3.0, 0.0, *other])


def test_starts_keep_the_data_context_and_resample_the_abstraction(tiny):
    s = tiny.sample_starts(4000, seed=0)
    assert np.all(s[:, 4:] == [45.0, 12.0])
    lo, hi = tiny.lows[:4], tiny.highs[:4]
    assert np.all((s[:, :4] >= lo) & (s[:, :4] <= hi))
    assert np.all(
        np.abs(s[:, :4].mean(axis=0) - (lo + hi) / 2) < 0.05 * (hi - lo)
    )  # uniform within bounds


def test_recovery_env_step_limit_and_check_env(tiny):
    env = RecoveryEnv(tiny)
    check_env(env, skip_render_check=True)
    other = [15.0, 48.0]
    obs, info = env.reset(seed=0, options={"state": [30.0, 36.0, 0.0, 0.0, *other]})
    np.testing.assert_allclose(info["state"][:2], [30.0, 36.0])
    _, r, term, trunc, _ = env.step(N)  # supported, far from D (other goal): reward 0
    assert (r, term, trunc) == (0.0, False, False)
    _, r, term, _, _ = env.step(N)  # from (30, 38): north was taken 2.2 away -> still supported
    assert (r, term) == (0.0, False)
    _, r, term, trunc, _ = env.step(N)  # the third step reaches max_steps = 3
    assert (r, term, trunc) == (tiny.timeout_reward, True, False)


def test_vec_env_matches_the_simulator(tiny):
    venv = make_recovery_vec_env(tiny, n_envs=5, seed=0)
    obs = venv.reset()
    assert obs.shape == (5, 6) and obs.dtype == np.float32 and np.all(np.abs(obs) <= 1.0)
    states = venv._states.copy()
    acts = np.array([N, S, W, E, N])
    obs2, r, done, infos = venv.step(acts)
    nxt, r_ref, done_ref = tiny.step(states, acts)
    np.testing.assert_array_equal(r, r_ref.astype(np.float32))
    np.testing.assert_array_equal(done, done_ref)
    for i in range(5):
        if done[i]:
            np.testing.assert_allclose(
                infos[i]["terminal_observation"], tiny.observe(nxt[i : i + 1])[0]
            )
        else:
            np.testing.assert_allclose(obs2[i], tiny.observe(nxt[i : i + 1])[0])
    # step limit (3): a never-ending supported loop is cut with the timeout reward
    venv._states[:] = [30.0, 36.0, 0.0, 0.0, 15.0, 48.0]
    venv._t[:] = 2
    _, r, done, infos = venv.step(np.full(5, N))
    assert np.all(done) and np.all(r == tiny.timeout_reward)


# ------------------------------------------------------------------ PPO and the RECO policy (Definition 7)


@pytest.fixture(scope="module")
def fitted(model, demos):
    return ContinuousReco(
        model,
        zeta_d=10.0,
        zeta_mu=6.0,
        scale="raw",
        ppo_timesteps=2048,
        imitation_epochs=300,
        transition_epochs=300,
        seed=0,
    ).fit(demos)


def test_reco_decision_rule(fitted):
    s = sample_starts(NavigationParams(), 400, seed=9, start="anywhere")
    actions, sources = fitted.decide_batch(s)
    near = fitted.data_measure_.near(s)
    rec = fitted.recovery_.recoverable(s)
    np.testing.assert_array_equal(sources == IMITATION, near)
    np.testing.assert_array_equal(sources == RECOVERY, ~near & rec)
    np.testing.assert_array_equal(sources == FALLBACK, ~near & ~rec)
    pi_d = fitted.imitation_.act_batch(s)
    pi_o = fitted.recovery_.act_batch(s)
    np.testing.assert_array_equal(actions, np.where(sources == RECOVERY, pi_o, pi_d))
    assert fitted.act(s[0]) == actions[0]
    assert fitted.explain(fitted.data_states_[0]).startswith("imitation (d(s, D) = 0 < zeta_D = 10")


def test_recoverable_is_a_positive_value(fitted):
    s = sample_starts(NavigationParams(), 200, seed=10, start="anywhere")
    np.testing.assert_array_equal(fitted.recovery_.recoverable(s), fitted.recovery_.value(s) > 0)


def test_saved_agent_acts_the_same(fitted, tmp_path):
    path = fitted.save(tmp_path / "agent.npz")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["agent.npz"]
    back = ContinuousReco.load(path)
    s = sample_starts(NavigationParams(), 300, seed=12, start="anywhere")
    a1, s1 = fitted.decide_batch(s)
    a2, s2 = back.decide_batch(s)
    np.testing.assert_array_equal(a1, a2)
    np.testing.assert_array_equal(s1, s2)
    np.testing.assert_allclose(back.recovery_.value(s), fitted.recovery_.value(s), rtol=1e-6)
    assert back.thresholds_["zeta_d"] == 10.0 and back.thresholds_["zeta_mu"] == {"xyv": 6.0}
    with pytest.raises(PersistenceError, match="is a folder"):
        ContinuousReco.load(tmp_path)


def test_ppo_is_deterministic_under_a_seed(tiny):
    a = PPORecovery(total_timesteps=1024, n_envs=4, n_steps=64, batch_size=64, seed=5).fit(tiny)
    b = PPORecovery(total_timesteps=1024, n_envs=4, n_steps=64, batch_size=64, seed=5).fit(tiny)
    s = tiny.sample_starts(100, seed=1)
    np.testing.assert_array_equal(a.value(s), b.value(s))
    np.testing.assert_array_equal(a.act_batch(s), b.act_batch(s))


def test_density_reco_and_errors(model, demos):
    agent = ContinuousReco(
        model,
        distance="density",
        ppo_timesteps=1024,
        imitation_epochs=100,
        transition_epochs=100,
        seed=0,
    ).fit(demos)
    _, src = agent.decide_batch(demos.states)
    assert np.mean(src == IMITATION) > 0.9  # the data's own states are in distribution
    assert "-log p(s)" in agent.explain(demos.states[0])
    with pytest.raises(
        ConfigError, match=r"unknown distance 'cos' \(allowed: l1, density, ensemble\)"
    ):
        ContinuousReco(model, distance="cos")
    with pytest.raises(NotFittedError, match="call fit"):
        ContinuousReco(model).act_batch(demos.states)
    with pytest.raises(NotFittedError, match="call fit"):
        ContinuousImitationAgent().act_batch(demos.states)
    taxi = load_model("taxi")
    with pytest.raises(ConfigError, match="needs one abstraction; the model declares 3"):
        ContinuousReco(taxi)
