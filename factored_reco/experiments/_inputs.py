"""What determines an experiment's numbers, by content: the key its cached parts carry.

An experiment's parts (``OUT/parts/KEY.json``) are reused on a rerun only when
everything that produced them is the same. :func:`fingerprint` reads that off
the *resolved* configuration (the ``config.json`` dict), generically, with no
knowledge of which experiment it is:

- every setting, except the sweep's extent (``trajectories``, ``trials``:
  each task names its own data size and trials, and its rows do not depend
  on the others);
- every setting that names a file (``model = "models/x.toml"``, a data set, a
  start-state file): the file's content (SHA-256), not its path, so an edited
  file is a new input and a moved one is the same. A bundled model's name
  stands for the bundled file;
- every setting that names code: ``MODULE:FUNCTION`` (a user's expert) and a
  module the run imported (``allow_env_module``): the content of the module's
  source file (found without importing it);
- the packages that compute the numbers: this toolkit's version and a digest
  of its own source files, and the versions of the libraries it computes with
  (:data:`COMPUTING_PACKAGES`).

The settings' names and values are hashed with each input's *content* in
place of its path, so the key does not change when a file is moved and
changes whenever a byte of it does.

Examples
--------
>>> import os, tempfile
>>> folder = tempfile.mkdtemp()
>>> path = os.path.join(folder, "m.toml")
>>> _ = open(path, "w").write("a = 1\\n")
>>> first = fingerprint({"model": path, "trials": 3, "seed": 0})
>>> first.files["model"]["sha256"] == hashlib.sha256(b"a = 1\\n").hexdigest()
True
>>> fingerprint({"model": path, "trials": 30, "seed": 0}).key == first.key   # the sweep's extent
True
>>> _ = open(path, "w").write("a = 2\\n")
>>> second = fingerprint({"model": path, "trials": 3, "seed": 0})
>>> second.key == first.key, second.changes(first)
(False, ['model ...m.toml: its content changed'])
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import json
import os
import re
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

__all__ = [
    "COMPUTING_PACKAGES",
    "SWEEP_FIELDS",
    "Inputs",
    "fingerprint",
    "differing_settings",
    "file_sha256",
    "named_file_sha256",
]

#: Settings that only say which tasks a run has (a task's rows do not depend on them).
SWEEP_FIELDS = ("trajectories", "trials")

#: Installed libraries whose code computes an experiment's numbers (their versions enter the key).
COMPUTING_PACKAGES = (
    "numpy",
    "scipy",
    "networkx",
    "pgmpy",
    "pomegranate",
    "gymnasium",
    "torch",
    "stable-baselines3",
    "scikit-learn",
    "d3rlpy",
)

_CODE = re.compile(r"^([A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*):([A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*)$")
_MODULE = re.compile(r"^[A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*$")
_PACKAGE_ROOT = Path(__file__).resolve().parent.parent


def file_sha256(path: str | os.PathLike) -> str:
    """The SHA-256 of a file's bytes (read in blocks)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@functools.lru_cache(maxsize=1)
def _package_versions() -> dict[str, str]:
    """This toolkit (version and a digest of its source) and the computing libraries' versions."""
    from factored_reco import __version__

    h = hashlib.sha256()
    for path in sorted(_PACKAGE_ROOT.rglob("*")):
        if path.suffix in (".py", ".toml") and path.is_file() and "__pycache__" not in path.parts:
            h.update(path.relative_to(_PACKAGE_ROOT).as_posix().encode() + b"\0")
            h.update(path.read_bytes() + b"\0")
    out = {"factored_reco": f"{__version__} (source sha256 {h.hexdigest()[:16]})"}
    for name in COMPUTING_PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            continue
    return out


def _module_file(name: str) -> str | None:
    """The source file of module ``name``; found without importing it when it is not imported."""
    module = sys.modules.get(name)
    if module is not None:
        return getattr(module, "__file__", None)
    from importlib.machinery import PathFinder

    search, spec = None, None
    parts = name.split(".")
    for i, part in enumerate(parts):
        try:
            spec = PathFinder.find_spec(part, search)
        except (ImportError, ValueError):
            return None
        if spec is None:
            return None
        search = spec.submodule_search_locations
        if search is None and i < len(parts) - 1:
            return None
    return spec.origin if spec is not None and spec.has_location else None


