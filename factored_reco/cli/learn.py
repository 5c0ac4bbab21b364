"""``factored-reco learn-dbn``: learn the DBN from transitions, write it as a model file.

The learning is :func:`~factored_reco.learn.learner.learn_dbn`; the model file is
:meth:`~factored_reco.learn.results.LearnedDBN.to_toml` (to a file or standard
output), the evidence :meth:`~factored_reco.learn.results.LearnedDBN.to_json`
(``--report``). The output paths were checked before any work
(``docs/robustness.md``, Output paths).
"""

from __future__ import annotations

import sys

from factored_reco._io import STDOUT, atomic_write_text
from factored_reco.learn.learner import learn_dbn
from factored_reco.model.factored_model import load_model

__all__ = ["run_learn_dbn"]


def run_learn_dbn(args) -> int:
    """Learn the DBN and write the model file (and the report); returns 0."""
    to_stdout = args.output == STDOUT
    model = load_model(args.model)
    learned = learn_dbn(
        model,
        args.data,
        list(args.explore or []),
        method=args.method,
        assume=args.assume,
        score=args.score,
        alpha=args.alpha,
        min_count=args.min_count,
        min_coverage=args.min_coverage,
        seed=args.seed,
        failure=args.failure,
    )
    status = sys.stderr if to_stdout else sys.stdout
    if to_stdout:
        sys.stdout.write(learned.to_toml())
        sys.stdout.flush()
    else:
        learned.save(args.output)
    if args.report:
        atomic_write_text(args.report, learned.to_json())
        print(f"wrote {args.report}", file=sys.stderr)
    print(learned.summary(), file=status)
    print(f"wrote {'the model file to standard output' if to_stdout else args.output}", file=status)
    return 0
