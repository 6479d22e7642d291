"""Tests of farnav.config: defaults, TOML loading with clear errors, saving, the example file."""

from __future__ import annotations

import dataclasses
import functools
import importlib
import tomllib

import numpy as np
import pytest

from farnav.config import (AberrationConfig, AttitudeConfig, ColdStartConfig, DetectConfig,
                           PipelineConfig, StarIdConfig, TargetConfig, TrackConfig, example_toml,
                           load_config, save_config)
from farnav.errors import ConfigError

SECTIONS = (DetectConfig, StarIdConfig, TrackConfig, TargetConfig, AttitudeConfig,
            AberrationConfig)


def _core_or_skip():
    try:
        return importlib.import_module("farnav._core")
    except ImportError as exc:
        pytest.skip(f"farnav._core (the Rust extension) is not built: {exc}")


def _write(tmp_path, text, name="pipeline.toml"):
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def test_every_field_documents_meaning_and_default():
    for cls in SECTIONS:
        for f in dataclasses.fields(cls):
            assert f.metadata["doc"].strip(), f"{cls.__name__}.{f.name} has no doc"
            assert f.default is not dataclasses.MISSING


def test_default_is_robust_and_paper_changes_the_methods():
    assert PipelineConfig() == PipelineConfig.robust()
    r, p = PipelineConfig.robust(), PipelineConfig.paper()
    assert r.mode == "robust" and p.mode == "paper"
    assert p.starid.method == "nearest" and r.starid.method == "consensus"
    assert p.track.hotspot_method == "velocity" and r.track.hotspot_method == "evidence"
    assert p.target.method == "paper" and r.target.method == "track"
    assert p.attitude.n_min == 10
    assert PipelineConfig.for_mode("paper") == p


def test_python_defaults_equal_core_defaults_robust():
    core = _core_or_skip()
    assert PipelineConfig.robust().to_core_dict() == core.default_config("robust")


def test_python_defaults_equal_core_defaults_paper():
    core = _core_or_skip()
    assert PipelineConfig.paper().to_core_dict() == core.default_config("paper")


def test_example_toml_values_are_the_core_robust_defaults():
    core = _core_or_skip()
    cfg = PipelineConfig.from_dict(tomllib.loads(example_toml()))
    assert core.default_config(cfg.mode) == cfg.to_core_dict()


@functools.cache
def _tiny_catalog(core):
    # Building the sky index takes ~0.1 s whatever the size: once per test run.
    return core.StarCatalog(np.array([0.1, 0.2]), np.array([0.0, 0.1]), np.array([3.0, 4.0]),
                            np.array([1, 2]))


def _processor(core, config_dict):
    return core.FrameProcessor(config_dict, core.CameraModel.vbs(), _tiny_catalog(core),
                               np.array([0.0, 0.0, 0.0, 1.0]),
                               {"max_clusters": 16, "max_runs": 256, "max_stars": 16,
                                "max_hot": 16})


def test_core_resolves_a_python_config_to_the_same_values():
    core = _core_or_skip()
    cfg = dataclasses.replace(
        PipelineConfig.paper(),
        detect=DetectConfig(threshold="fixed", i1=0.02, i2=0.04, mesh_px=32),
        track=dataclasses.replace(PipelineConfig.paper().track, dp_max_px=5.5, n_min=7),
        target=TargetConfig(method="paper", confirm_frames=4, reacquire_frames=9),
        attitude=AttitudeConfig(lambda_=0.75, n_min=6))
    assert _processor(core, cfg.to_core_dict()).config == cfg.to_core_dict()


def _out_of_range_cases():
    """(dotted key, value) pairs just outside each documented bound."""
    for cls in SECTIONS:
        for f in dataclasses.fields(cls):
            m, key = f.metadata, f"{cls.SECTION}.{f.metadata.get('key') or f.name}"
            step = 1 if type(f.default) is int else 1e-9
            if m["lo"] is not None:
                yield key, m["lo"] if m["lo_open"] else m["lo"] - step
            if m["hi"] is not None:
                yield key, m["hi"] if m["hi_open"] else m["hi"] + step
    yield "detect.i2", 0.04           # < i1 = 0.05
    yield "detect.k_high", 2.0        # < k_low = 3
    yield "track.psf_ratio", 0.2      # < sharp_ratio = 0.3
    yield "target.reacquire_frames", 1  # < confirm_frames = 2


@pytest.mark.parametrize("key, value", list(_out_of_range_cases()))
def test_python_and_core_reject_the_same_out_of_range_values(key, value):
    table, name = key.split(".")
    doc = {table: {name: value}}
    with pytest.raises(ConfigError) as e:
        PipelineConfig.from_dict(doc)
    assert e.value.field == key
    core = _core_or_skip()
    d = PipelineConfig.robust().to_core_dict()
    d[table][name] = value
    with pytest.raises(ConfigError) as e:
        _processor(core, d)
    assert key in str(e.value) or e.value.field == key


