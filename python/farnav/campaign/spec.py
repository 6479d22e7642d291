"""Campaign files: which scenarios run, with which seeds and dispersions, tracked in which modes.

A campaign file (TOML)::

    [campaign]
    name = "dispersed-16km"       # label of the campaign (optional, default the file's stem)
    frames = 60                   # frames per run, overriding the scenarios' lengths (optional)
    modes = ["paper", "robust"]   # each run is tracked in each mode (default both)
    renderer = "fast"             # "fast" (Rust) or "reference" (the Python renderer)
    navigation = false            # also navigate each mode's lines of sight (farnav navigate)
                                  # and score the relative orbit (nav_* columns and metrics)
    save_sequences = false        # also write each run as a sequence directory (PNG frames,
                                  # telemetry, truth) into OUT/sequences/<run_id>

    [[run]]
    preset = "far-16km"           # a simulator preset, or scenario = "file.toml" (relative to
                                  # the campaign file)
    seeds = [1, 2]                # one run per seed; or n_seeds = 10 with first_seed = 1;
                                  # default: the scenario's own seed
    days = ["day1", "day3"]       # campaign scenarios only: the days to run (default all)
    frames = 30                   # this block's frames per run (optional, wins over [campaign])

    [run.dispersions]             # scenario parameters drawn per seed (dotted paths)
    "camera.mount_error_deg" = { uniform = [0.0, 0.5] }
    "sensor.read_noise_dn" = { normal = [2.0, 0.3] }
    "target.albedo" = { lognormal = [-5.3, 0.3] }   # exp(normal(mu, sigma))
    "attitude.mode" = { choice = ["orbit_fixed", "target_pointing"] }
    "attitude.offset_deg[2]" = { normal = [0.0, 0.1] }   # one element of an array
    "sensor.n_hot_pixels" = { integers = [0, 20] }      # uniform integer, both ends included
    "relative.dlambda_m" = 12000.0                      # a plain value: fixed for every seed

A dispersed value is drawn from ``numpy.random.default_rng([seed, crc32(parameter)])``: the same
seed gives the same value whatever else the file disperses, and the scenario's own random draws
(noise, jitter, hot pixels) come from the same seed. Every scenario is built and validated on the
client before any work starts: an unknown preset, parameter or distribution, or a drawn value the
scenario rejects, is a :class:`CampaignError` naming the file and the key.
"""

from __future__ import annotations

import dataclasses
import math
import re
import tomllib
import typing
import zlib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError
from ..simulate import scenario as scn
from ..spec import read_toml

MODES = ("paper", "robust")
RENDERERS = ("fast", "reference")
DISTRIBUTIONS = ("normal", "uniform", "lognormal", "choice", "integers")
PRESET_NAMES = ("presets", "argon", "dispersed-16km")
"""Campaigns shipped with farnav (``farnav campaign --preset NAME OUT``)."""


class CampaignError(ConfigError):
    """A campaign file, preset or option that cannot be run (exit 2 before any work)."""


@dataclass(frozen=True)
class RunSpec:
    """One run: a scenario (one sequence) with its seed and its drawn parameters.

    Attributes:
        run_id: unique label, ``<block label>-s<seed>`` (plus ``-<day>`` for campaign days).
        preset: the simulator preset or scenario file it came from.
        seed: the scenario seed.
        day: the day's index in the scenario's campaign days, or None for a single sequence.
        day_name: the day's name, or "".
        scenario: the complete scenario (dispersions applied, frames overridden).
        params: dispersed parameter -> drawn value (scalars only).
    """

    run_id: str
    preset: str
    seed: int
    day: int | None
    day_name: str
    scenario: scn.Scenario
    params: dict[str, Any]

    @property
    def n_frames(self) -> int:
        """Frames of this run."""
        if self.day is None:
            return self.scenario.sequence.n_frames
        return self.scenario.campaign.days[self.day].n_frames


