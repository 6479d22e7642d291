"""Pipeline configuration: frozen dataclasses mirroring ``farnav-core``'s ``PipelineConfig``.

Every field has the name of the Rust field (except ``AttitudeConfig.lambda_``, spelled
``lambda`` in TOML and in the core dict, because ``lambda`` is a Python keyword), and its
meaning, unit and default in the field's ``doc`` metadata, which :func:`example_toml` prints.
Enumerations are lowercase strings, as in the core dict.

A TOML file is read with :func:`load_config`: ``mode = "paper"`` (or ``"robust"``, the default)
picks the defaults of that composition, then each ``[table]`` of the file overrides field by
field. Unknown keys, wrong types and out-of-range values raise :class:`~farnav.errors.ConfigError`
naming the file and the key (``track.dp_max_px``).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import tomli_w

from .errors import ConfigError
from .spec import atomic_write, read_toml

MODES = ("paper", "robust")
_U32_MAX = 2**32 - 1


class _Invalid(Exception):
    """A value that fails its check; carries the dotted key and the reason."""

    def __init__(self, key: str, reason: str):
        super().__init__(reason)
        self.key = key
        self.reason = reason


def _param(default: Any, doc: str, *, lo: float | None = None, hi: float | None = None,
           lo_open: bool = False, hi_open: bool = False, choices: tuple[str, ...] | None = None,
           key: str | None = None) -> Any:
    """A config field with its documentation and admissible range in the metadata.

    ``lo``/``hi`` are inclusive bounds unless ``lo_open``/``hi_open``; ``choices`` lists the
    values of a string enum; ``key`` is the TOML / core name when it differs from the attribute.
    """
    return field(default=default, metadata={
        "doc": doc, "lo": lo, "hi": hi, "lo_open": lo_open, "hi_open": hi_open,
        "choices": choices, "key": key})


def _key(f: dataclasses.Field) -> str:
    return f.metadata.get("key") or f.name


def _check_value(section: str, f: dataclasses.Field, value: Any) -> Any:
    """Type-check, coerce (int to float for float fields) and range-check one value."""
    key = f"{section}.{_key(f)}"
    kind = type(f.default)
    m = f.metadata
    if kind is bool:
        if not isinstance(value, bool):
            raise _Invalid(key, f"expected true or false, got {value!r}")
        return value
    if kind is str:
        if not isinstance(value, str):
            raise _Invalid(key, f"expected a string, got {value!r}")
        if m["choices"] and value not in m["choices"]:
            raise _Invalid(key, f"{value!r} is not one of {', '.join(map(repr, m['choices']))}")
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _Invalid(key, f"expected a number, got {value!r}")
    if kind is int:
        if not isinstance(value, int):
            raise _Invalid(key, f"expected an integer, got {value!r}")
        if not 0 <= value <= _U32_MAX:
            raise _Invalid(key, f"{value} is outside 0..{_U32_MAX}")
    else:
        value = float(value)
        if not math.isfinite(value):
            raise _Invalid(key, f"{value} is not a finite number")
    lo, hi = m["lo"], m["hi"]
    if lo is not None and (value < lo or (m["lo_open"] and value == lo)):
        raise _Invalid(key, f"{value!r} must be {'>' if m['lo_open'] else '>='} {lo!r}")
    if hi is not None and (value > hi or (m["hi_open"] and value == hi)):
        raise _Invalid(key, f"{value!r} must be {'<' if m['hi_open'] else '<='} {hi!r}")
    return value


class _Section:
    """Shared behaviour of the per-stage config dataclasses."""

    SECTION: ClassVar[str] = ""

    def __post_init__(self) -> None:
        try:
            for f in dataclasses.fields(self):
                object.__setattr__(self, f.name, _check_value(self.SECTION, f,
                                                              getattr(self, f.name)))
            self._check_together({f.name: getattr(self, f.name)
                                  for f in dataclasses.fields(self)})
        except _Invalid as exc:
            raise ConfigError(exc.reason, field=exc.key) from None

    @staticmethod
    def _check_together(v: Mapping[str, Any]) -> None:
        """Constraints between fields ``v`` (attribute name to value); raise :class:`_Invalid`."""

    def to_dict(self) -> dict[str, Any]:
        """The table as a dict with the Rust field names."""
        return {_key(f): getattr(self, f.name) for f in dataclasses.fields(self)}

    @classmethod
    def _override(cls, base: _Section, table: Any) -> _Section:
        """``base`` with the keys of a TOML table applied; raises :class:`_Invalid`."""
        if not isinstance(table, Mapping):
            raise _Invalid(cls.SECTION, f"expected a table [{cls.SECTION}], got {table!r}")
        by_key = {_key(f): f for f in dataclasses.fields(cls)}
        changes = {}
        for k, v in table.items():
            f = by_key.get(k)
            if f is None:
                raise _Invalid(f"{cls.SECTION}.{k}", "unknown key (known: "
                               f"{', '.join(by_key)})")
            changes[f.name] = _check_value(cls.SECTION, f, v)
        values = {f.name: getattr(base, f.name) for f in dataclasses.fields(cls)}
        values.update(changes)
        # Checked here, before construction, so that the error keeps its key for the caller.
        cls._check_together(values)
        return cls(**values)


@dataclass(frozen=True, kw_only=True)
class DetectConfig(_Section):
    """Cluster detection (paper 2.1, eq. 1-2): hysteresis thresholds I1 < I2, background."""

    SECTION: ClassVar[str] = "detect"

    threshold: str = _param(
        "auto", "How I1 (low) and I2 (high) are chosen: \"fixed\" uses i1, i2; \"auto\" uses "
        "B + k_low sigma and B + k_high sigma from a robust background B and noise sigma.",
        choices=("auto", "fixed"))
    i1: float = _param(0.05, "Fixed low threshold I1, intensity (value / saturation) in [0, 1].",
                       lo=0.0, hi=1.0)
    i2: float = _param(0.10, "Fixed high threshold I2, intensity in [0, 1], >= i1.",
                       lo=0.0, hi=1.0)
    k_low: float = _param(3.0, "Auto low threshold, background sigmas above B.",
                          lo=0.0, lo_open=True)
    k_high: float = _param(6.0, "Auto high threshold, background sigmas above B, >= k_low.",
                           lo=0.0, lo_open=True)
    background: str = _param(
        "local", "Background model of \"auto\": \"global\" (one level for the frame) or "
        "\"local\" (a mesh of mesh_px cells, for vignetting and stray light).",
        choices=("global", "local"))
    mesh_px: int = _param(64, "Mesh cell size of the local background, pixels.", lo=4)
    sample_step: int = _param(4, "Subsampling step of the background estimate, pixels.", lo=1)
    min_pixels: int = _param(1, "Clusters with fewer pixels are dropped, pixels.", lo=1)
    subtract_background: bool = _param(
        True, "Subtract B before the brightness centre (eq. 1) and weighted size (eq. 2).")

    @staticmethod
    def _check_together(v: Mapping[str, Any]) -> None:
        if v["i2"] < v["i1"]:
            raise _Invalid("detect.i2", f"I2 = {v['i2']!r} must be >= I1 = {v['i1']!r}")
        if v["k_high"] < v["k_low"]:
            raise _Invalid("detect.k_high",
                           f"k_high = {v['k_high']!r} must be >= k_low = {v['k_low']!r}")


@dataclass(frozen=True, kw_only=True)
class StarIdConfig(_Section):
    """Star identification (paper 2.1, eq. 4): predict catalog stars, mark clusters."""

    SECTION: ClassVar[str] = "starid"

    method: str = _param(
        "consensus", "\"nearest\": nearest cluster within match_radius_px of each predicted star "
        "(the paper); \"consensus\": vote for the offset that lands most stars on clusters, then "
        "refine (tolerates a prior attitude off by max_prior_error_deg).",
        choices=("nearest", "consensus"))
    mag_limit: float = _param(7.5, "Faintest catalog magnitude predicted in the image, Hp mag.")
    match_radius_px: float = _param(3.0, "Match radius of the nearest-neighbour step, pixels.",
                                    lo=0.0, lo_open=True)
    max_prior_error_deg: float = _param(
        1.2, "Largest a-priori attitude error the consensus search tolerates, degrees.",
        lo=0.0, hi=10.0)
    refine_radius_px: float = _param(1.5, "Tight match radius after consensus, pixels.",
                                     lo=0.0, lo_open=True)
    min_consensus: int = _param(4, "Fewest consistent matches to accept a consensus solution.",
                                lo=2)
    max_anchor_clusters: int = _param(40, "Clusters used as consensus anchors, brightest first.",
                                      lo=1, hi=256)
    max_anchor_stars: int = _param(40, "Catalog stars used as consensus anchors, brightest first.",
                                   lo=1, hi=256)


@dataclass(frozen=True, kw_only=True)
class TrackConfig(_Section):
    """Tracking (paper 2.2, eq. 5-10): optimal assignment between frames, hot spots."""

    SECTION: ClassVar[str] = "track"

    w_p: float = _param(1.0, "omega_p of eq. 9: weight of the position deviation.", lo=0.0)
    w_s: float = _param(0.5, "omega_s of eq. 9: weight of the size deviation, per intensity "
                             "unit.", lo=0.0)
    dp_max_px: float = _param(8.0, "Delta p_max: position gate, pixels; pairs farther apart "
                                   "never link.", lo=0.0, lo_open=True)
    ds_max: float = _param(5.0, "Delta s_max: size gate, intensity units of weighted size.",
                           lo=0.0, lo_open=True)
    n_min: int = _param(10, "N_min: frames of history before the hot-spot rule applies "
                            "(N > N_min), frames.", lo=0)
    v_min_px_s: float = _param(0.001, "v_min: velocity tolerance of the hot-spot rule, pixels "
                                      "per second.", lo=0.0)
    hotspot_method: str = _param(
        "evidence", "\"velocity\": N > N_min and |v| < v_min (the paper); \"evidence\": does not "
        "move with the camera, sharper than the optics, persistent; \"user_list_only\": only "
        "hotspots.csv (for target pointing).",
        choices=("velocity", "evidence", "user_list_only"))
    hot_radius_px: float = _param(1.5, "A cluster within this distance of a hot-pixel map entry "
                                       "is a hot spot, pixels.", lo=0.0)
    link: str = _param(
        "motion_model", "Link prediction: \"paper\" (eq. 7: stars propagated with the attitude "
        "change, all others at their previous centre); \"motion_model\" (per-track constant "
        "velocity in the image and in rotation-compensated coordinates, star-offset refinement).",
        choices=("paper", "motion_model"))
    ds_rel_max: float = _param(
        0.7, "Relative size gate: a pair may also link when Delta s <= ds_rel_max * max(s_i, s_j), "
        "so bright clusters are not cut by Delta s_max; 0 disables.", lo=0.0)
    dp_fast_px: float = _param(
        0.0, "Gate of a second pass for unlinked fast movers (motion_model only), pixels; 0 (or "
        "<= dp_max_px) disables it.", lo=0.0)
    static_tol_px: float = _param(0.05, "A frame-to-frame displacement at or below this is "
                                        "static, pixels.", lo=0.0)
    hot_evidence: float = _param(
        4.0, "Evidence score at which a static cluster is flagged hot (\"evidence\"): +2 per "
        "static frame when sharper than the PSF, +1 when neither sharp nor PSF-like while the "
        "stars move; any motion resets it.", lo=0.0, lo_open=True)
    sharp_ratio: float = _param(
        0.3, "Sharp when mxx + myy is below this fraction of the stars' at similar peak, (0, 1).",
        lo=0.0, hi=1.0, lo_open=True, hi_open=True)
    psf_ratio: float = _param(
        0.6, "PSF-like when mxx + myy is at least this fraction of the stars', [sharp_ratio, 1].",
        lo=0.0, hi=1.0)
    inertial_tol_px: float = _param(
        0.5, "An unidentified track whose displacement relative to where a star would have gone "
        "stays below this moves like a star, pixels per frame.", lo=0.0)
    jitter_min_px: float = _param(
        0.15, "Attitude jitter (change of the predicted star displacement between frames) above "
        "which a static cluster is evidence of a hot pixel, pixels.", lo=0.0)

    @staticmethod
    def _check_together(v: Mapping[str, Any]) -> None:
        if v["w_p"] + v["w_s"] <= 0.0:
            raise _Invalid("track.w_p", "w_p + w_s must be > 0 (eq. 9 divides by it)")
        if v["psf_ratio"] < v["sharp_ratio"]:
            raise _Invalid("track.psf_ratio", f"psf_ratio = {v['psf_ratio']!r} must be >= "
                           f"sharp_ratio = {v['sharp_ratio']!r}")


@dataclass(frozen=True, kw_only=True)
class TargetConfig(_Section):
    """Target selection (paper 2.3, eq. 11-13, or the robust track-based target)."""

    SECTION: ClassVar[str] = "target"

    method: str = _param(
        "track", "\"paper\": eq. 11-13, every frame on its own; \"track\": a confirmed track with "
        "a motion model, coasting and a confidence.", choices=("paper", "track"))
    confirm_frames: int = _param(2, "Frames a candidate must persist before it is reported.",
                                 lo=1)
    coast_frames: int = _param(3, "Frames a confirmed target may be coasted without a cluster.",
                               lo=0)
    report_coasted: bool = _param(False, "Report coasted (predicted) positions as targets.")
    gate_px: float = _param(6.0, "Gate around the predicted target position, pixels.",
                            lo=0.0, lo_open=True)
    min_confidence: float = _param(0.5, "Reports below this confidence are withheld, [0, 1].",
                                   lo=0.0, hi=1.0)
    reacquire_frames: int = _param(
        50, "After the target was lost, a candidate that disagrees with its extrapolated "
        "position or image speed must persist this many frames, >= confirm_frames.", lo=1)

    @staticmethod
    def _check_together(v: Mapping[str, Any]) -> None:
        if v["reacquire_frames"] < v["confirm_frames"]:
            raise _Invalid("target.reacquire_frames",
                           f"reacquire_frames = {v['reacquire_frames']} must be >= "
                           f"confirm_frames = {v['confirm_frames']}")


@dataclass(frozen=True, kw_only=True)
class AttitudeConfig(_Section):
    """Camera attitude (paper 2.4, eq. 14-17): q-method, mount filter."""

    SECTION: ClassVar[str] = "attitude"

    estimate: bool = _param(True, "Refine the camera mount from identified stars.")
    n_min: int = _param(4, "n_min: fewest identified stars for an attitude update.",
                        lo=2)
    lambda_: float = _param(
        0.9, "lambda of eq. 16: weight of the previous mount estimate, [0, 1); larger smooths "
        "more.", lo=0.0, hi=1.0, hi_open=True, key="lambda")
    max_residual_px: float = _param(2.0, "Largest star residual after the fit for the solution "
                                         "to be accepted, pixels.", lo=0.0, lo_open=True)


@dataclass(frozen=True, kw_only=True)
class AberrationConfig(_Section):
    """Aberration correction (paper 2.5, eq. 18-24)."""

    SECTION: ClassVar[str] = "aberration"

    enabled: bool = _param(True, "Apply any aberration correction (off: identity).")
    annual: bool = _param(True, "Include the annual term (Earth about the Sun, eq. 19).")
    orbital: bool = _param(True, "Include the orbital term from telemetry v_j2000 (eq. 18).")


_SECTIONS: dict[str, type[_Section]] = {
    "detect": DetectConfig, "starid": StarIdConfig, "track": TrackConfig,
    "target": TargetConfig, "attitude": AttitudeConfig, "aberration": AberrationConfig,
}
"""The tables of the core's ``PipelineConfig`` (:meth:`PipelineConfig.to_core_dict`)."""


