"""Failure consistency: the homogeneity test of the failure rate of ``(s_bar, a)`` across contexts.

An abstraction is failure-consistent when, under every relevant action, the
failure node's declared parents are kept and the failure outcome of no
``(s_bar, a)`` changes with the dropped variables (SPEC.md, "Episode ends and
failures"). In a stochastic task this is a test: the same family rules as the
transition tests (Holm's adjustment at ``alpha``, ``min_count``), a family of
its own. Here a card game drawn from known probabilities: a ``hit`` adds 0, 1
or 2 to the hand whatever the dealer shows, and busts with a probability that
depends on the hand only (the abstraction keeping the hand is safe although
failures occur) or also on the dealer (it is not). The false-positive rate is
measured over seeds (it must stay near ``alpha``), and the power reported.
"""

from __future__ import annotations

import numpy as np
import pytest

from factored_reco import Dataset, FactoredModel
from factored_reco.consistency import check_abstractions, check_consistency

CARDS = {
    "model": {"name": "cards"},
    "variables": {"hand": {"size": 6}, "dealer": {"size": 3}},
    "actions": {"names": ["hit", "stick"]},
    "failure": {"end_reward_below": 0.0},
    "dbn": {
        "reward": ["hand", "dealer"],
        "terminal": ["hand", "dealer"],
        "default": {"hand": ["hand"], "dealer": ["dealer"]},
        "ends": {"hit": {"failure": ["hand"]}},
    },
    "abstractions": {"hand": ["hand"]},
}


def _cards(n_episodes: int, seed: int, dealer_effect: float) -> Dataset:
    """Episodes of the card game: hit until the hand is 4 or more, then stick; busts end with -1."""
    model = FactoredModel.from_dict(CARDS)
    rng = np.random.default_rng(seed)
    rows = {k: [] for k in ("s", "a", "s2", "r", "t", "e")}
    for e in range(n_episodes):
        hand, dealer = int(rng.integers(0, 3)), int(rng.integers(0, 3))
        for _ in range(20):
            if hand >= 4:
                win = rng.random() < 0.5
                rows_add = ([hand, dealer], 1, [hand, dealer], 1.0 if win else -1.0, True)
                for k, v in zip(("s", "a", "s2", "r", "t"), rows_add):
                    rows[k].append(v)
                rows["e"].append(e)
                break
            p_bust = 0.1 + 0.1 * hand + (dealer_effect if dealer == 2 else 0.0)
            bust = rng.random() < p_bust
            nxt = min(hand + int(rng.integers(0, 3)), 5)
            r, t = (-1.0, True) if bust else (0.0, False)
            for k, v in zip(("s", "a", "s2", "r", "t"), ([hand, dealer], 0, [nxt, dealer], r, t)):
                rows[k].append(v)
            rows["e"].append(e)
            if bust:
                break
            hand = nxt
    return Dataset(model, rows["s"], rows["a"], rows["s2"], rows["r"], rows["t"], rows["e"])


def _failure_findings(data: Dataset, seed: int) -> list:
    check = check_abstractions(data.model, data, ["hand"], seed=seed)["hand"]
    return [v for v in check.terminal_violations if not v.structural]


def test_equal_failure_rates_in_every_context_are_safe():
    """Busting depends on the hand only: `hand` is safe although a third of the episodes fail."""
    data = _cards(400, seed=0, dealer_effect=0.0)
    report = check_consistency(data.model, data, ["hand"], warn=False)
    chk = report["hand"]
    assert chk.failing_transitions > 50
    assert chk.terminal_tests > 0 and chk.safe
    assert report.to_dict()["abstractions"]["hand"]["verdict"] == "safe"
    assert report.to_dict()["failures"]["source"] == "rule"


def test_a_failure_rate_that_changes_with_a_dropped_variable_is_unsafe():
    """Busting depends on the dealer too: the failure test names it, with its evidence rows."""
    data = _cards(400, seed=0, dealer_effect=0.35)
    chk = check_consistency(data.model, data, ["hand"], warn=False)["hand"]
    found = [v for v in chk.terminal_violations if not v.structural]
    assert chk.consistent and not chk.safe and chk.verdict == "unsafe ends"
    assert found and found[0].parents_outside == ("dealer",)
    assert found[0].test in ("chi2", "monte-carlo") and found[0].adjusted_p_value <= 0.01
    d = found[0].to_dict()
    assert d["kind"] == "empirical" and d["evidence"][0]["reward"] == -1.0


def _rates(seeds, dealer_effect: float) -> float:
    """Share of seeds whose data (300 episodes) shows a failure violation of ``hand``."""
    return float(
        np.mean([bool(_failure_findings(_cards(300, s, dealer_effect), s)) for s in seeds])
    )


def test_false_positives_and_power_over_seeds():
    """Over 12 seeds: no more than 1 false positive at alpha = 0.01; power at least 0.9."""
    seeds = range(100, 112)
    false_positive = _rates(seeds, dealer_effect=0.0)
    power = _rates(seeds, dealer_effect=0.35)
    # P(two or more of 12 at a family-wise rate of 0.01) < 0.006
    assert false_positive <= 1 / 12
    assert power >= 0.9


@pytest.mark.slow
def test_false_positive_rate_and_power_over_many_seeds():
    """Over 100 seeds the false-positive rate stays within the binomial bound of alpha = 0.01.

    The power is reported at two effects (the bust probability at one dealer
    card raised by 0.15 and by 0.35).
    """
    seeds = range(1000, 1100)
    false_positive = _rates(seeds, dealer_effect=0.0)
    weak, strong = _rates(seeds, dealer_effect=0.15), _rates(seeds, dealer_effect=0.35)
    # P(X >= 5 | n = 100, p = 0.01) < 0.004
    assert false_positive <= 0.04
    assert strong >= 0.95 and weak > false_positive
    print(
        f"false-positive rate {false_positive:.2f}; power {weak:.2f} (effect 0.15), "
        f"{strong:.2f} (effect 0.35) over 100 seeds"
    )