@dataclass(frozen=True)
class CampaignSpec:
    """A parsed campaign: runs and modes.

    Attributes:
        name: label of the campaign.
        modes: pipeline modes each run is tracked in.
        renderer: "fast" or "reference".
        runs: the runs, in file order.
        parameters: every dispersed parameter of the campaign, in first-seen order.
        source: the file it came from (None for a preset built in code).
        reference: name of a table of published figures to print beside the results ("argon"),
            or "".
        navigation: navigate each mode's lines of sight in every run (``farnav navigate``'s
            filter) and score the relative orbit against the truth.
        save_sequences: also write every run as the sequence directory ``farnav simulate``
            writes (frames as PNG or the scenario's format), into ``OUT/sequences/<run_id>``.
    """

    name: str
    modes: tuple[str, ...]
    renderer: str
    runs: tuple[RunSpec, ...]
    parameters: tuple[str, ...]
    source: Path | None = None
    reference: str = ""
    navigation: bool = False
    save_sequences: bool = False

    @property
    def n_frames(self) -> int:
        """Frames simulated over all runs (each tracked once per mode)."""
        return sum(r.n_frames for r in self.runs)


# --------------------------------------------------------------------------------------------
# Parameters: dotted paths into the Scenario tree

_INDEX = re.compile(r"^(?P<name>[a-z_0-9]+)(\[(?P<i>\d+)\])?$")


def _field_type(cls: type, name: str) -> Any:
    return typing.get_type_hints(cls)[name]


def _resolve(sc: scn.Scenario, path: str, source: Path | None,
             key: str) -> tuple[str, str, int | None, Any]:
    """(table, field, index or None, field type) of a parameter path, or CampaignError."""
    parts = path.split(".")
    if len(parts) != 2:
        raise CampaignError(f"'{path}' is not a scenario parameter 'table.field' "
                            "(e.g. sensor.read_noise_dn)", path=source, field=key)
    table, leaf = parts
    m = _INDEX.match(leaf)
    tables = {f.name for f in dataclasses.fields(scn.Scenario)}
    if table not in tables or m is None:
        raise CampaignError(f"unknown scenario parameter '{path}' (tables: "
                            f"{', '.join(sorted(tables))})", path=source, field=key)
    sub = getattr(sc, table)
    fname = m.group("name")
    names = {f.name for f in dataclasses.fields(sub)}
    if fname not in names:
        raise CampaignError(f"unknown scenario parameter '{path}' (fields of [{table}]: "
                            f"{', '.join(sorted(names))})", path=source, field=key)
    tp = _field_type(type(sub), fname)
    index = None
    if m.group("i") is not None:
        if typing.get_origin(tp) is not tuple:
            raise CampaignError(f"'{table}.{fname}' is not an array: no index", path=source,
                                field=key)
        index = int(m.group("i"))
        n = len(getattr(sub, fname))
        if index >= n:
            raise CampaignError(f"index {index} is out of range for '{table}.{fname}' "
                                f"({n} values)", path=source, field=key)
    elif typing.get_origin(tp) is tuple or dataclasses.is_dataclass(tp):
        raise CampaignError(f"'{path}' is not a scalar: disperse one element, "
                            f"'{path}[0]'", path=source, field=key)
    return table, fname, index, tp


def get_parameter(sc: scn.Scenario, path: str, source: Path | None = None,
                  key: str | None = None) -> Any:
    """The scalar at ``path`` ("table.field" or "table.field[i]") of a scenario."""
    table, fname, index, _ = _resolve(sc, path, source, key or path)
    v = getattr(getattr(sc, table), fname)
    return v if index is None else v[index]


def set_parameter(sc: scn.Scenario, path: str, value: Any, source: Path | None = None,
                  key: str | None = None) -> scn.Scenario:
    """A copy of ``sc`` with the scalar at ``path`` ("table.field" or "table.field[i]") replaced.

    The value is converted like a scenario TOML value (an int where the field is an int, ...).

    Raises:
        CampaignError: unknown table or field, an index into a non-array, a value of the wrong type.
    """
    key = key or path
    table, fname, index, tp = _resolve(sc, path, source, key)
    sub = getattr(sc, table)
    if index is not None:
        cur = list(scn._to_toml_value(getattr(sub, fname)))
        cur[index] = value
        value = cur
    try:
        new_value = scn._convert(_plain(value), tp, source, key)
    except ConfigError as exc:
        raise CampaignError(f"cannot set '{path}': {exc}", path=source, field=key) from None
    return dataclasses.replace(sc, **{table: dataclasses.replace(sub, **{fname: new_value})})