@dataclass(frozen=True, kw_only=True)
class ColdStartConfig(_Section):
    """Cold start (robust mode only): lost-in-space identification and the sparse-star mount
    filter that aid the core (farnav.lost_in_space; the filter is farnav-core's sparse_mount)."""

    SECTION: ClassVar[str] = "cold_start"

    enabled: bool = _param(True, "Run lost-in-space on frames without attitude and to check the "
                                 "mount.")
    min_matches: int = _param(5, "Fewest matched stars for a lost-in-space solution to be "
                                 "trusted.", lo=1)
    mount_check_px: float = _param(
        5.0, "A lost-in-space mount that moves the image by more than this from the current "
        "estimate replaces it, pixels.", lo=0.0)
    check_frames: int = _param(3, "Frames in a row with clusters but no star identified before "
                                  "the mount is checked again by lost-in-space.", lo=1)
    stack_frames: int = _param(6, "Frames of the telemetry-joined stack tried when one frame "
                                  "alone does not solve.", lo=1)
    stack_merge_px: float = _param(3.0, "Sightings of one star in the stack closer than this "
                                        "merge, pixels.", lo=0.0)
    centroid_sigma_px: float = _param(0.3, "Centroid noise of an identified star in the mount "
                                           "filter, pixels.", lo=0.0, lo_open=True)
    mount_sigma0_deg: float = _param(0.5, "A-priori 1-sigma uncertainty of the camera.toml "
                                          "mount, degrees.", lo=0.0, lo_open=True)
    lis_sigma_arcsec: float = _param(60.0, "Uncertainty of a mount from one lost-in-space "
                                           "solution, arcsec.", lo=0.0, lo_open=True)
    mount_drift_arcsec: float = _param(0.2, "Random walk of the mount per frame with stars "
                                            "(thermal drift), arcsec.", lo=0.0)
    vote_frames: int = _param(12, "Frames whose candidate star offsets vote for a mount shift "
                                  "when no star is identified.", lo=1, hi=1024)
    vote_radius_px: float = _param(60.0, "Largest offset between a predicted star and a "
                                         "cluster that votes, pixels.", lo=0.0, lo_open=True,
                                   hi=1000.0)
    vote_stars: int = _param(6, "Predicted stars per frame that vote, the brightest in the "
                                "field.", lo=1, hi=1024)
    vote_min: int = _param(8, "Fewest votes for a mount shift to be taken.")
    vote_min_frames: int = _param(4, "Fewest frames those votes come from.")
    gate_px: float = _param(3.0, "An identified star farther than this from its prediction (and "
                                 "than three sigma of the mount) does not update the mount "
                                 "filter, pixels.", lo=0.0)
    core_trust_stars: int = _param(8, "Fewest identified stars for the core's own mount update "
                                      "to be taken (below, the sparse-star filter alone updates "
                                      "the mount).")

    _FILTER_KEYS: ClassVar[tuple[str, ...]] = (
        "centroid_sigma_px", "mount_sigma0_deg", "mount_drift_arcsec", "gate_px",
        "core_trust_stars", "check_frames", "vote_frames", "vote_radius_px", "vote_stars",
        "vote_min", "vote_min_frames")

    def filter_dict(self) -> dict[str, Any]:
        """The keys of the core's sparse-star mount filter (``farnav._core.SparseMountFilter``)."""
        return {k: getattr(self, k) for k in self._FILTER_KEYS}


