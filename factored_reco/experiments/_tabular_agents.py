"""The agents of one cell of the tabular experiment, each tabulated over every ground state.

:func:`cell_tables` fits every configured agent on a cell's expert data and
turns it into a :class:`~factored_reco.experiments.rollouts.PolicyTable`
(the action distribution and the request flag of every ground state, a
request answered by the expert), which the vectorized rollouts step.

Work shared between agents of a cell: each configured abstraction's
recovery MDP is built and solved once (what a
:class:`~factored_reco.agents.reco.RecoAgent` over all of them holds);
Dynamic RECO and the single-abstraction agents (``reco_<abstraction>``) read
the solutions, and the consistency check of Safe Dynamic RECO
(``reco_safe``) is handed them instead of solving again. The imitation
policy's choice in every state (an action, or a draw) serves Imitation and
every RECO agent (on ``S_D`` they all imitate).
"""

from __future__ import annotations

import zlib

import numpy as np

from factored_reco.base import REQUEST
from factored_reco.consistency import check_abstractions
from factored_reco.consistency._verdicts import safe_verdicts
from factored_reco.exceptions import ConfigError
from factored_reco.experiments.rollouts import PolicyTable
from factored_reco.recovery.mdp import RecoveryMDP

__all__ = ["PEERS", "agent_seed", "nn_variables", "fbrl_class", "cell_tables", "safe_solutions"]

#: Peer agents from d3rlpy (the optional extra ``peers``); evaluated only when named in ``agents``.
PEERS = ("d3rlpy_bc", "d3rlpy_cql", "d3rlpy_bcq")


def agent_seed(roll_seed: np.random.SeedSequence, agent: str) -> np.random.SeedSequence:
    """The rollout seed of one agent in a cell: a child of the cell's keyed by the agent's name.

    Keyed by name (CRC-32), not position, so an agent's numbers do not depend
    on which other agents are evaluated.

    Examples
    --------
    >>> ss = np.random.SeedSequence(0, spawn_key=(5, 1, 2))
    >>> agent_seed(ss, "imitation").spawn_key == (5, 1, 2, zlib.crc32(b"imitation"))
    True
    """
    return np.random.SeedSequence(
        roll_seed.entropy, spawn_key=roll_seed.spawn_key + (zlib.crc32(agent.encode()),)
    )


def nn_variables(model, spec: str) -> tuple[str, ...]:
    """Variables of ``nn_abstraction``: a declared name, a variable, or names joined by ``+``/``,``."""
    if spec in model.abstractions or spec in model.variable_names:
        return model.abstraction(spec)
    parts = [p.strip() for p in spec.replace(",", "+").split("+") if p.strip()]
    return model.abstraction(parts if len(parts) > 1 else spec)


def fbrl_class():
    """:class:`~factored_reco.baselines.factored_batch_rl.FactoredBatchRL`, or a ConfigError naming the fix."""
    try:
        from factored_reco.baselines.factored_batch_rl import FactoredBatchRL
    except ImportError as exc:
        raise ConfigError(
            f"agent 'factored_batch_rl' needs factored_reco.baselines.factored_batch_rl ({exc}); "
            "leave it out with --set agents=..."
        ) from None
    return FactoredBatchRL


