"""``terminal = "always"``: an action that always ends the episode, parsed, checked and honoured.

Such an action (a card game's stick, a submit) is never recovery-relevant:
the recovery MDP treats it as a move to the sink, Factored Batch RL ends the
episode on it whatever the data says, and the consistency check leaves it out
of the relevant actions and reports data in which it did not end.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from factored_reco import Dataset, FactoredBatchRL, FactoredModel, RecoveryMDP, load_model
from factored_reco.cli import main
from factored_reco.consistency import check_consistency
from factored_reco.exceptions import ModelFileError
from factored_reco.model.space import FactoredSpace


def _doc(jump_terminal="always", top_terminal=None, **ends):
    doc = {
        "model": {"name": "line"},
        "variables": {"x": {"size": 4}, "y": {"size": 2}},
        "actions": {"names": ["left", "right", "jump"]},
        "dbn": {
            "default": {"x": ["x"], "y": ["y"]},
            "ends": {"jump": {"terminal": jump_terminal, **ends}},
        },
        "abstractions": {"x": ["x"]},
    }
    if top_terminal is not None:
        doc["dbn"]["terminal"] = top_terminal
    return doc


LINE = FactoredModel.from_dict(_doc())
# the same model without the declaration: jump's end then depends on every variable
PLAIN = FactoredModel.from_dict(
    {**_doc(), "dbn": {"default": {"x": ["x"], "y": ["y"]}}}, source="<plain>"
)

# expert data: jump from x = 3 lands on x = 0 and ends; right moves along the line
STATES = [[3, 0], [0, 1], [1, 1]]
ACTIONS = [2, 1, 1]
NEXT = [[0, 0], [1, 1], [2, 1]]
TERMINATED = [True, False, False]


def _data(model, terminated=TERMINATED):
    return Dataset(
        model,
        states=STATES,
        actions=ACTIONS,
        next_states=NEXT,
        rewards=[5.0, -1.0, -1.0],
        terminated=terminated,
    )


def _brute_force_values(model, data, variables, gamma, ends=()):
    """Definition 1 state by state, dense value iteration; ``ends``: actions that move to z."""
    space = FactoredSpace(model.sizes)
    S = space.n
    states = space.decode(np.arange(S))
    cols = [model.variable_index(v) for v in variables]
    in_sd = np.zeros(S, dtype=bool)
    in_sd[space.encode(data.states)] = True
    counts: dict = {}
    for s, a, s2 in zip(data.states, data.actions, data.next_states):
        key = (tuple(s[cols]), int(a))
        counts.setdefault(key, []).append(tuple(s2[cols]))
    V = np.where(in_sd, 1.0, 0.0)
    for _ in range(500):
        new = V.copy()
        for i in np.flatnonzero(~in_sd):
            best = 0.0
            for a in range(model.n_actions):
                outs = counts.get((tuple(states[i][cols]), a))
                if outs is None or model.actions[a] in ends:
                    continue
                val = 0.0
                for o in outs:
                    nxt = states[i].copy()
                    nxt[cols] = o
                    val += V[int(space.encode(nxt[None, :])[0])] / len(outs)
                best = max(best, gamma * val)
            new[i] = best
        V = new
    return V


def test_always_is_parsed_and_round_trips_through_the_model_file(tmp_path):
    dbn = LINE.dbn
    assert dbn.ends_always("jump") and not dbn.ends_always("left")
    assert dbn.always_ending() == ("jump",) and dbn.terminal_parents("jump") == ()
    assert dbn.failure_parents("jump") == ("x", "y")  # undeclared: every variable
    path = tmp_path / "line.toml"
    path.write_text(LINE.to_toml())
    assert 'terminal = "always"' in path.read_text()
    again = load_model(str(path))
    assert again.dbn.always_ending() == ("jump",)
    every = FactoredModel.from_dict(_doc(jump_terminal=[], top_terminal="always"))
    assert every.dbn.always_ending() == ("left", "right")  # jump's own [] overrides it
    assert FactoredModel.from_dict(every.to_dict()).dbn.always_ending() == ("left", "right")
    assert load_model("blackjack").dbn.always_ending() == ("stick",)


@pytest.mark.parametrize(
    "doc, message",
    [
        (
            _doc(jump_terminal="sometimes"),
            r'\[dbn\.ends\.jump\] terminal: parents must be an array of variable names, or "always" \(the action always ends the episode\); got string \'sometimes\'',
        ),
        (
            _doc(top_terminal="Always"),
            r'\[dbn\] terminal: parents must be .*"always".*got string \'Always\'',
        ),
        (
            _doc(reward="always"),
            r"\[dbn\.ends\.jump\] reward: parents must be an array of variable names; got string 'always'",
        ),
        (
            _doc(failure="always"),
            r"\[dbn\.ends\.jump\] failure: parents must be an array of variable names",
        ),
        (_doc(jump_terminal=[], failure=["x"]), "says jump never ends an episode"),
    ],
    ids=["unknown word", "case", "reward", "failure", "failure of a never-ending action"],
)
def test_a_bad_end_declaration_names_its_key(doc, message):
    with pytest.raises(ModelFileError, match=message):
        FactoredModel.from_dict(doc, source="line.toml")


def test_a_failure_end_of_an_always_ending_action_is_allowed():
    model = FactoredModel.from_dict(_doc(failure=["y"]))
    assert model.dbn.failure_parents("jump") == ("y",)


def test_the_recovery_mdp_never_follows_an_always_ending_action():
    gamma = 0.9
    declared = RecoveryMDP.build(LINE, _data(LINE), "x")
    plain = RecoveryMDP.build(PLAIN, _data(PLAIN), "x")
    assert plain.relevant_actions() == [1, 2] and declared.relevant_actions() == [1]
    assert declared.transitions[2].nnz == 0
    space = FactoredSpace(LINE.sizes)
    for mdp, model, ends in ((declared, LINE, ("jump",)), (plain, PLAIN, ())):
        sol = mdp.solve(gamma)
        ref = _brute_force_values(model, _data(model), ["x"], gamma, ends)
        got = sol.value(space.decode(np.arange(space.n)))
        np.testing.assert_allclose(got, ref, atol=1e-12)
    # (x=3, y=1) recovers by jumping onto (0, 1) only where jump is not declared to end
    assert plain.solve(gamma).recoverable([[3, 1]])[0]
    assert not declared.solve(gamma).recoverable([[3, 1]])[0]


def test_factored_batch_rl_ends_the_episode_on_an_always_ending_action():
    data = Dataset(
        LINE, states=STATES, actions=ACTIONS, next_states=NEXT, rewards=[5.0, -1.0, -1.0]
    )
    declared = FactoredBatchRL(LINE).fit(data)  # no terminated flags in the data
    plain = FactoredBatchRL(PLAIN).fit(
        Dataset(PLAIN, states=STATES, actions=ACTIONS, next_states=NEXT, rewards=[5.0, -1.0, -1.0])
    )
    assert declared.transitions_[2].nnz == 0 and plain.transitions_[2].nnz > 0
    # Q(s, jump) = r + gamma * sum_s' P(s' | s, jump) V(s'): nothing follows a declared end
    sid = int(declared.space_.encode([[3, 0]])[0])
    for fbrl, after in ((declared, 0.0), (plain, None)):
        q = fbrl.rewards_[2, sid] + fbrl.gamma * (fbrl.transitions_[2] @ fbrl.values_)[sid]
        if after is not None:
            assert q == fbrl.rewards_[2, sid] == 5.0
        else:  # (0, 0) follows, never seen: the pessimistic fit prices it at -1 forever
            assert q < 5.0 - 50.0


def test_the_check_leaves_it_out_and_reports_data_in_which_it_did_not_end(capsys, tmp_path):
    report = check_consistency(LINE, _data(LINE), warn=False)
    assert report["x"].relevant_actions == ["right"]
    assert not report.dbn_violations
    bad = _data(LINE, terminated=[False, False, False])
    report = check_consistency(LINE, bad, warn=False)
    (v,) = [v for v in report.dbn_violations if v.test == "always"]
    assert v.action == "jump" and v.model_key == "[dbn.ends.jump] terminal"
    assert "1 of the 1 transitions under jump did not end the episode" in v.evidence[0]
    assert "`jump` is declared to always end the episode" in report.to_markdown()
    assert json.loads(json.dumps(report.to_dict()))["dbn_violations"][0]["test"] == "always"
    with pytest.warns(UserWarning, match="jump is declared to always end the episode"):
        check_consistency(LINE, bad)


def test_blackjacks_stick_is_never_relevant_in_the_bundled_model(capsys, tmp_path):
    from factored_reco import collect

    data = collect("blackjack", 200, seed=0, expert=lambda s: "hit" if s[0] < 17 else "stick")
    report = check_consistency("blackjack", data, warn=False)
    assert all(c.relevant_actions == ["hit"] for c in report)
    assert not [v for v in report.dbn_violations if v.test == "always"]
    assert main(["check", "blackjack", "--format", "json"]) == 0
    j = json.loads(capsys.readouterr().out)
    assert j["dbn"]["stick"]["ends"]["terminal"] == "always"