_GROUND_SECTIONS: dict[str, type[_Section]] = {"cold_start": ColdStartConfig}
"""Tables of the ground segment's stages, beside the core's."""

_ALL_SECTIONS: dict[str, type[_Section]] = {**_SECTIONS, **_GROUND_SECTIONS}


@dataclass(frozen=True, kw_only=True)
class PipelineConfig:
    """Every parameter of the pipeline; defaults are those of :meth:`robust`.

    Attributes:
        mode: ``"robust"`` (default) or ``"paper"``: the composition the defaults come from.
        detect: cluster detection (I1, I2 or auto).
        starid: star identification (magnitude limit, match radius).
        track: tracking (omega_p, omega_s, Delta p_max, Delta s_max, N_min, v_min).
        target: target selection.
        attitude: attitude estimation (n_min, lambda).
        aberration: aberration correction on/off.
        cold_start: the cold start's lost-in-space and sparse-star mount filter (robust mode).
    """

    mode: str = "robust"
    detect: DetectConfig = field(default_factory=DetectConfig)
    starid: StarIdConfig = field(default_factory=StarIdConfig)
    track: TrackConfig = field(default_factory=TrackConfig)
    target: TargetConfig = field(default_factory=TargetConfig)
    attitude: AttitudeConfig = field(default_factory=AttitudeConfig)
    aberration: AberrationConfig = field(default_factory=AberrationConfig)
    cold_start: ColdStartConfig = field(default_factory=ColdStartConfig)

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"{self.mode!r} is not one of 'paper', 'robust'", field="mode")
        for name, cls in _ALL_SECTIONS.items():
            if not isinstance(getattr(self, name), cls):
                raise ConfigError(f"expected a {cls.__name__}", field=name)

    @classmethod
    def robust(cls) -> PipelineConfig:
        """farnav's robust composition (the default)."""
        return cls()

    @classmethod
    def paper(cls) -> PipelineConfig:
        """The paper's method: nearest-neighbour star marking, velocity hot spots, eq. 11-13
        target, n_min = 10."""
        return cls(
            mode="paper",
            detect=DetectConfig(background="global"),
            starid=StarIdConfig(method="nearest"),
            track=TrackConfig(hotspot_method="velocity", link="paper", ds_rel_max=0.0,
                              dp_fast_px=0.0),
            target=TargetConfig(method="paper"),
            attitude=AttitudeConfig(n_min=10),
            aberration=AberrationConfig(),
        )

    @classmethod
    def for_mode(cls, mode: str) -> PipelineConfig:
        """The defaults of ``mode`` (``"paper"`` or ``"robust"``)."""
        if mode not in MODES:
            raise ConfigError(f"{mode!r} is not one of 'paper', 'robust'", field="mode")
        return cls.paper() if mode == "paper" else cls.robust()

    def to_core_dict(self) -> dict[str, Any]:
        """Nested dict with the Rust field names, for ``farnav._core.FrameProcessor``."""
        d: dict[str, Any] = {"mode": self.mode}
        for name in _SECTIONS:
            d[name] = getattr(self, name).to_dict()
        return d

    def to_dict(self) -> dict[str, Any]:
        """Every table (the core's and the ground segment's), as :func:`save_config` writes."""
        d = self.to_core_dict()
        for name in _GROUND_SECTIONS:
            d[name] = getattr(self, name).to_dict()
        return d

    @classmethod
    def from_dict(cls, doc: Mapping[str, Any], *, mode: str | None = None,
                  path: str | Path | None = None) -> PipelineConfig:
        """Build from a TOML-like nested dict: the defaults of its ``mode`` (or of ``mode``
        when given, which wins), overridden table by table.

        Raises:
            ConfigError: unknown table or key, wrong type or out-of-range value; names
                ``path`` and the dotted key.
        """
        try:
            file_mode = doc.get("mode", "robust")
            if not isinstance(file_mode, str) or file_mode not in MODES:
                raise _Invalid("mode", f"{file_mode!r} is not one of 'paper', 'robust'")
            if mode is not None and mode not in MODES:
                raise _Invalid("mode", f"{mode!r} is not one of 'paper', 'robust'")
            base = cls.for_mode(mode or file_mode)
            tables = {}
            for k, v in doc.items():
                if k == "mode":
                    continue
                if k not in _ALL_SECTIONS:
                    raise _Invalid(k, "unknown key or table (known: mode, "
                                   f"{', '.join(_ALL_SECTIONS)})")
                tables[k] = _ALL_SECTIONS[k]._override(getattr(base, k), v)
        except _Invalid as exc:
            raise ConfigError(exc.reason, path=path, field=exc.key) from None
        return dataclasses.replace(base, **tables)


