"""Radiometric visibility: its photometry, its files, and its verdicts against what the pipeline
finds in the simulated sequence of the same scenario."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest
from scipy import integrate
from scipy.stats import norm

from farnav.campaign import campaign_from_dict
from farnav.campaign.tasks import run_task
from farnav.cli import main
from farnav.config import PipelineConfig
from farnav.simulate import override, preset_scenario
from farnav.simulate.render import centred_peak_fraction
from farnav.visibility import COLUMNS, analyse_visibility, peak_snr, streak_peak_fraction


@pytest.mark.parametrize("sigma, length", [(0.9, 0.0), (0.9, 2.6), (1.4, 7.0), (0.6, 0.3)])
def test_the_streak_peak_fraction_is_the_integral_of_the_smeared_psf(sigma, length):
    def fx(u):
        return norm.cdf((0.5 - u) / sigma) - norm.cdf((-0.5 - u) / sigma)

    fy = norm.cdf(0.5 / sigma) - norm.cdf(-0.5 / sigma)
    if length == 0:
        expected = fx(0.0) * fy
        assert streak_peak_fraction(sigma, 0.0) == pytest.approx(centred_peak_fraction(sigma))
    else:
        expected = integrate.quad(fx, -length / 2, length / 2)[0] / length * fy
    assert streak_peak_fraction(sigma, length, n=64) == pytest.approx(expected, rel=2e-3)


def test_peak_snr_counts_read_background_and_shot_noise():
    snr = peak_snr(np.array([1000.0]), 0.25, background_dn=16.0, read_noise_dn=3.0,
                   gain_dn_per_e=1.0)
    assert snr[0] == pytest.approx(250.0 / math.sqrt(9.0 + 16.0 + 250.0))


def test_the_cli_writes_the_table_and_the_plot(tmp_path):
    out = tmp_path / "vis"
    assert main(["-q", "visibility", "--preset", "far-16km", str(out), "--frames", "6"]) == 0
    rows = list(csv.DictReader(open(out / "visibility.csv")))
    assert len(rows) == 6 and tuple(rows[0]) == COLUMNS
    assert (out / "visibility.png").stat().st_size > 1000
    assert all(r["target_detectable"] == "1" for r in rows)


def test_the_verdicts_agree_with_what_the_pipeline_finds():
    """Through an Earth-shadow eclipse of the target: the verdict 'target detectable' against a
    pipeline hit, 'attitude from stars possible' against the pipeline identifying at least
    attitude.n_min stars; frames after the tracker's start-up."""
    n = 140
    sc = override(preset_scenario("eclipse-intruder"), n_frames=n)
    vis = analyse_visibility(sc, None, progress=False)
    spec = campaign_from_dict({"campaign": {"frames": n, "modes": ["robust"]},
                               "run": [{"preset": "eclipse-intruder", "seeds": [12]}]})
    res = run_task(spec.runs[0], ("robust",), "fast")
    fr = res["frames"]
    settle = 10
    det = vis.column("target_detectable")[settle:]
    hit = np.asarray(fr["hit"], bool)[settle:]
    assert det.any() and (~det).any()  # the eclipse makes the verdict change
    assert np.mean(det == hit) >= 0.9
    att = vis.column("attitude_possible")[settle:]
    n_min = PipelineConfig.robust().attitude.n_min
    ident = np.asarray(fr["n_stars"])[settle:] >= n_min
    assert np.mean(att == ident) >= 0.9