def cell_tables(
    cfg, context, data, expert_actions=None, roll_seed=None, fbrl=None
) -> dict[str, PolicyTable | None]:
    """Tabulate every agent of ``cfg.agents``, fitted on ``data``, over all ground states.

    ``cfg`` is a validated :class:`~factored_reco.experiments.tabular.TabularConfig`
    and ``context`` its ``(model, dynamics, expert, ids, states)``
    (:func:`~factored_reco.experiments._tabular_context.context`). Requests
    are answered by ``expert_actions`` (default: the expert's action in every
    state). Without a ``P`` table the expert agent is ``None``: the expert
    itself acts as the episodes run. ``fbrl``: the Factored Batch RL agent
    already fitted on ``data`` with the configuration's settings (default:
    fitted here).
    """
    from factored_reco.agents.imitation import ImitationPolicy

    model, dyn, expert, ids, states = context
    if expert_actions is not None:
        sup = np.asarray(expert_actions)
    elif dyn is not None:
        sup = expert.actions_
    else:  # asked as the episodes run (rollout_env_tables): a placeholder in the tables
        sup = np.zeros(len(ids), dtype=np.int64)
    S, A = len(ids), model.n_actions
    imit = ImitationPolicy(greedy=cfg.greedy_imitation).fit(data)
    sd = data.visited_ids
    in_sd = np.zeros(S, dtype=bool)
    in_sd[sd] = True
    imit_probs = imit.probabilities_ids(ids)[:, :A]  # the policy protocol; REQUEST dropped
    # the imitation policy's choice on S_D (an action, or a draw from its stochastic rows),
    # shared by Imitation and every RECO agent
    imitation = PolicyTable.supervised(imit_probs, ~in_sd, sup)
    on_sd, imit_sto = imitation.codes()  # the expert's action outside S_D

    def recovering(actions, requested) -> PolicyTable:
        """Imitation on S_D, the given deterministic actions elsewhere, the expert on requests."""
        code = np.where(in_sd | requested, on_sd, actions)
        return PolicyTable._coded(code, imit_sto, requested, A)

    def reco_table(solutions) -> PolicyTable:
        """Dynamic RECO (``RecoAgent.decide_batch``) with these solutions, coarsest first."""
        acts = np.zeros(S, dtype=np.int64)
        todo = ~in_sd
        for sol in solutions:
            pol = sol.by_ground_id("policy_table")
            take = todo & (pol != REQUEST)
            acts[take] = pol[take]
            todo &= ~take
        return recovering(acts, todo)

    solutions = None
    if any(a.startswith("reco_") for a in cfg.agents):
        # the recovery MDPs of every configured abstraction, solved once per cell and
        # shared by reco_<abstraction>, reco_dynamic and the consistency check of reco_safe:
        # RecoAgent(model, data, cfg.abstractions, gamma).solutions_ (coarsest first, the
        # configured order among ties), without its imitation policy (the one above)
        solved = [
            RecoveryMDP.build(model, data, list(model.abstraction(a))).solve(cfg.gamma_o)
            for a in cfg.abstractions
        ]
        solutions = sorted(solved, key=lambda sol: -sol.mdp.n_abstract)
    tables: dict[str, PolicyTable | None] = {}
    for name in cfg.agents:
        if name == "expert":
            # without P, the expert itself acts as the episodes run (rollout_env_tables: None)
            tables[name] = None if dyn is None else PolicyTable.from_actions(expert.actions_, A)
        elif name == "imitation":
            tables[name] = imitation
        elif name == "nearest_neighbor":
            from factored_reco.baselines.nearest_neighbor import NearestNeighborPolicy

            nn = NearestNeighborPolicy(model, nn_variables(model, cfg.nn_abstraction)).fit(data)
            tables[name] = PolicyTable(
                nn.action_probabilities(ids=ids)[:, :A], np.zeros(S, dtype=bool)
            )
        elif name == "factored_batch_rl":
            if fbrl is None:
                fbrl = fbrl_class()(model, gamma=cfg.fbrl_gamma, unseen=cfg.fbrl_unseen).fit(data)
            tables[name] = PolicyTable.from_actions(fbrl.act_ids(ids), A)
        elif name == "reco_dynamic":
            tables[name] = reco_table(solutions)
        elif name == "reco_safe":
            tables[name] = reco_table(safe_solutions(cfg, model, data, solutions))
        elif name in PEERS:
            from factored_reco.baselines.peers import PEER_AGENTS, D3rlpyPolicy

            seed = 0 if roll_seed is None else int(agent_seed(roll_seed, name).generate_state(1)[0])
            peer = D3rlpyPolicy(
                model, PEER_AGENTS[name], n_steps=cfg.peer_steps or None, seed=seed
            ).fit(data)
            tables[name] = PolicyTable.from_actions(peer.act_ids(ids), A)
        else:  # reco_<abstraction>: Definition 3 with that abstraction's recovery solution
            variables = model.abstraction(name[len("reco_") :])
            sol = next(s for s in solutions if s.mdp.variables == variables)
            pol = sol.by_ground_id("policy_table").astype(np.int64)
            requested = ~in_sd & (pol == REQUEST)
            tables[name] = recovering(np.where(pol == REQUEST, 0, pol), requested)
    return tables


def safe_solutions(cfg, model, data, solutions) -> list:
    """The recovery solutions of Safe Dynamic RECO (``RecoAgent(..., abstractions="safe")``).

    The configured abstractions that :func:`~factored_reco.consistency.check_abstractions`
    calls safe on this data, coarsest first, with the ``solutions`` already
    solved (those of Dynamic RECO over the same abstractions); when none is
    safe, the full state (every variable), which recovers nothing: imitation
    with requests.
    """
    given = {tuple(s.mdp.variables): s for s in solutions}
    ordered = [given[tuple(model.abstraction(a))] for a in cfg.abstractions]
    # the check's verdicts (the short way where the data allow it: the same verdicts)
    verdicts = safe_verdicts(model, data, [s.mdp for s in ordered])
    if verdicts is None:
        checks = check_abstractions(
            model, data, list(cfg.abstractions), gamma=cfg.gamma_o, solutions=given
        )
        verdicts = [c.safe for c in checks.values()]
    safe = [sol for sol, ok in zip(ordered, verdicts) if ok]
    if not safe:
        return [RecoveryMDP.build(model, data, list(model.variable_names)).solve(cfg.gamma_o)]
    # coarsest first; Python's sort is stable, so ties keep the configured order
    return sorted(safe, key=lambda s: -s.mdp.n_abstract)
