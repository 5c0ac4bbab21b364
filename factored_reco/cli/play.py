"""``factored-reco play``: deploy an agent in the model's environment, a person answering.

The agent is :func:`~factored_reco.agents.deployment.make_agent`; the loop is
:func:`~factored_reco.agents.deployment.deploy` with a
:class:`~factored_reco.agents.supervisors.TerminalSupervisor` (or a
:class:`~factored_reco.agents.supervisors.RecordedSupervisor` with ``--replay``).
"""

from __future__ import annotations

import sys

from factored_reco.agents.deployment import deploy, make_agent
from factored_reco.agents.supervisors import BaseSupervisor, RecordedSupervisor, TerminalSupervisor
from factored_reco.data.dataset import Dataset
from factored_reco.data.failures import failure_definition
from factored_reco.envs import make_env
from factored_reco.model.factored_model import load_model

__all__ = ["run_play"]


def run_play(args) -> int:
    """Deploy, print a line per episode, write the recording and the data; returns 0."""
    model = load_model(args.model)
    model.require_discrete("play")
    data = Dataset.load(args.data, model)
    agent = make_agent(
        args.agent, model, data, gamma=args.gamma, greedy=args.greedy, seed=args.seed
    )
    env = make_env(model, render_mode="ansi", allow_env_module=args.allow_env_module)
    if args.replay:
        supervisor: BaseSupervisor = RecordedSupervisor(args.replay, model, output=sys.stdout)
    else:
        supervisor = TerminalSupervisor(model)
    print(
        f"{args.agent} on {model.name} ({model.env}): {len(data)} transitions, "
        f"{data.n_visited} states in the data; {args.episodes} episode(s), learning from "
        f"answers: {args.learn}"
    )

    def show(summary: dict) -> None:
        end = "ended" if summary["terminated"] else "cut" if summary["truncated"] else "stopped"
        failed = f", {summary['failures']} failure(s)" if summary["failures"] else ""
        print(
            f"episode {summary['episode'] + 1}: {summary['steps']} steps, reward "
            f"{summary['reward']:g}, {summary['requests']} request(s){failed} ({end})"
        )
        sys.stdout.flush()

    result = deploy(
        agent,
        env,
        supervisor,
        model=model,
        episodes=args.episodes,
        seed=args.seed,
        learn=args.learn,
        max_steps=args.max_steps,
        takeover=False if args.no_takeover else None,
        on_episode=show,
    )
    env.close()
    rec = result.transitions
    if result.stopped:
        print(f"stopped by the supervisor ({result.stopped})")
    n_ep = len(result.episodes)
    if n_ep:
        failed = sum(e["failed"] for e in result.episodes)
        steps = sum(e["failures"] for e in result.episodes)
        print(
            f"failures: {failed} of {n_ep} episode(s) failed ({100 * failed / n_ep:.0f}%, "
            f"{steps / n_ep:.2f} failure step(s) per episode; a failure: "
            f"{failure_definition(model)})"
        )
    print(
        f"{rec.n_supervised} answer(s) in {len(result.episodes)} episode(s); "
        f"{data.n_visited} -> {getattr(agent, 'data_', data).n_visited} states in the data"
    )
    if args.record:
        rec.save(args.record)
        print(f"wrote {args.record} ({len(rec)} transitions, {rec.n_supervised} answered)")
    if args.save_data:
        answers = result.answers
        merged = Dataset.concatenate([data, answers]) if len(answers) else data
        merged.save(args.save_data)
        print(f"wrote {args.save_data} ({len(merged)} transitions: the data and the answers)")
    return 0
