"""The ``factored-reco`` command line: it parses, calls the library, prints; nothing imports it.

Subcommands (``factored-reco COMMAND --help`` for each):

- ``check MODEL [--data DATA]``: validate a model file; which abstractions are
  safe, from the DBN alone or on a data set.
- ``collect MODEL --trajectories N --seed S -o DATA.npz``: expert data set.
- ``solve MODEL --data DATA --abstraction NAME -o RECOVERY.npz``: recovery solution
  (a continuous model: the fitted continuous RECO agent).
- ``experiment MODEL``: the tabular experiment on any tabular model file
  (``taxi`` and ``taxi-rainy``: with the paper's settings), or ``navigation``;
  ``experiment deployment MODEL``: deployment episodes in sequence, a scripted
  supervisor answering, agents learning from the answers.
- ``learn-dbn MODEL --data DATA [--explore FILE ...] -o LEARNED.toml``: learn the DBN.
- ``play MODEL --data DATA``: deploy an agent in the model's environment; you
  answer its requests at the terminal (or ``--replay`` a recording), and it
  learns from the answers.
- ``grid-taxi OUT.toml --width W --height H``: a scalable taxi model (and expert data).
- ``demo``: the main job on its defaults (what ``make demo`` runs).

Bad input (model files, data sets, arguments) exits with code 2 and one line
on stderr, never a traceback; ``--debug`` (before or after the command) also
prints the traceback, the one of your own code where an ``--expert`` raised. Only the standard library is imported at start
(:mod:`factored_reco.cli._parser`), so ``--help`` is instant; each command's
module (:data:`COMMANDS`) is imported when it runs. A command module reads the
argparse namespace, resolves the model file once, calls the library with
typed arguments and prints; no library module imports this package
(``tests/test_architecture.py``).

Output paths are checked before any work (``docs/robustness.md``, "Output
paths"): a file is written to a temporary name in its folder and renamed
onto a regular file or a new name only; ``-o -`` writes text (a report, a CSV
data set, a model file) to standard output; binary outputs (``.npz``) need a
file name.
"""

from __future__ import annotations

import importlib
import signal
import sys
from collections.abc import Sequence

from factored_reco._names import one_line
from factored_reco.cli._parser import EXPERIMENTS, build_parser

__all__ = ["main", "build_parser", "COMMANDS", "EXPERIMENTS"]

#: Per command: the module of :mod:`factored_reco.cli` and its function of the parsed arguments.
COMMANDS = {
    "check": ("check", "run_check"),
    "collect": ("collect", "run_collect"),
    "solve": ("solve", "run_solve"),
    "experiment": ("experiment", "run_experiment"),
    "learn-dbn": ("learn", "run_learn_dbn"),
    "play": ("play", "run_play"),
    "grid-taxi": ("collect", "run_grid_taxi"),
    "demo": ("experiment", "run_demo"),
}


class _Terminated(KeyboardInterrupt):
    """``SIGTERM`` as an exception, so that a terminated command cleans up as after Ctrl-C."""


def _terminate(signum, frame):
    raise _Terminated()


def _catch_sigterm() -> None:
    """Turn ``SIGTERM`` into :class:`_Terminated` (only where nobody else handles it)."""
    try:
        if signal.getsignal(signal.SIGTERM) == signal.SIG_DFL:
            signal.signal(signal.SIGTERM, _terminate)
    except ValueError:  # not the main thread
        pass


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the exit code.

    ``SIGTERM`` ends a command as Ctrl-C does (exit 143, ``terminated``):
    temporary files are removed, an experiment's lock file too.
    """
    try:
        return _main(argv)
    finally:
        if argv is None:  # the program itself (not a call with arguments): it ends now
            # its last garbage collection need not walk every object it holds
            # (about 0.4 s after an experiment, with numba and matplotlib loaded);
            # objects freed by their reference counts still are
            import gc

            gc.freeze()


def _main(argv: Sequence[str] | None) -> int:
    args = build_parser().parse_args(argv)
    _catch_sigterm()
    from factored_reco.exceptions import FactoredRecoError

    debug = bool(getattr(args, "debug", False))

    def fail(message: str) -> int:
        print(f"factored-reco {args.command}: error: {one_line(message)}", file=sys.stderr)
        return 2

    try:
        from factored_reco.cli._common import check_outputs

        check_outputs(args)
        module, function = COMMANDS[args.command]
        run = getattr(importlib.import_module(f"factored_reco.cli.{module}"), function)
        return int(run(args) or 0)
    except FactoredRecoError as exc:
        from factored_reco.exceptions import ExpertError

        if debug:
            import traceback

            traceback.print_exception(exc, file=sys.stderr)
        elif isinstance(exc, ExpertError) and exc.__cause__ is not None:
            return fail(f"{exc} (--debug shows its traceback)")
        return fail(str(exc))
    except OSError as exc:  # an input or output the command did not check itself
        from factored_reco._io import os_reason

        where = f"{exc.filename}: " if exc.filename else ""
        return fail(f"{where}{os_reason(exc)}")
    except MemoryError:
        return fail(
            "ran out of memory; the model or data set is too large for this machine "
            "(see docs/scaling.md)"
        )
    except _Terminated:
        print(f"factored-reco {args.command}: terminated", file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        print(f"factored-reco {args.command}: interrupted", file=sys.stderr)
        return 130
