"""The numbers of the failure semantics on two gymnasium tasks nobody wrote a model for.

Run from the repository root::

    .venv/bin/python scripts/failure_numbers.py [--trials T] [--episodes E]

1. CliffWalking-v1 (a ``P`` table; the cliff costs -100 and teleports to the
   start without ending the episode), declared by ``[failure] reward_below =
   -50``: the consistency check of each abstraction on expert data with
   exploration, then the tabular experiment from uniform starts
   (``frac_episodes_failed``, ``failures_per_episode``, requests per agent).
2. Blackjack-v1 (no ``P`` table: rolled out with ``env.step``), declared by
   ``[failure] end_reward_below = 0`` (a loss): the check of the abstraction
   that keeps the player's hand, the expert's failure rate against its loss
   rate, and the requests of imitation and Safe Dynamic RECO in test episodes
   from the environment's reset, the expert answering every request.

Everything is seeded; the output is Markdown.
"""

from __future__ import annotations

import argparse
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

CLIFF = """\
[model]
name = "cliff"
description = "gymnasium CliffWalking-v1: the cliff costs -100 and sends the agent back to the start"
env = "CliffWalking-v1"
grid = ["row", "col"]

[variables]
row = { size = 4 }
col = { size = 12 }

[actions]
names = ["up", "right", "down", "left"]

[failure]
reward_below = -50                     # the cliff (-100); a step costs -1

[dbn]
reward = ["row", "col"]
terminal = []                          # only the goal ends an episode
failure = ["row", "col"]               # the cliff: the bottom row between start and goal

[dbn.default]
row = ["row", "col"]                   # the cliff's teleport moves both
col = ["row", "col"]

[dbn.ends.down]
terminal = ["row", "col"]              # the goal is entered from above

[abstractions]
row = ["row"]
col = ["col"]
"""

BLACKJACK = """\
[model]
name = "blackjack"
description = "gymnasium Blackjack-v1: the player's sum, the dealer's showing card, a usable ace"
env = "Blackjack-v1"

[variables]
player = { size = 32 }
dealer = { size = 11 }
ace = { size = 2 }

[actions]
names = ["stick", "hit"]

[failure]
end_reward_below = 0                   # a loss (-1); a draw (0) and a win (+1) are not failures

[dbn]
reward = ["player", "dealer", "ace"]
terminal = ["player", "dealer", "ace"]

[dbn.default]
player = ["player"]
dealer = ["dealer"]
ace = ["ace"]

[dbn.action.hit]                       # the card drawn: the new sum depends on the hand only
player = ["player", "ace"]
ace = ["player", "ace"]

[dbn.ends.hit]                         # a hit ends the episode only by busting: the hand decides
reward = ["player", "ace"]
terminal = ["player", "ace"]
failure = ["player", "ace"]

[abstractions]
hand = ["player", "ace"]
sum = ["player"]
"""


def basic_strategy(state) -> int:
    """Hit or stick by the usual basic strategy (no doubling or splitting): 0 stick, 1 hit."""
    player, dealer, ace = (int(v) for v in state)
    if ace:
        return 0 if player >= 19 or (player == 18 and 2 <= dealer <= 8) else 1
    if player >= 17:
        return 0
    if player >= 13:
        return 0 if 2 <= dealer <= 6 else 1
    if player == 12:
        return 0 if 4 <= dealer <= 6 else 1
    return 1


def blackjack_episodes(model, n, seed, act, supervisor=None):
    """``n`` episodes of Blackjack-v1 by ``env.step``; ``act(state)`` may return REQUEST.

    Returns the Dataset of every step and, per episode, (reward, requests, failures).
    """
    import gymnasium as gym

    from factored_reco import REQUEST, Dataset
    from factored_reco.data.failures import label_failures

    env = gym.make("Blackjack-v1")
    rows = {k: [] for k in ("s", "a", "s2", "r", "t", "e")}
    per_episode = []
    rule = model.failure
    for e in range(n):
        obs, _ = env.reset(seed=seed + e)
        s = np.array(obs, dtype=np.int64)
        total, requests, fails = 0.0, 0, 0
        while True:
            a = int(act(s))
            if a == REQUEST:
                requests += 1
                a = int(supervisor(s))
            obs, r, term, trunc, _ = env.step(a)
            s2 = np.array(obs, dtype=np.int64)
            for k, v in zip(rows, (s, a, s2, float(r), bool(term), e)):
                rows[k].append(v)
            total += float(r)
            fails += int(rule.flags(np.array([float(r)]), np.array([bool(term)]))[0])
            s = s2
            if term or trunc:
                break
        per_episode.append((total, requests, fails))
    env.close()
    data = Dataset(
        model,
        np.array(rows["s"]).reshape(-1, 3),
        rows["a"],
        np.array(rows["s2"]).reshape(-1, 3),
        rows["r"],
        rows["t"],
        rows["e"],
        source=f"<Blackjack-v1 {n} episodes>",
    )
    return label_failures(data), np.array(per_episode)


