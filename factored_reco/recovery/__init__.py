"""Recovery: the recovery MDP of an abstraction (Definition 1), its solvers, updates and files.

- :mod:`~factored_reco.recovery.mdp`: :class:`RecoveryMDP` (built from the
  abstract data, never as a ground matrix) and :class:`RecoverySolution`;
- :mod:`~factored_reco.recovery.solve`: exact reverse BFS where the abstract
  data is deterministic, value iteration over ``V[s_bar, context]`` where it is not;
- :mod:`~factored_reco.recovery.update`: a solution updated with new transitions;
- :mod:`~factored_reco.recovery.solution_io`: solutions in the archive format.

Imports the model, the data and the generic solvers (:mod:`factored_reco.solvers`).
"""