def test_core_dict_uses_rust_names_and_lowercase_enums():
    d = PipelineConfig.robust().to_core_dict()
    assert list(d) == ["mode", "detect", "starid", "track", "target", "attitude", "aberration"]
    assert d["attitude"]["lambda"] == 0.9 and "lambda_" not in d["attitude"]
    assert d["detect"]["threshold"] == "auto" and d["detect"]["background"] == "local"
    assert isinstance(d["track"]["dp_max_px"], float) and isinstance(d["track"]["n_min"], int)


def test_configs_are_frozen_and_keyword_only():
    cfg = PipelineConfig.robust()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.mode = "paper"  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.track.dp_max_px = 3.0  # type: ignore[misc]
    with pytest.raises(TypeError):
        TrackConfig(1.0)  # type: ignore[misc]


def test_constructor_checks_values_and_names_the_key():
    with pytest.raises(ConfigError) as e:
        DetectConfig(i1=1.5)
    assert e.value.field == "detect.i1"
    with pytest.raises(ConfigError) as e:
        DetectConfig(i1=0.2, i2=0.1)
    assert e.value.field == "detect.i2"
    with pytest.raises(ConfigError) as e:
        AttitudeConfig(lambda_=1.0)
    assert e.value.field == "attitude.lambda"
    assert TrackConfig(dp_max_px=4).dp_max_px == 4.0
    assert isinstance(TrackConfig(dp_max_px=4).dp_max_px, float)


def test_paper_mode_file_overrides_field_by_field(tmp_path):
    p = _write(tmp_path, 'mode = "paper"\n[track]\ndp_max_px = 4\n[attitude]\nlambda = 0.5\n')
    cfg = load_config(p)
    paper = PipelineConfig.paper()
    assert cfg.mode == "paper"
    assert cfg.track == dataclasses.replace(paper.track, dp_max_px=4.0)
    assert cfg.attitude == dataclasses.replace(paper.attitude, lambda_=0.5)
    assert cfg.detect == paper.detect and cfg.starid == paper.starid


def test_file_without_mode_is_robust_and_mode_argument_wins(tmp_path):
    p = _write(tmp_path, "[starid]\nmag_limit = 6.5\n")
    assert load_config(p) == dataclasses.replace(
        PipelineConfig.robust(), starid=StarIdConfig(mag_limit=6.5))
    cfg = load_config(p, mode="paper")
    assert cfg.mode == "paper" and cfg.starid.method == "nearest"
    assert cfg.starid.mag_limit == 6.5
    assert load_config(_write(tmp_path, 'mode = "paper"\n', "b.toml"), mode="robust").mode \
        == "robust"


@pytest.mark.parametrize("text, key, words", [
    ("[tracking]\ndp_max_px = 3\n", "tracking", "unknown"),
    ("[track]\ndp_max = 3\n", "track.dp_max", "unknown"),
    ('[track]\ndp_max_px = "big"\n', "track.dp_max_px", "number"),
    ("[track]\ndp_max_px = -1.0\n", "track.dp_max_px", "> 0"),
    ("[track]\ndp_max_px = nan\n", "track.dp_max_px", "finite"),
    ("[track]\nn_min = 2.5\n", "track.n_min", "integer"),
    ("[track]\nn_min = -1\n", "track.n_min", "outside"),
    ("[track]\nn_min = true\n", "track.n_min", "number"),
    ("[aberration]\nenabled = 1\n", "aberration.enabled", "true or false"),
    ('[starid]\nmethod = "magic"\n', "starid.method", "'nearest'"),
    ("[attitude]\nlambda = 1.0\n", "attitude.lambda", "< 1.0"),
    ("[detect]\ni1 = 0.3\ni2 = 0.2\n", "detect.i2", ">= I1"),
    ("[target]\nmin_confidence = 1.5\n", "target.min_confidence", "<= 1.0"),
    ('mode = "fast"\n', "mode", "'paper'"),
    ("track = 3\n", "track", "table"),
])
def test_bad_values_name_the_file_and_the_key(tmp_path, text, key, words):
    p = _write(tmp_path, text)
    with pytest.raises(ConfigError) as e:
        load_config(p)
    assert e.value.path == p and e.value.field == key
    msg = str(e.value)
    assert str(p) in msg and f"'{key}'" in msg and words in msg


