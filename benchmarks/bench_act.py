"""Benchmark: one ``act(state)`` of the agents, against the same decision validated at every layer.

``act`` validates its state once at the boundary and passes the checked array
down (``check_input=False``, as scikit-learn's ``predict``); the model's
derived values (sizes, names, bounds) are computed once. The baseline, timed
in the same run, makes the same decision the way every layer would if each
validated its input: the state checked by ``act``, again by
``decide_batch``, and again by each recovery solution it asks. Both give the
same action (checked); the ratio is what validating once saves per call.

Rows: Dynamic RECO on taxi (``y``, ``xy``, ``xyp``) in a state of the data
and in a state that only recovery answers, and the imitation policy. Times
are the minimum over ``--repeats`` blocks of ``--number`` calls (the minimum
is the figure least disturbed by other processes).

Run: ``.venv/bin/python benchmarks/bench_act.py [--number 200] [--repeats 60]``.
"""

from __future__ import annotations

import argparse
import os
import timeit

import numpy as np

from factored_reco import REQUEST, ImitationPolicy, RecoAgent, collect, load_model
from factored_reco._validation import as_states


def validated_everywhere(agent: RecoAgent, state) -> int:
    """``agent.act(state)`` with the state validated by every layer it passes."""
    model = agent.model
    states = as_states(model, state, single=True)  # act
    states = as_states(model, states)  # decide_batch
    actions = agent.imitation_.act_ids(agent.data_.space.encode(states))
    todo = np.flatnonzero(actions == REQUEST)
    for sol in agent.solutions_:
        if len(todo) == 0:
            break
        acts = sol.policy(states[todo])  # each solution validates again
        ok = acts != REQUEST
        actions[todo[ok]] = acts[ok]
        todo = todo[~ok]
    return int(actions[0])


def _time(fn, number: int, repeats: int) -> float:
    return min(timeit.repeat(fn, number=number, repeat=repeats)) / number


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--number", type=int, default=200)
    p.add_argument("--repeats", type=int, default=60)
    args = p.parse_args(argv)
    model = load_model("taxi")
    data = collect(model, 50, seed=0)
    agent = RecoAgent(model, data, abstractions=["y", "xy", "xyp"], greedy=True)
    imitation = ImitationPolicy(greedy=True).fit(data)
    inside = data.states[0].tolist()
    rng = np.random.default_rng(0)
    outside = None
    for s in np.stack([rng.integers(0, n, size=2000) for n in model.sizes], axis=1):
        _, src = agent.decide_batch(s[None, :])
        if src[0] > 0:  # answered by a recovery policy
            outside = s.tolist()
            break
    load = os.getloadavg()[0]
    print(f"act(state), {args.repeats} blocks of {args.number} calls, load average {load:.2f}")
    print()
    print("| agent | state | act us | validated at every layer us | every layer / act |")
    print("|---|---|---|---|---|")
    for label, state in (("in S_D", inside), ("recovered", outside)):
        assert agent.act(state) == validated_everywhere(agent, state)
        ours = _time(lambda s=state: agent.act(s), args.number, args.repeats)
        base = _time(lambda s=state: validated_everywhere(agent, s), args.number, args.repeats)
        print(
            f"| Dynamic RECO (taxi) | {label} | {ours * 1e6:.1f} | {base * 1e6:.1f} | {base / ours:.2f}x |"
        )
    ours = _time(lambda: imitation.act(inside), args.number, args.repeats)

    def imitation_everywhere(s=inside):
        states = as_states(model, as_states(model, s, single=True))
        return int(imitation.act_ids(imitation.space_.encode(states))[0])

    base = _time(imitation_everywhere, args.number, args.repeats)
    print(
        f"| Imitation (taxi) | in S_D | {ours * 1e6:.1f} | {base * 1e6:.1f} | {base / ours:.2f}x |"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
