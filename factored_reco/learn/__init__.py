"""Learn the DBN of a tabular model from transitions, with the evidence for every edge.

Most users know their variables and actions but not, per action, which
variables each next value depends on. :func:`learn_dbn` finds, for every
action and every next-slice node (each variable's next value, the reward, the
episode end and the failure end), the smallest parent set the data supports,
says how sure it is, and returns a :class:`LearnedDBN` that writes a model file
(:meth:`LearnedDBN.save`): the input's variables, actions and abstractions,
the learned ``[dbn]`` tables, a comment per edge with its evidence, and a
header naming the data it came from.

Methods
-------
``method="test"`` (default): under an action deterministic in the data, the
exact functional test (the next value is a function of the parents on every
transition; forward, add the variable that removes the most conflicts;
backward, drop every parent not needed); under a stochastic action, the
homogeneity tests of :func:`~factored_reco.consistency.check_consistency`
(G statistic, chi-square or Monte Carlo conditional p-value, Holm's correction
over the first round, then Bonferroni) in a forward-backward search.
``method="score"``: pgmpy's hill climbing (BIC or BDeu) on the two-slice
data of one action, every edge into the current slice and between next-slice
nodes forbidden.

Evidence
--------
Every candidate edge ``parent -> node`` under an action is *learned* (with its
statistic and p-value, the conflicts it removes, or its score gain),
*rejected* (tested: at least ``min_count`` transitions in which the candidate
varies with the learned parents fixed, and every configuration of parents and
candidate that the data shows anywhere tried under this action) or
*untestable* (too few such transitions, or configurations of the state never
tried under this action: an expert that never drives into a wall never shows
that the wall matters). ``assume="conservative"`` (default) keeps untestable
edges in the written DBN, ``"optimistic"`` drops them.

Failures
--------
A failure is a step (an end or not: a cliff) by the one definition of
:func:`~factored_reco.data.failures.failure_steps`: the data's ``failed``
column, else the model's ``[failure]`` rule, else the default rule (an end
that pays less than the best end in the data). With ``failure="auto"`` the
failure node's parents are learned per action from the ``failed`` column or
the declared rule (facts the data holds); without either, they are copied
from the input model when it declares them (what counts as a failure is the
user's knowledge), else learned from the default rule when the data has
rewards and ends, else left undeclared (every end a possible failure). The reward and episode-end nodes
are learned when the data has rewards and ``terminated``; otherwise the input
model's declarations are copied.

Examples
--------
Three binary variables; ``b`` copies ``a`` under ``copy`` and stays under
``stay``; ``c`` never changes.

>>> import numpy as np
>>> from factored_reco import FactoredModel, Dataset
>>> model = FactoredModel.from_dict({
...     "variables": {"a": {"size": 2}, "b": {"size": 2}, "c": {"size": 2}},
...     "actions": {"names": ["copy", "stay"]}})
>>> s = np.array([[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)] * 4)
>>> acts = np.repeat([0, 1], len(s) // 2)
>>> nxt = s.copy(); nxt[acts == 0, 1] = s[acts == 0, 0]
>>> learned = learn_dbn(model, Dataset(model, s, acts, nxt), min_count=4)
>>> learned.dbn.parents("b", "copy"), learned.dbn.parents("b", "stay")
(('a',), ('b',))
>>> [e.status for e in learned.edges if e.action == "copy" and e.node == "b"]
['learned', 'rejected', 'rejected']
>>> text = learned.to_toml()          # a comment per edge: the evidence
>>> print(text.split("[dbn.action.copy]")[1].split("[dbn")[0].strip())
# b' = [a] under copy
#   copy (16 transitions, deterministic):
#     a            learned           without a, 16 transitions in 1 stratum disagree (given nothing else: a=0 -> b'=0; a=1 -> b'=1)
#     b            rejected          no effect on 16 transitions in which b varies given a, 4/4 configurations
#     c            rejected          no effect on 16 transitions in which c varies given a, 4/4 configurations
b = ["a"]

References
----------
Ponnambalam, Oliehoek, Spaan. "Abstraction-Guided Policy Recovery from Expert
Demonstrations." ICAPS 2021 (the DBN behind Definition 5).
Koller and Friedman. *Probabilistic Graphical Models*, 2009, section 18.4.3
(score-based structure search).
"""

from __future__ import annotations

from factored_reco.learn.learner import ASSUMPTIONS, METHODS, learn_dbn
from factored_reco.learn.results import LearnedDBN, LearnedEdge, dbn_differences

__all__ = ["learn_dbn", "LearnedDBN", "LearnedEdge", "dbn_differences", "METHODS", "ASSUMPTIONS"]
