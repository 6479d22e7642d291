"""Guards on the files a run writes: never an input of the same run, never two outputs on one
path, and writable before any work is done.

The sequence format names the inputs of a sequence directory (:data:`SEQUENCE_INPUT_NAMES` and
the frames of ``telemetry.csv``); an output path that resolves to one of them, or into
``frames/``, is refused. Paths are compared after resolving symbolic links and ``..``.
"""

from __future__ import annotations

import os
import tempfile
import warnings
from collections.abc import Iterable, Mapping
from pathlib import Path

from .errors import OutputError
from .spec import os_reason

SEQUENCE_INPUT_NAMES = ("camera.toml", "telemetry.csv", "hotspots.csv", "truth.csv", "orbit.csv",
                        "maneuvers.csv", "target_prior.toml", "attitude.aem", "orbit.oem")
"""Files of a sequence directory that the sequence format defines as inputs."""

STALE_OUTPUT_NAMES = ("results.csv", "clusters.csv", "metrics.json", "metrics_combined.json",
                      "nav.csv", "report.html")
"""Outputs farnav writes into a sequence directory by default: derived from the old contents,
they are removed when the sequence is simulated again."""


def _resolve(p: str | Path) -> Path:
    return Path(os.path.abspath(Path(p).expanduser())).resolve(strict=False)


def _inside(p: Path, d: Path) -> bool:
    return p == d or d in p.parents


def check_writable(path: str | Path, *, option: str | None = None) -> None:
    """Raise unless a file can be created at ``path`` (atomically: in its directory).

    Creates and removes a probe file in the nearest existing ancestor of ``path``, so that a
    read-only directory or file system fails here, before the work, and not after it.

    Raises:
        OutputError: ``path`` is a directory, a parent is a file, or the directory is not
            writable (names the path and ``option``).
    """
    path = Path(path)
    what = f" ({option})" if option else ""
    if path.is_dir():
        raise OutputError(f"is a directory; give a file path{what}", path=path)
    anc = path.parent
    while not anc.exists() and anc != anc.parent:
        anc = anc.parent
    if not anc.is_dir():
        raise OutputError(f"cannot be created{what}: {anc} is a file, not a directory", path=path)
    try:
        fd, probe = tempfile.mkstemp(prefix=".farnav-probe.", dir=anc)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise OutputError(f"cannot be written{what}: {anc}: {os_reason(exc)}",
                          path=path) from None


def check_writable_dir(path: str | Path, *, option: str | None = None) -> None:
    """Raise unless ``path`` is, or can be created as, a writable directory.

    Raises:
        OutputError: ``path`` or a parent is a file, or the directory is not writable.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputError("is a file, not a directory", path=path)
    check_writable(path / ".farnav-probe", option=option)


def check_outputs(outputs: Mapping[str, str | Path | None], *,
                  sequence: str | Path | None = None,
                  inputs: Iterable[str | Path | None] = ()) -> None:
    """Refuse outputs that would overwrite an input of the run or each other; check that each
    can be written. ``outputs`` maps an option name (``"-o"``) to its path (None: not written).

    Args:
        outputs: the files the run will write, by option name.
        sequence: the sequence directory read by the run: its named input files
            (:data:`SEQUENCE_INPUT_NAMES`) and everything under ``frames/`` are inputs.
        inputs: more input files (frames elsewhere, a config file).

    Raises:
        OutputError: an output is an input, two outputs share a path, or an output cannot be
            written (names the path and the option).
    """
    protected: dict[Path, str] = {}
    protected_dirs: list[Path] = []
    if sequence is not None:
        root = _resolve(sequence)
        for name in SEQUENCE_INPUT_NAMES:
            protected[root / name] = f"the sequence's {name}"
        protected_dirs.append(root / "frames")
    for p in inputs:
        if p is not None:
            protected[_resolve(p)] = "an input of this run"
    seen: dict[Path, str] = {}
    for option, p in outputs.items():
        if p is None:
            continue
        r = _resolve(p)
        if r in protected:
            raise OutputError(f"{option} would overwrite {protected[r]}; choose another output "
                              "path", path=p)
        if any(_inside(r, d) for d in protected_dirs):
            raise OutputError(f"{option} points into the sequence's frames/ directory, an input; "
                              "choose another output path", path=p)
        if r in seen:
            raise OutputError(f"{option} and {seen[r]} are the same file; give two paths",
                              path=p)
        seen[r] = option
        check_writable(p, option=option)


def remove_stale_outputs(seq_dir: str | Path) -> list[Path]:
    """Remove the default outputs (:data:`STALE_OUTPUT_NAMES`) of an earlier run from a sequence
    directory about to be rewritten; returns the removed paths.

    Raises:
        OutputError: one of them cannot be removed.
    """
    removed = []
    for name in STALE_OUTPUT_NAMES:
        p = Path(seq_dir) / name
        if p.is_file() or p.is_symlink():
            try:
                p.unlink()
            except OSError as exc:
                raise OutputError(f"cannot remove the output of an earlier run: {os_reason(exc)}",
                                  path=p) from None
            removed.append(p)
    if removed:
        warnings.warn(f"{seq_dir}: removed the outputs of an earlier run "
                      f"({', '.join(p.name for p in removed)}), which the new sequence "
                      "would make stale", stacklevel=2)
    return removed
