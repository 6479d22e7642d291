"""Campaigns that navigate: the in-memory navigation of a task against ``farnav track`` +
``farnav navigate`` + ``farnav evaluate`` on the written sequence, the campaign key, and the
tables' navigation columns."""

from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq
import pytest

from farnav.campaign import campaign_from_dict
from farnav.campaign.navigation import NAV_FRAME_COLUMNS
from farnav.campaign.spec import CampaignError
from farnav.campaign.tasks import run_task
from farnav.cli import main

FRAMES = 40


def _spec(navigation: bool = True, modes=("robust",)):
    return campaign_from_dict({"campaign": {"frames": FRAMES, "modes": list(modes),
                                            "navigation": navigation},
                               "run": [{"preset": "argon-campaign", "days": ["day2"]}]})


def test_a_navigating_task_matches_navigate_and_evaluate_on_files(tmp_path):
    from farnav import simulate
    from farnav.evaluate import navigation_metrics
    from farnav.navigate import navigate, read_nav_csv
    from farnav.track import track_sequence

    spec = _spec()
    run = spec.runs[0]
    res = run_task(run, spec.modes, spec.renderer, navigation=True)
    seq = tmp_path / "seq"
    sim = simulate.SequenceSimulator(simulate.World(run.scenario, fast_render=True), run.day)
    simulate.engine.write_sequence(sim, seq, progress=False)
    track_sequence(seq, results_path=seq / "r.csv", mode="robust", progress=False)
    navigate(seq, results=seq / "r.csv", out=seq / "nav.csv")
    nav = read_nav_csv(seq / "nav.csv")
    fr = res["frames"]
    assert list(fr["nav_status"]) == list(nav["status"])
    np.testing.assert_array_equal(fr["nav_measurement_used"], nav["measurement_used"])
    # The CSV holds the lines of sight to 12 digits: the same estimates to far below a metre
    # (the largest difference seen on this day is 1.3e-7 of the range, 1.6 mm).
    np.testing.assert_allclose(fr["nav_range_m"], nav["range_m"], rtol=1e-6)
    np.testing.assert_allclose(fr["nav_sigma_range_m"], nav["sigma_range_m"], rtol=1e-6)
    want = navigation_metrics(seq / "nav.csv", seq / "truth.csv")
    got = res["metrics"]["robust"]
    for key, value in want.items():
        assert got[key] == pytest.approx(value, rel=1e-6, abs=1e-6), key
    # The per-frame errors are the estimate minus the truth of truth.csv.
    rerr = fr["nav_range_err_pct"]
    ok = np.isfinite(rerr)
    assert ok.sum() == want["nav_n_estimates"]
    assert np.median(np.abs(rerr[ok])) == pytest.approx(want["nav_range_err_median_pct"],
                                                        rel=1e-6)


def test_paper_mode_lines_of_sight_off_at_the_start_do_not_lock_the_filter_out():
    """Paper mode's first lines of sight on day 2 are about 7 deg off (the a-priori mount before
    star identification converges); the prior's wide covariance lets the first in, and the
    filter then rejected every good one after it (1 of 295 used, 112 % range error) until the
    lockout reran the batch at once. Without the preset's flight image effects, whose biased
    lines of sight are another matter (README)."""
    from farnav.navigate import NavConfig
    from farnav.simulate.scenario import ARGON_CLEAN_OPTICS

    spec = campaign_from_dict({"campaign": {"frames": 300, "modes": ["paper"], "navigation": True},
                               "run": [{"preset": "argon-campaign", "seeds": [23],
                                        "days": ["day2"],
                                        "dispersions": dict(ARGON_CLEAN_OPTICS)}]})
    fr = run_task(spec.runs[0], spec.modes, spec.renderer, navigation=True)["frames"]
    hit = np.asarray(fr["hit"], bool)
    found = np.asarray(fr["target_found"], bool)
    used = np.asarray(fr["nav_measurement_used"], bool)
    assert (found[:16] & ~hit[:16]).sum() >= 10  # the case: wrong lines of sight come first
    first_good = int(np.argmax(hit))
    longest = run = 0
    for h, u in zip(hit[first_good:], used[first_good:]):
        run = run + 1 if h and not u else 0 if h else run
        longest = max(longest, run)
    assert longest <= NavConfig().lockout_rejections, longest
    assert used[hit].mean() >= 0.95
    assert "reset" in list(fr["nav_status"])
    err = np.abs(np.asarray(fr["nav_range_err_pct"], float))
    assert np.median(err[len(err) // 2:]) < 5.0


def test_the_tables_carry_the_navigation_columns_and_metrics(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text(f"[campaign]\nframes = {FRAMES}\nmodes = [\"robust\"]\nnavigation = true\n"
                    "[[run]]\npreset = \"argon-campaign\"\ndays = [\"day2\"]\n")
    out = tmp_path / "out"
    assert main(["-q", "campaign", str(path), str(out), "--workers", "1"]) == 0
    frames = pq.read_table(out / "frames.parquet").to_pydict()
    runs = pq.read_table(out / "runs.parquet").to_pydict()
    for c in NAV_FRAME_COLUMNS:
        assert len(frames[c]) == FRAMES, c
    assert np.isfinite(runs["nav_range_err_median_2nd_half_pct"]).all()
    assert "## Navigation" in (out / "campaign.md").read_text()
    assert "Navigation range error" in (out / "campaign.html").read_text()


def test_without_the_key_a_campaign_does_not_navigate():
    spec = _spec(navigation=False)
    assert spec.navigation is False
    res = run_task(spec.runs[0], spec.modes, spec.renderer)
    assert not any(c.startswith("nav_") for c in res["frames"])
    assert not any(k.startswith("nav_") for k in res["metrics"]["robust"])


def test_a_navigation_key_that_is_not_a_boolean_is_refused():
    with pytest.raises(CampaignError, match="campaign.navigation"):
        campaign_from_dict({"campaign": {"navigation": "yes"},
                            "run": [{"preset": "far-16km"}]})


def test_the_argon_preset_navigates():
    from farnav.campaign import preset_campaign

    assert preset_campaign("argon", frames=5).navigation is True