def _plain(value: Any) -> Any:
    """numpy scalars (and lists of them) as Python values, for the scenario's type checks."""
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, list):
        return [_plain(v) for v in value]
    return value


def _param_rng(seed: int, name: str) -> np.random.Generator:
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, zlib.crc32(name.encode("utf-8"))])


def check_distribution(spec: Any, source: Path | None, key: str) -> None:
    """Raise unless ``spec`` is a fixed value or a drawable distribution table."""
    if not isinstance(spec, dict):
        return
    if len(spec) != 1:
        raise CampaignError(f"a distribution is one of {', '.join(DISTRIBUTIONS)} with its "
                            f"arguments, got {sorted(spec)}", path=source, field=key)
    (kind, args), = spec.items()
    if kind not in DISTRIBUTIONS:
        raise CampaignError(f"unknown distribution '{kind}' (known: {', '.join(DISTRIBUTIONS)})",
                            path=source, field=key)
    if not isinstance(args, list) or not args:
        raise CampaignError(f"{kind} needs an array of arguments", path=source, field=key)
    if kind == "choice":
        return
    if len(args) != 2 or not all(isinstance(a, (int, float)) and not isinstance(a, bool)
                                 and math.isfinite(a) for a in args):
        raise CampaignError(f"{kind} needs two finite numbers, got {args!r}", path=source,
                            field=key)
    a, b = args
    if kind in ("normal", "lognormal") and b < 0:
        raise CampaignError(f"{kind}: sigma must not be negative, got {b}", path=source, field=key)
    if kind in ("uniform", "integers") and b < a:
        raise CampaignError(f"{kind}: need lo <= hi, got {args!r}", path=source, field=key)
    if kind == "integers" and not (float(a).is_integer() and float(b).is_integer()):
        raise CampaignError(f"integers needs integer bounds, got {args!r}", path=source,
                            field=key)


def draw(spec: Any, seed: int, name: str) -> Any:
    """One value of a (checked) distribution for ``seed``; a fixed value is returned as is."""
    if not isinstance(spec, dict):
        return spec
    (kind, args), = spec.items()
    rng = _param_rng(seed, name)
    if kind == "normal":
        return float(rng.normal(args[0], args[1]))
    if kind == "lognormal":
        return float(rng.lognormal(args[0], args[1]))
    if kind == "uniform":
        return float(rng.uniform(args[0], args[1]))
    if kind == "integers":
        return int(rng.integers(int(args[0]), int(args[1]), endpoint=True))
    return args[int(rng.integers(len(args)))]


# --------------------------------------------------------------------------------------------
# Files and presets

_CAMPAIGN_KEYS = {"name", "frames", "modes", "renderer", "reference", "description", "navigation",
                  "save_sequences"}
_RUN_KEYS = {"preset", "scenario", "seeds", "n_seeds", "first_seed", "frames", "days",
             "dispersions", "name"}


def _positive_int(v: Any, source: Path | None, key: str) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
        raise CampaignError(f"expected a positive integer, got {v!r}", path=source, field=key)
    return v


def _base_scenario(block: dict, source: Path | None, key: str) -> tuple[str, scn.Scenario]:
    if ("preset" in block) == ("scenario" in block):
        raise CampaignError("give either preset = NAME or scenario = FILE", path=source,
                            field=key)
    if "preset" in block:
        name = block["preset"]
        if not isinstance(name, str) or name not in scn.PRESET_NAMES:
            raise CampaignError(f"unknown preset {name!r} (known: {', '.join(scn.PRESET_NAMES)})",
                                path=source, field=f"{key}.preset")
        return name, scn.preset_scenario(name)
    file = block["scenario"]
    if not isinstance(file, str):
        raise CampaignError("expected a file name", path=source, field=f"{key}.scenario")
    p = Path(file)
    if not p.is_absolute() and source is not None:
        p = source.parent / p
    try:
        return p.stem, scn.load_scenario(p)
    except ConfigError as exc:
        raise CampaignError(f"scenario: {exc}", path=source, field=f"{key}.scenario") from None


