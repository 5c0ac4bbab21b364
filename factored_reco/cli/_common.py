"""What every command shares: output paths checked first, inputs read once, text out, warnings.

Examples
--------
>>> from factored_reco import load_model
>>> abstraction_specs(load_model("taxi"), ["xy", "x,passenger"])
['xy', ['x', 'passenger']]
>>> abstraction_specs(load_model("taxi"), None) is None
True
"""

from __future__ import annotations

import sys
import warnings
from contextlib import contextmanager
from pathlib import Path

from factored_reco._io import STDOUT, atomic_write_text, check_output_dir, check_output_file
from factored_reco.data.dataset import Dataset
from factored_reco.exceptions import PathError
from factored_reco.model.factored_model import FactoredModel, load_model

__all__ = [
    "OUTPUTS",
    "check_outputs",
    "load_inputs",
    "write_or_print",
    "abstraction_specs",
    "recorded_warnings",
    "relay",
]

#: Per command, its output arguments: (attribute, "file" or "dir", what, text to stdout allowed).
OUTPUTS = {
    "check": (("output", "file", "report", True), ("plot", "dir", "figure folder", False)),
    "collect": (("output", "file", "data set", True),),
    "solve": (("output", "file", "recovery solution or agent", False),),
    "experiment": (("out", "dir", "output folder", False),),
    "grid-taxi": (("output", "file", "model file", True), ("data", "file", "data set", False)),
    "demo": (("out", "dir", "output folder", False),),
    "play": (("record", "file", "recording", False), ("save_data", "file", "data set", False)),
    "learn-dbn": (("output", "file", "model file", True), ("report", "file", "report", False)),
}


def check_outputs(args) -> None:
    """Refuse a bad output path before any work (the rules of docs/robustness.md)."""
    for attr, kind, what, text in OUTPUTS.get(args.command, ()):
        path = getattr(args, attr, None)
        if path is None:
            continue
        if path == STDOUT:
            if kind == "dir" or not text:
                binary = " (binary)" if kind == "file" else ""
                raise PathError(
                    f"-: the {what}{binary} cannot go to standard output; give a "
                    f"{'folder' if kind == 'dir' else 'file'} name"
                )
            continue
        if kind == "dir":
            check_output_dir(path, what=what)
        else:
            check_output_file(path, what=what, stdout_ok=text)
    if args.command == "collect" and args.output != STDOUT:
        if Path(args.output).suffix not in (".npz", ".csv"):
            raise PathError(
                f"{args.output}: unknown data set format {Path(args.output).suffix!r} "
                "(allowed: .npz, .csv, or - for CSV on standard output)"
            )
    if args.command == "grid-taxi" and args.trajectories:
        if args.data is None:
            if args.output == STDOUT:
                raise PathError(
                    "-: with --trajectories and the model on standard output, give --data FILE"
                )
            check_output_file(Path(args.output).with_suffix(".npz"), what="data set")


def load_inputs(
    model_arg: str, data_arg: str | None = None
) -> tuple[FactoredModel, Dataset | None]:
    """The model file resolved once, and the data set (if given) read against it."""
    model = load_model(model_arg)
    data = Dataset.load(data_arg, model) if data_arg else None
    return model, data


def write_or_print(text: str, output: str | None) -> None:
    """Write ``text`` to the file ``output`` (atomically), or to stdout (no output, or ``-``)."""
    if output and output != STDOUT:
        atomic_write_text(output, text)
        print(f"wrote {output}", file=sys.stderr)
    else:
        sys.stdout.write(text if text.endswith("\n") else text + "\n")


def abstraction_specs(model: FactoredModel, specs) -> list | None:
    """``--abstraction`` values: a declared name as it is, ``a,b`` as the variables ``[a, b]``."""
    if not specs:
        return None
    out = []
    for spec in specs:
        if spec not in model.abstractions and "," in spec:
            spec = [s.strip() for s in spec.split(",") if s.strip()]
        out.append(spec)
    return out


@contextmanager
def recorded_warnings(category: type[Warning]):
    """Record the warnings raised inside (``category`` always); yields the list for :func:`relay`."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", category)
        yield caught


def relay(command: str, caught, category: type[Warning], *, others: bool = True) -> None:
    """Print the ``category`` warnings as ``factored-reco COMMAND: warning: ...`` lines.

    With ``others``, the other warnings are shown as Python shows them
    (else dropped).
    """
    for w in caught:
        if issubclass(w.category, category):
            print(f"factored-reco {command}: warning: {w.message}", file=sys.stderr)
        elif others:
            warnings.showwarning(w.message, w.category, w.filename, w.lineno)
