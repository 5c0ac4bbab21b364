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

from factored_reco._io import (
    STDOUT,
    atomic_write_text,
    check_distinct,
    check_output_dir,
    check_output_file,
)
from factored_reco.data.dataset import Dataset
from factored_reco.exceptions import PathError
from factored_reco.model.factored_model import FactoredModel, load_model

__all__ = [
    "OUTPUTS",
    "INPUTS",
    "FOLDER_NAMES",
    "check_outputs",
    "output_folder",
    "input_paths",
    "output_paths",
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

#: Per command, its input arguments: (attribute, "model" or "file"); a list attribute
#: (``--explore``, repeatable) is every file in it. A model argument is the file
#: :func:`~factored_reco.model.factored_model.load_model` reads (a bundled model's too).
INPUTS = {
    "check": (("model", "model"), ("data", "file"), ("explore", "file")),
    "collect": (("model", "model"),),
    "solve": (("model", "model"), ("data", "file")),
    "experiment": (("name", "model"), ("target", "model")),
    "grid-taxi": (),
    "demo": (),
    "play": (("model", "model"), ("data", "file"), ("replay", "file")),
    "learn-dbn": (("model", "model"), ("data", "file"), ("explore", "file")),
}

#: What a command writes into an output folder ("NAME/": a subfolder and everything in it).
FOLDER_NAMES = {
    ("check", "plot"): ("consistency_coverage.png", "consistency_relevant_actions.png"),
    ("experiment", "out"): (
        "results.csv",
        "summary.md",
        "figure.png",
        "episode.png",
        "config.json",
        ".lock",
        "parts/",
    ),
    ("demo", "out"): ("results.csv", "summary.md", "figure.png", "config.json", ".lock", "parts/"),
}


def _flag(attr: str) -> str:
    return f"--{attr.replace('_', '-')}"


#: Attributes given as positional arguments (their label is their metavar).
_POSITIONAL = {"model": "MODEL", "name": "MODEL", "target": "MODEL2"}
#: Attributes whose flag is ``-o``.
_DASH_O = {"output"}


def _label(command: str, attr: str) -> str:
    if attr in _DASH_O:
        return "OUT.toml" if command == "grid-taxi" else "-o"
    return _POSITIONAL.get(attr) or _flag(attr)


def _set_models(args) -> list[str]:
    """Model files named by ``--set model=...`` (the experiment's own field)."""
    out = []
    for item in getattr(args, "set", None) or ():
        name, sep, value = item.partition("=")
        if sep and name.strip() == "model" and value.strip():
            out.append(value.strip())
    return out


def input_paths(args) -> list[tuple[str, Path]]:
    """Every file the command ``args.command`` reads, as (label, path)."""
    from factored_reco.model.factored_model import model_file

    found = []
    for attr, kind in INPUTS.get(args.command, ()):
        values = getattr(args, attr, None)
        values = values if isinstance(values, list) else [values]
        for v in values:
            if v is None or v == STDOUT:
                continue
            path = model_file(v) if kind == "model" else Path(v)
            if path is not None and path.is_file():
                found.append((_label(args.command, attr), path))
    if args.command == "experiment":
        for v in _set_models(args):
            path = model_file(v)
            if path is not None:
                found.append(("--set model", path))
    return found


def output_paths(args) -> list[tuple[str, Path, tuple | None]]:
    """Every file and folder the command writes, as (label, path, names written in a folder)."""
    found = []
    for attr, kind, _, _ in OUTPUTS.get(args.command, ()):
        path = getattr(args, attr, None)
        if path is None or path == STDOUT:
            continue
        names = FOLDER_NAMES.get((args.command, attr), ()) if kind == "dir" else None
        found.append((_label(args.command, attr), Path(path), names))
    if args.command == "grid-taxi" and args.trajectories and args.data is None:
        if args.output != STDOUT:
            found.append(
                (
                    "the expert data (OUT with suffix .npz; or give --data)",
                    Path(args.output).with_suffix(".npz"),
                    None,
                )
            )
    return found


#: Per command, the outputs that are data sets (``.npz`` or ``.csv``, checked before any work).
_DATA_SET_OUTPUTS = {
    "collect": ("output",),
    "play": ("record", "save_data"),
    "grid-taxi": ("data",),
}


def check_outputs(args) -> None:
    """Refuse a bad output path before any work (the rules of docs/robustness.md).

    Besides each path's own checks, no output may be an input or another
    output (:func:`~factored_reco._io.check_distinct`).
    """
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
    for attr in _DATA_SET_OUTPUTS.get(args.command, ()):
        path = getattr(args, attr, None)
        if path is not None and path != STDOUT and Path(path).suffix not in (".npz", ".csv"):
            to_stdout = ", or - for CSV on standard output" if args.command == "collect" else ""
            raise PathError(
                f"{path}: unknown data set format {Path(path).suffix!r} "
                f"(allowed: .npz, .csv{to_stdout})"
            )
    if args.command == "grid-taxi" and args.trajectories:
        if args.data is None:
            if args.output == STDOUT:
                raise PathError(
                    "-: with --trajectories and the model on standard output, give --data FILE"
                )
            check_output_file(Path(args.output).with_suffix(".npz"), what="data set")
    check_distinct(input_paths(args), output_paths(args))


def output_folder(args, default: str) -> Path:
    """``--out``, or else ``default`` checked before any work as ``--out`` would be.

    ``--out`` was checked with the other outputs (:func:`check_outputs`); a
    default folder is known only once the model is, so it is checked here:
    a folder (not a file) that no input lies in under a name the command
    writes (:func:`~factored_reco._io.check_distinct`).
    """
    if args.out is not None:
        return Path(args.out)
    what = next(w for attr, _, w, _ in OUTPUTS[args.command] if attr == "out")
    check_output_dir(default, what=what)
    names = FOLDER_NAMES[(args.command, "out")]
    check_distinct(
        input_paths(args), [("the default output folder (no --out)", Path(default), names)]
    )
    return Path(default)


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