def test_unreadable_toml_names_the_file_line_and_column(tmp_path):
    p = _write(tmp_path, '[track]\ndp_max_px = 3\nw_p = = 2\n')
    with pytest.raises(ConfigError) as e:
        load_config(p)
    msg = str(e.value)
    assert str(p) in msg and "line 3" in msg and "column" in msg


def test_missing_config_file(tmp_path):
    with pytest.raises(ConfigError, match="missing"):
        load_config(tmp_path / "nope.toml")


def test_save_load_round_trip_is_exact_and_atomic(tmp_path):
    cfg = dataclasses.replace(
        PipelineConfig.paper(),
        detect=DetectConfig(threshold="fixed", i1=0.031, i2=0.07, background="global"),
        track=TrackConfig(dp_max_px=5.5, n_min=7, hotspot_method="user_list_only"),
        attitude=AttitudeConfig(lambda_=0.75, n_min=6, estimate=False),
        aberration=AberrationConfig(orbital=False))
    p = tmp_path / "out" / "cfg.toml"
    save_config(cfg, p)
    assert load_config(p) == cfg
    assert [q.name for q in p.parent.iterdir()] == ["cfg.toml"]
    save_config(PipelineConfig.robust(), p)
    assert load_config(p) == PipelineConfig.robust()


def test_atomic_writes_get_the_permissions_of_a_plain_open(tmp_path):
    # mkstemp makes owner-only files; outputs must be readable as any file the user writes.
    from farnav.spec import atomic_write

    plain = tmp_path / "plain.txt"
    plain.write_text("x")
    for mode, data in (("w", "text"), ("wb", b"bytes")):
        out = tmp_path / f"atomic-{mode}"
        with atomic_write(out, mode) as fh:
            fh.write(data)
        assert out.stat().st_mode & 0o777 == plain.stat().st_mode & 0o777


def test_example_toml_is_complete_commented_and_loads_back(tmp_path):
    text = example_toml()
    doc = tomllib.loads(text)
    assert load_config(_write(tmp_path, text)) == PipelineConfig.robust()
    for cls in SECTIONS:
        table = doc[cls.SECTION]
        keys = [f.metadata.get("key") or f.name for f in dataclasses.fields(cls)]
        assert list(table) == keys
    for word in ("I1", "I2", "auto", "omega_p", "omega_s", "Delta p_max", "Delta s_max",
                 "N_min", "v_min", "n_min", "lambda", "magnitude", "Match radius",
                 "aberration", "mode"):
        assert word in text, word
    # Every key line is preceded by a comment line.
    lines = text.splitlines()
    for i, line in enumerate(lines):
        if "=" in line and not line.startswith("#") and not line.startswith("mode"):
            assert lines[i - 1].startswith("#"), line


# ---- the [cold_start] table (the ground segment's, beside the core's tables) ----

def test_cold_start_table_loads_and_round_trips(tmp_path):
    p = _write(tmp_path, "[cold_start]\ngate_px = 4.5\nvote_frames = 9\nenabled = false\n")
    cfg = load_config(p)
    assert cfg.cold_start == ColdStartConfig(gate_px=4.5, vote_frames=9, enabled=False)
    assert "cold_start" not in cfg.to_core_dict()  # the core's own tables only
    assert cfg.cold_start.filter_dict()["gate_px"] == 4.5
    out = tmp_path / "saved.toml"
    save_config(cfg, out)
    assert load_config(out) == cfg
    assert "[cold_start]" in example_toml()


@pytest.mark.parametrize("text, key", [
    ("[cold_start]\ngate_px = -1.0\n", "cold_start.gate_px"),
    ("[cold_start]\nvote_frame = 3\n", "cold_start.vote_frame"),
    ("[cold_start]\ncore_trust_stars = 2.5\n", "cold_start.core_trust_stars"),
    ("[cold_start]\nenabled = 1\n", "cold_start.enabled"),
    ("cold_start = 3\n", "cold_start"),
])
def test_bad_cold_start_field_names_the_file_and_the_key(tmp_path, text, key):
    p = _write(tmp_path, text)
    with pytest.raises(ConfigError) as e:
        load_config(p)
    assert e.value.path == p and e.value.field == key
    assert str(p) in str(e.value) and f"'{key}'" in str(e.value)


def test_bad_cold_start_field_exits_2_naming_file_and_field(tmp_path, capsys):
    from farnav.cli import main

    p = _write(tmp_path, "[cold_start]\nmount_sigma0_deg = 0.0\n")
    # The config is read before the sequence, which need not exist.
    rc = main(["-q", "track", str(tmp_path / "seq"), "--config", str(p)])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert err.startswith("farnav: error: ")
    assert str(p) in err and "cold_start.mount_sigma0_deg" in err