def _bundled_model(name: str) -> Path | None:
    from factored_reco.model.factored_model import MODEL_DIRS

    if not name or os.sep in name or "/" in name:
        return None
    for d in MODEL_DIRS:
        candidate = d / f"{name}.toml"
        if candidate.is_file():
            return candidate
    return None


def named_file_sha256(text: str) -> str | None:
    """The SHA-256 of the file ``text`` names (a path, or a bundled model's name), or None.

    Examples
    --------
    >>> named_file_sha256("taxi") == file_sha256(_bundled_model("taxi"))
    True
    >>> named_file_sha256("no such file") is None
    True
    """
    if os.path.isfile(text):
        return file_sha256(text)
    bundled = _bundled_model(text)
    return file_sha256(bundled) if bundled is not None else None


def _strings(settings: dict) -> Iterator[tuple[str, str]]:
    """``(where, text)`` for every string setting, and every string inside a list setting."""
    for name in sorted(settings):
        value = settings[name]
        if isinstance(value, str):
            yield name, value
        elif isinstance(value, (list, tuple)):
            for i, item in enumerate(value):
                if isinstance(item, str):
                    yield f"{name}[{i}]", item


def _input(text: str) -> tuple[str, dict] | None:
    """``(kind, record)`` when the setting ``text`` names a file or code, else None."""
    m = _CODE.match(text)
    if m is not None:
        path = _module_file(m.group(1))
        digest = file_sha256(path) if path and os.path.isfile(path) else None
        return "code", {"value": text, "module": m.group(1), "file": path, "sha256": digest}
    if os.path.isfile(text):
        return "files", {"value": text, "sha256": file_sha256(text)}
    bundled = _bundled_model(text)
    if bundled is not None:
        return "files", {"value": text, "bundled": True, "sha256": file_sha256(bundled)}
    if _MODULE.match(text) and text in sys.modules:
        path = getattr(sys.modules[text], "__file__", None)
        if path and os.path.isfile(path):
            return "code", {
                "value": text,
                "module": text,
                "file": path,
                "sha256": file_sha256(path),
            }
    return None


@dataclass(frozen=True)
class Inputs:
    """The content an experiment's parts depend on; ``key`` is what every part carries.

    Attributes
    ----------
    key : str
        SHA-256 (hex, 24 characters) of the settings with each input's content
        in place of its name, and of :attr:`packages`.
    files, code : dict
        Per setting (``"model"``, ``"allow_env_module[0]"``): what it names and the
        SHA-256 of its content.
    packages : dict
        Name -> version of the toolkit (with its source digest) and the computing libraries.
    derived : tuple of str
        The settings that were left empty and filled from the inputs (the
        model's abstractions, its episode limit): they follow the inputs, so a
        changed value of theirs is a changed input, not a changed setting.
    """

    key: str
    files: dict = field(default_factory=dict)
    code: dict = field(default_factory=dict)
    packages: dict = field(default_factory=dict)
    derived: tuple[str, ...] = ()

    def to_dict(self) -> dict:
        """What ``config.json`` records under ``"inputs"``."""
        return {
            "key": self.key,
            "files": self.files,
            "code": self.code,
            "packages": self.packages,
            "derived": list(self.derived),
        }

    @classmethod
    def from_dict(cls, doc) -> Inputs | None:
        """The inputs ``config.json`` recorded, or None when it recorded none (or not in this form)."""
        if not isinstance(doc, dict) or not isinstance(doc.get("key"), str):
            return None
        parts = [doc.get(k) if isinstance(doc.get(k), dict) else {} for k in ("files", "code")]
        packages = doc.get("packages") if isinstance(doc.get("packages"), dict) else {}
        derived = doc.get("derived") if isinstance(doc.get("derived"), list) else []
        return cls(doc["key"], parts[0], parts[1], packages, tuple(map(str, derived)))

    def digests(self) -> dict[str, str | None]:
        """Per setting that names an input: the SHA-256 of its content."""
        return {w: r.get("sha256") for kind in (self.files, self.code) for w, r in kind.items()}

    def changes(self, before: Inputs) -> list[str]:
        """What differs from ``before`` (the inputs of an earlier run), one phrase per input."""
        out = []
        for kind, noun in (("files", "its content changed"), ("code", "its source changed")):
            now, then = getattr(self, kind), getattr(before, kind)
            for where in sorted(set(now) & set(then)):
                a, b = now[where], then[where]
                if a.get("sha256") != b.get("sha256"):
                    what = a.get("file") or a.get("value")
                    out.append(f"{where} {what}: {noun}")
        for name in sorted(set(self.packages) | set(before.packages)):
            a, b = self.packages.get(name), before.packages.get(name)
            if a != b:
                out.append(f"{name} {b or 'not installed'} then, {a or 'not installed'} now")
        if not out and self.key != before.key:
            out.append("the inputs the settings name changed")
        return out


