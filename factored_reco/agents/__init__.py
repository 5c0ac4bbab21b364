"""Agents: imitation, RECO, Dynamic and Safe RECO, the supervisors they ask, and saved agents.

- :mod:`~factored_reco.agents.imitation`: :class:`ImitationPolicy` (``pi_D``);
- :mod:`~factored_reco.agents.reco`: :class:`RecoAgent` and :class:`DynamicReco`
  (Definition 3, Algorithm 1; ``abstractions="safe"`` is Safe Dynamic RECO);
- :mod:`~factored_reco.agents.supervisors`: who answers requests (a scripted
  expert, a person at the terminal, a recording) and :class:`SupervisedPolicy`;
- :mod:`~factored_reco.agents.deployment`: :func:`deploy`, the loop that asks,
  records and learns from the answers;
- :mod:`~factored_reco.agents.archive`, :mod:`~factored_reco.agents.persistence`:
  agents and solutions saved and loaded.

Every agent answers the policy protocol of :mod:`factored_reco.base`. Imports
the model, the data, recovery and the consistency check (Safe RECO).
"""