def load_config(path: str | Path, *, mode: str | None = None) -> PipelineConfig:
    """Read a pipeline TOML file.

    Args:
        path: the TOML file.
        mode: overrides the file's ``mode`` (picks the defaults the file's tables override).

    Raises:
        ConfigError: the file is missing or not valid TOML (with the parser's line and column),
            or a key is unknown, of the wrong type or out of range (named as ``table.key``).
    """
    path = Path(path)
    doc = read_toml(path, "config file")
    return PipelineConfig.from_dict(doc, mode=mode, path=path)


def save_config(config: PipelineConfig, path: str | Path) -> None:
    """Write ``config`` as TOML, atomically; :func:`load_config` reads it back unchanged."""
    text = tomli_w.dumps(config.to_dict())
    with atomic_write(path) as fh:
        fh.write(text)


def _wrap(text: str, width: int = 96) -> list[str]:
    lines, line = [], ""
    for word in text.split():
        if line and len(line) + 1 + len(word) > width - 2:
            lines.append(line)
            line = word
        else:
            line = f"{line} {word}" if line else word
    if line:
        lines.append(line)
    return [f"# {ln}" for ln in lines]


def example_toml() -> str:
    """A fully commented pipeline TOML with every parameter at its robust default.

    Each key is preceded by its meaning and unit, and by the paper-mode default where that
    differs. :func:`load_config` reads the text back to :meth:`PipelineConfig.robust`.
    """
    robust, paper = PipelineConfig.robust(), PipelineConfig.paper()
    out = [
        "# farnav pipeline configuration (farnav track SEQUENCE --config THIS.toml).",
        "#",
        "# mode picks the defaults: \"robust\" (farnav's composition) or \"paper\" (the method as",
        "# published by Benninghoff et al.). Every key below then overrides one field of those",
        "# defaults; delete a key to keep the mode's default. Unknown keys are an error.",
        "# Intensities are pixel value / saturation (camera.toml), in [0, 1].",
        "",
        f"mode = \"{robust.mode}\"",
    ]
    for name, cls in _ALL_SECTIONS.items():
        section_r, section_p = getattr(robust, name), getattr(paper, name)
        out += ["", *_wrap(cls.__doc__.strip()), f"[{name}]"]
        for f in dataclasses.fields(cls):
            value, pvalue = getattr(section_r, f.name), getattr(section_p, f.name)
            doc = f.metadata["doc"]
            if pvalue != value:
                doc += f" Paper mode: {tomli_w.dumps({'v': pvalue})[4:].strip()}."
            out += _wrap(doc)
            out.append(tomli_w.dumps({_key(f): value}).strip())
    return "\n".join(out) + "\n"