def cliff_numbers(trials: int, episodes: int, folder: Path) -> None:
    from factored_reco import load_model
    from factored_reco.consistency import check_consistency
    from factored_reco.data.collection import collect
    from factored_reco.experiments.tabular import TabularConfig, run

    path = folder / "cliff.toml"
    path.write_text(CLIFF)
    model = load_model(path)
    data = collect(model, 30, seed=0, start="uniform", epsilon=0.2)
    report = check_consistency(model, data, warn=False)
    print("## CliffWalking-v1 (`[failure] reward_below = -50`)\n")
    print(
        f"Check on 30 uniform-start expert trajectories with epsilon 0.2 ({len(data)} "
        f"transitions, {int(data.failed.sum())} failure steps, none ending an episode: "
        f"{int(data.terminated[data.failed].sum())}):\n"
    )
    print("| abstraction | consistent | failure-consistent | safe | failure violations |")
    print("|---|---|---|---|---|")
    for c in report:
        kinds = sorted({v.test for v in c.terminal_violations})
        print(
            f"| `{c.name}` | {c.consistent} | {c.terminal_consistent} | {c.safe} | "
            f"{len(c.terminal_violations)} ({', '.join(kinds) or '-'}) |"
        )
    agents = ("expert", "imitation", "reco_row", "reco_col", "reco_dynamic", "reco_safe")
    cfg = TabularConfig(
        model=str(path),
        trajectories=(5, 20, 50),
        trials=trials,
        episodes=episodes,
        start="uniform",
        agents=agents,
        trials_per_task=trials,
    )
    t0 = time.perf_counter()
    rows = run(cfg, progress=False)
    took = time.perf_counter() - t0
    print(
        f"\nTabular experiment, uniform starts, {trials} trials x {episodes} episodes "
        f"({took:.0f} s):\n"
    )
    print(
        "| agent | n | % episodes failed | failure steps / episode | % episodes with a request | "
        "mean reward |"
    )
    print("|---|---:|---:|---:|---:|---:|")
    for n in cfg.trajectories:
        for a in agents:
            g = [r for r in rows if r["agent"] == a and r["n_trajectories"] == n]
            print(
                f"| {a} | {n} | {100 * np.mean([r['frac_episodes_failed'] for r in g]):.1f} | "
                f"{np.mean([r['failures_per_episode'] for r in g]):.2f} | "
                f"{100 * np.mean([r['frac_episodes_with_request'] for r in g]):.1f} | "
                f"{np.mean([r['mean_reward'] for r in g]):.1f} |"
            )


def blackjack_numbers(trials: int, episodes: int, folder: Path) -> None:
    from factored_reco import ImitationPolicy, RecoAgent, load_model
    from factored_reco.consistency import check_consistency

    path = folder / "blackjack.toml"
    path.write_text(BLACKJACK)
    model = load_model(path)
    print("\n## Blackjack-v1 (`[failure] end_reward_below = 0`)\n")
    data, per = blackjack_episodes(model, 2000, 0, basic_strategy)
    report = check_consistency(model, data, warn=False)
    loss = float(np.mean(per[:, 0] < 0))
    print(
        f"Check on 2000 expert episodes ({len(data)} transitions, {int(data.failed.sum())} "
        f"failure steps); the expert loses {100 * loss:.1f}% of its episodes, and its "
        f"frac_episodes_failed is {100 * np.mean(per[:, 2] > 0):.1f}%:\n"
    )
    print(
        "| abstraction | relevant | consistent | failure tests | failure-consistent | safe | "
        "failure violations |"
    )
    print("|---|---|---|---:|---|---|---|")
    for c in report:
        kinds = sorted({v.test for v in c.terminal_violations})
        print(
            f"| `{c.name}` | {', '.join(c.relevant_actions)} | {c.consistent} | "
            f"{c.terminal_tests} | {c.terminal_consistent} | {c.safe} | "
            f"{len(c.terminal_violations)} ({', '.join(kinds) or '-'}) |"
        )
    print(
        f"\nTest episodes from the environment's reset, {trials} trials of {episodes} "
        "episodes, the expert answering every request:\n"
    )
    print(
        "| n (expert episodes) | agent | % episodes with a request | % episodes failed "
        "| loss rate | mean reward |"
    )
    print("|---:|---|---:|---:|---:|---:|")
    for n in (50, 200, 1000):
        res = {"expert": [], "imitation": [], "reco_safe": []}
        for trial in range(trials):
            seed = 10_000 * (trial + 1)
            train, _ = blackjack_episodes(model, n, seed, basic_strategy)
            imitation = ImitationPolicy(greedy=True).fit(train)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                safe = RecoAgent(model, train, abstractions="safe", greedy=True)
            test = 10**6 + 1000 * trial
            for name, agent in (
                ("expert", None),
                ("imitation", imitation),
                ("reco_safe", safe),
            ):
                act = basic_strategy if agent is None else agent.act
                _, p = blackjack_episodes(model, episodes, test, act, basic_strategy)
                res[name].append(
                    (
                        np.mean(p[:, 1] > 0),
                        np.mean(p[:, 2] > 0),
                        np.mean(p[:, 0] < 0),
                        p[:, 0].mean(),
                    )
                )
            if trial == 0:
                safe_names = [c for c, chk in safe.checks_.items() if chk.safe]
        for name, vals in res.items():
            v = np.array(vals)
            print(
                f"| {n} | {name} | {100 * v[:, 0].mean():.1f} | {100 * v[:, 1].mean():.1f} | "
                f"{100 * v[:, 2].mean():.1f} | {v[:, 3].mean():.3f} |"
            )
        print(f"| {n} | (safe abstractions, trial 0) | {', '.join(safe_names) or 'none'} | | | |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--episodes", type=int, default=100)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        cliff_numbers(args.trials, args.episodes, Path(tmp))
        blackjack_numbers(args.trials, args.episodes, Path(tmp))


if __name__ == "__main__":
    main()