def _keyed(value, where: str, digests: dict):
    """A setting with every input it names replaced by the input's content digest."""
    if isinstance(value, (list, tuple)):
        return [_keyed(v, f"{where}[{i}]", digests) for i, v in enumerate(value)]
    if where in digests:
        return {"sha256": digests[where]}
    return value


def differing_settings(
    before: dict, now: dict, inputs_before: Inputs | None, inputs_now: Inputs
) -> list[str]:
    """The settings that differ between two runs, as ``NAME: OLD there, NEW here`` phrases.

    A setting naming an input (a file, code) is the same when it names the same
    path, whatever the content (a changed content is a changed *input*, see
    :meth:`Inputs.changes`), or when its content is the same under another path.
    A setting both runs filled from their inputs (:attr:`Inputs.derived`) is
    not compared: it follows the inputs. Nor is the sweep's extent
    (:data:`SWEEP_FIELDS`): a run over more data sizes or trials grows the
    same run (the parts of the sizes and trials it shares are the same).
    """
    then_digests = inputs_before.digests() if inputs_before is not None else {}
    now_digests = inputs_now.digests()
    follow = set(inputs_now.derived) & set(inputs_before.derived if inputs_before else ())
    out = []
    for name in sorted(set(before) | set(now)):
        a, b = before.get(name, "<unset>"), now.get(name, "<unset>")
        if a == b or name in follow or name in SWEEP_FIELDS:
            continue
        if (
            inputs_before is not None
            and name in before
            and name in now
            and _keyed(a, name, then_digests) == _keyed(b, name, now_digests)
        ):
            continue  # the same content under another name
        out.append(f"{name}: {json.dumps(a)} there, {json.dumps(b)} here")
    return out


def fingerprint(settings: dict, given: dict | None = None) -> Inputs:
    """The :class:`Inputs` of a resolved experiment configuration (its ``config.json`` dict).

    Parameters
    ----------
    settings : dict
        The configuration as JSON-ready values (``cfg.validate().to_dict()``),
        with every empty field already filled (the model's abstractions, its
        episode limit), so that two configurations that run the same are equal.
    given : dict, optional
        The configuration as given, before it was resolved: the fields where it
        differs from ``settings`` were filled from the inputs (:attr:`Inputs.derived`).
    """
    found: dict[str, dict] = {"files": {}, "code": {}}
    for where, text in _strings(settings):
        hit = _input(text)
        if hit is not None:
            kind, record = hit
            found[kind][where] = record
    digests = {w: r["sha256"] for kind in found.values() for w, r in kind.items()}
    keyed = {n: _keyed(v, n, digests) for n, v in settings.items() if n not in SWEEP_FIELDS}
    packages = _package_versions()
    text = json.dumps({"settings": keyed, "packages": packages}, sort_keys=True, default=str)
    key = hashlib.sha256(text.encode()).hexdigest()[:24]
    derived = tuple(
        sorted(n for n in settings if given is not None and given.get(n) != settings[n])
    )
    return Inputs(key, found["files"], found["code"], dict(packages), derived)