def _seeds(block: dict, sc: scn.Scenario, source: Path | None, key: str) -> list[int]:
    if "seeds" in block:
        if "n_seeds" in block:
            raise CampaignError("give seeds or n_seeds, not both", path=source, field=key)
        seeds = block["seeds"]
        if (not isinstance(seeds, list) or not seeds
                or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0
                           for s in seeds)):
            raise CampaignError("expected a non-empty array of non-negative integers",
                                path=source, field=f"{key}.seeds")
        if len(set(seeds)) != len(seeds):
            raise CampaignError("seeds repeat", path=source, field=f"{key}.seeds")
        return list(seeds)
    if "n_seeds" in block:
        n = _positive_int(block["n_seeds"], source, f"{key}.n_seeds")
        first = block.get("first_seed", 1)
        if isinstance(first, bool) or not isinstance(first, int) or first < 0:
            raise CampaignError("expected a non-negative integer", path=source,
                                field=f"{key}.first_seed")
        return list(range(first, first + n))
    return [sc.sequence.seed]


def campaign_from_dict(doc: dict, source: Path | None = None, name: str = "campaign",
                       frames: int | None = None) -> CampaignSpec:
    """Build and validate a campaign from a parsed TOML document.

    Args:
        doc: the document.
        source: the file, for messages and relative scenario paths.
        name: default campaign name.
        frames: frames per run overriding the file's (command line), or None.

    Raises:
        CampaignError: naming the file and the key.
    """
    for k in doc:
        if k not in ("campaign", "run"):
            raise CampaignError(f"unknown table '{k}' (expected [campaign] and [[run]])",
                                path=source, field=k)
    head = doc.get("campaign", {})
    if not isinstance(head, dict):
        raise CampaignError("expected a table", path=source, field="campaign")
    for k in head:
        if k not in _CAMPAIGN_KEYS:
            raise CampaignError(f"unknown key 'campaign.{k}' (known: "
                                f"{', '.join(sorted(_CAMPAIGN_KEYS))})", path=source,
                                field=f"campaign.{k}")
    modes = head.get("modes", list(MODES))
    if (not isinstance(modes, list) or not modes or any(m not in MODES for m in modes)
            or len(set(modes)) != len(modes)):
        raise CampaignError(f"expected distinct modes among {', '.join(MODES)}, got {modes!r}",
                            path=source, field="campaign.modes")
    renderer = head.get("renderer", "fast")
    if renderer not in RENDERERS:
        raise CampaignError(f"'{renderer}' is not one of {', '.join(RENDERERS)}", path=source,
                            field="campaign.renderer")
    head_frames = frames
    if head_frames is None and "frames" in head:
        head_frames = _positive_int(head["frames"], source, "campaign.frames")
    blocks = doc.get("run")
    if not isinstance(blocks, list) or not blocks:
        raise CampaignError("a campaign needs at least one [[run]]", path=source, field="run")

    runs: list[RunSpec] = []
    params: list[str] = []
    ids: set[str] = set()
    for b, block in enumerate(blocks):
        key = f"run[{b}]"
        if not isinstance(block, dict):
            raise CampaignError("expected a table", path=source, field=key)
        for k in block:
            if k not in _RUN_KEYS:
                raise CampaignError(f"unknown key '{k}' (known: {', '.join(sorted(_RUN_KEYS))})",
                                    path=source, field=f"{key}.{k}")
        label, base = _base_scenario(block, source, key)
        label = block.get("name", label)
        if not isinstance(label, str) or not label:
            raise CampaignError("expected a non-empty string", path=source, field=f"{key}.name")
        n = frames
        if n is None and "frames" in block:
            n = _positive_int(block["frames"], source, f"{key}.frames")
        if n is None:
            n = head_frames
        disp = block.get("dispersions", {})
        if not isinstance(disp, dict):
            raise CampaignError("expected a table", path=source, field=f"{key}.dispersions")
        for pname, dspec in disp.items():
            check_distribution(dspec, source, f"{key}.dispersions.{pname}")
            # The path must exist even when no seed would reach a bad draw.
            get_parameter(base, pname, source, f"{key}.dispersions.{pname}")
            if pname not in params:
                params.append(pname)
        day_names = [d.name for d in base.campaign.days]
        want_days = block.get("days")
        if want_days is not None:
            if not day_names:
                raise CampaignError("the scenario has no campaign days", path=source,
                                    field=f"{key}.days")
            if not isinstance(want_days, list) or any(d not in day_names for d in want_days):
                raise CampaignError(f"expected days among {', '.join(day_names)}, got "
                                    f"{want_days!r}", path=source, field=f"{key}.days")
        for seed in _seeds(block, base, source, key):
            sc = scn.override(base, seed=seed, n_frames=n)
            drawn: dict[str, Any] = {}
            for pname, dspec in disp.items():
                fkey = f"{key}.dispersions.{pname}"
                value = draw(dspec, seed, pname)
                sc = set_parameter(sc, pname, value, source, fkey)
                drawn[pname] = _plain(value)
            try:
                scn.validate(sc)
            except ConfigError as exc:
                raise CampaignError(f"seed {seed}: the drawn scenario is invalid: {exc}",
                                    path=source, field=f"{key}.dispersions") from None
            run_base = f"{label}-s{seed}"
            if day_names:
                days = [(i, d) for i, d in enumerate(day_names)
                        if want_days is None or d in want_days]
            else:
                days = [(None, "")]
            for day, dname in days:
                rid = f"{run_base}-{dname}" if dname else run_base
                k2 = 2
                while rid in ids:
                    rid = f"{run_base}#{k2}" + (f"-{dname}" if dname else "")
                    k2 += 1
                ids.add(rid)
                runs.append(RunSpec(run_id=rid, preset=label, seed=seed, day=day,
                                    day_name=dname, scenario=sc, params=drawn))
    cname = head.get("name", name)
    reference = head.get("reference", "")
    if reference not in ("", "argon"):
        raise CampaignError(f"unknown reference table {reference!r} (known: argon)",
                            path=source, field="campaign.reference")
    flags = {}
    for key in ("navigation", "save_sequences"):
        flags[key] = head.get(key, False)
        if not isinstance(flags[key], bool):
            raise CampaignError(f"expected true or false, got {flags[key]!r}", path=source,
                                field=f"campaign.{key}")
    return CampaignSpec(name=str(cname), modes=tuple(modes), renderer=renderer, runs=tuple(runs),
                        parameters=tuple(params), source=source, reference=reference, **flags)


def load_campaign(path: str | Path, frames: int | None = None) -> CampaignSpec:
    """Read a campaign TOML file (see the module docstring).

    Raises:
        CampaignError: missing file, bad TOML, unknown key, preset, parameter or distribution.
    """
    path = Path(path)
    doc = read_toml(path, "campaign file", CampaignError)
    return campaign_from_dict(doc, path, name=path.stem, frames=frames)


def preset_text(name: str) -> str:
    """The TOML text of a shipped campaign."""
    return resources.files("farnav.campaign").joinpath("presets", f"{name}.toml").read_text(
        encoding="utf-8")


def preset_campaign(name: str, frames: int | None = None) -> CampaignSpec:
    """A shipped campaign (see :data:`PRESET_NAMES`).

    Raises:
        CampaignError: unknown name.
    """
    if name not in PRESET_NAMES:
        raise CampaignError(f"unknown campaign preset {name!r} (known: {', '.join(PRESET_NAMES)})",
                            field="--preset")
    doc = tomllib.loads(preset_text(name))
    return campaign_from_dict(doc, Path(f"campaign/presets/{name}.toml"), name=name,
                              frames=frames)
