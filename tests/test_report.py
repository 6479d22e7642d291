"""Tests of farnav.report and farnav.plots on hand-built sequences, including a browser check."""

from __future__ import annotations

import base64
import io
import os
import re
import shutil
import subprocess
import sys
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).parent))

from conftest_report_helpers import make_sequence, read_csv, write_csv  # noqa: E402

from farnav import plots  # noqa: E402
from farnav.cli import main as cli_main  # noqa: E402
from farnav.errors import InputError  # noqa: E402
from farnav.report import choose_frame, write_report  # noqa: E402

FIGURE_IDS = ("fig-3", "fig-5", "fig-7", "fig-8", "fig-9", "fig-frame")


class _Page(HTMLParser):
    """Collects figures (id -> list of img src, caption text, text) and element ids."""

    def __init__(self):
        super().__init__()
        self.figures: dict[str, dict] = {}
        self.ids: list[str] = []
        self.tags: list[str] = []
        self._fig: str | None = None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        self.tags.append(tag)
        if "id" in a:
            self.ids.append(a["id"])
        if tag == "figure":
            self._fig = a.get("id")
            self.figures[self._fig] = {"imgs": [], "text": ""}
        elif tag == "img" and self._fig is not None:
            self.figures[self._fig]["imgs"].append(a.get("src", ""))

    def handle_endtag(self, tag):
        if tag == "figure":
            self._fig = None

    def handle_data(self, data):
        if self._fig is not None:
            self.figures[self._fig]["text"] += data


def _parse(path: Path) -> _Page:
    p = _Page()
    p.feed(path.read_text(encoding="utf-8"))
    return p


def _decode(src: str) -> np.ndarray:
    prefix = "data:image/png;base64,"
    assert src.startswith(prefix)
    with Image.open(io.BytesIO(base64.b64decode(src[len(prefix):]))) as im:
        assert im.format == "PNG"
        return np.asarray(im.convert("L"), dtype=float)


@pytest.fixture(scope="module")
def full_report(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("full")
    n = 24
    vis = np.ones(n, bool)
    vis[15:18] = False
    found = vis.copy()
    found[16] = True  # a false target in an absent frame
    off = np.random.default_rng(4).normal(0.0, 0.7, (n, 2))
    off[6] = [7.0, 0.0]  # a wrong object
    seq = make_sequence(root / "seq", n=n, offsets_px=off, visible=vis, found=found,
                        frames=True, clusters=True)
    return write_report(seq, progress=True)


def test_report_has_all_figures_with_nonblank_pngs(full_report):
    assert full_report.name == "report.html"
    page = _parse(full_report)
    assert set(FIGURE_IDS) <= set(page.figures)
    for fid in FIGURE_IDS:
        fig = page.figures[fid]
        assert len(fig["imgs"]) == 1, fid
        px = _decode(fig["imgs"][0])
        assert px.shape[0] > 200 and px.shape[1] > 300, fid
        assert px.std() > 10.0, fid
        assert "Not available" not in fig["text"], fid
    assert "metrics" in page.ids
    assert page.tags.count("figcaption") >= len(FIGURE_IDS)


def test_report_metrics_table_has_tab2_rows(full_report):
    text = full_report.read_text(encoding="utf-8")
    table = re.search(r'<table id="metrics">(.*?)</table>', text, re.S).group(1)
    for label in ("Nr Images", "Hit Rate", "x err &lt; 1 px (RA)", "x err &lt; 2 px",
                  "y err &lt; 1 px (Dec)", "y err &lt; 2 px", "False targets (% of reported)",
                  "Attitude err median (arcsec)", "Mount err median (arcsec)"):
        assert label in table, label
    assert re.search(r"Nr Images</th><td[^>]*>24</td>", table)


def test_report_is_self_contained(full_report):
    text = full_report.read_text(encoding="utf-8")
    assert "<script" not in text and "<link" not in text
    assert not re.search(r"(src|href)=\"(?!data:)", text)
    assert "http://" not in text and "https://" not in text


def test_annotated_frame_is_the_one_with_most_clusters_among_reported(full_report):
    # Clusters per frame cycle 2..5 stars; frame 3 has the most and reports the target.
    page = _parse(full_report)
    assert "frames/00003.png" in page.figures["fig-frame"]["text"]


def test_choose_frame():
    found = np.array([0, 1, 1, 0, 1], bool)
    assert choose_frame(found, np.array([9, 3, 5, 9, 5])) == 2
    assert choose_frame(np.zeros(3, bool), np.array([1, 4, 2])) == 1


def test_report_without_truth_extras_or_clusters(tmp_path):
    seq = make_sequence(tmp_path / "bare", n=10, truth=False, results_extras=False, frames=True)
    out = write_report(seq, out_path=tmp_path / "out" / "r.html", progress=False)
    assert out == tmp_path / "out" / "r.html"
    page = _parse(out)
    for fid in ("fig-3", "fig-7", "fig-8", "fig-frame"):
        assert len(page.figures[fid]["imgs"]) == 1, fid
        assert _decode(page.figures[fid]["imgs"][0]).std() > 10.0, fid
    for fid in ("fig-5", "fig-9"):
        assert page.figures[fid]["imgs"] == [], fid
        assert "Not available" in page.figures[fid]["text"], fid
    assert "metrics" not in page.ids
    assert "no clusters.csv" in page.figures["fig-frame"]["text"]


def test_report_missing_frame_file_says_not_available(tmp_path):
    seq = make_sequence(tmp_path / "s", n=6)
    page = _parse(write_report(seq, progress=False))
    assert page.figures["fig-frame"]["imgs"] == []
    assert "frame file is missing" in page.figures["fig-frame"]["text"]


def test_report_ignores_unknown_columns_and_extra_files(tmp_path):
    seq = make_sequence(tmp_path / "s", n=8, frames=True)
    for name in ("results.csv", "truth.csv", "telemetry.csv"):
        header, rows = read_csv(seq / name)
        write_csv(seq / name, ["unknown_a", *header], [["?", *r] for r in rows])
    (seq / "notes.txt").write_text("extra file\n")
    page = _parse(write_report(seq, progress=False))
    assert all(len(page.figures[f]["imgs"]) == 1 for f in FIGURE_IDS)


def test_report_bad_clusters_file_is_named(tmp_path):
    seq = make_sequence(tmp_path / "s", n=4, frames=True)
    write_csv(seq / "clusters.csv", ["frame", "x", "class"], [["frames/00000.png", 1, "star"]])
    with pytest.raises(InputError) as exc:
        write_report(seq, progress=False)
    assert exc.value.path.name == "clusters.csv" and exc.value.field == "y"


def test_cli_report_writes_the_page(tmp_path, capsys):
    seq = make_sequence(tmp_path / "s", n=5, frames=True)
    assert cli_main(["-q", "report", str(seq), str(seq / "results.csv"),
                     "-o", str(tmp_path / "x.html")]) == 0
    assert capsys.readouterr().out.strip() == str(tmp_path / "x.html")
    assert (tmp_path / "x.html").stat().st_size > 10_000


def test_euler123_matches_successive_frame_rotations():
    # Build the camera axes by turning the body triad about x, then the new y, then the new z
    # with axis-angle rotations (not scipy's Euler code), and read the angles back.
    rng = np.random.default_rng(7)
    for phi, theta, psi in rng.uniform(-40.0, 40.0, size=(20, 3)):
        axes = np.eye(3)  # columns: current frame axes in body coordinates
        for k, ang in enumerate((phi, theta, psi)):
            turn = Rotation.from_rotvec(np.radians(ang) * axes[:, k])
            axes = turn.apply(axes.T).T
        # r_cam = axes^T r_body, so q_cam_from_body is the rotation with matrix axes^T.
        q_cam_from_body = Rotation.from_matrix(axes.T).as_quat()
        np.testing.assert_allclose(plots.euler123_deg(q_cam_from_body)[0], [phi, theta, psi],
                                   atol=1e-9)


def test_running_mean_matches_brute_force():
    v = np.random.default_rng(1).integers(0, 20, size=250).astype(float)
    v[[5, 40]] = np.nan
    ref = [np.nanmean(v[max(0, i - 99):i + 1]) for i in range(v.size)]
    np.testing.assert_allclose(plots.running_mean(v, 100), ref)


def test_display_stretch_ignores_roi_zeros():
    img = np.zeros((40, 50), np.uint16)
    img[10:20, 10:20] = 300
    img[15, 15] = 3000
    s = plots.display_stretch(img)
    assert s.min() == 0.0 and s.max() == pytest.approx(1.0)
    assert s[15, 15] > 0.9 and s[12, 12] < 0.2


# --------------------------------------------------------------------------------------------
# Browser
# --------------------------------------------------------------------------------------------

_PROBE = """
<script>
window.addEventListener('load', function () {
  var out = [];
  document.querySelectorAll('img').forEach(function (im) {
    var fig = im.closest('figure');
    out.push((fig ? fig.id : '?') + '=' + ((im.complete && im.naturalWidth > 0) ? 'ok' : 'broken')
             + ':' + im.naturalWidth + 'x' + im.naturalHeight);
  });
  var pre = document.createElement('pre');
  pre.id = 'img-status';
  pre.textContent = out.join(' ');
  document.body.appendChild(pre);
});
</script>
"""


def _chromium() -> str:
    for cand in ("/usr/bin/chromium", shutil.which("chromium"), shutil.which("chromium-browser")):
        if cand and Path(cand).is_file():
            return cand
    if os.environ.get("CI"):
        pytest.fail("chromium not installed (CI must install it: apt-get install chromium)")
    pytest.skip("chromium not installed: apt-get install chromium")


def _run_chromium(exe: str, profile: Path, *args: str) -> subprocess.CompletedProcess:
    cmd = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
           "--disable-background-networking", "--disable-component-update", "--disable-sync",
           f"--user-data-dir={profile}", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=False)


def test_report_renders_in_headless_chromium(full_report, tmp_path):
    exe = _chromium()
    probe_page = tmp_path / "probe.html"
    text = full_report.read_text(encoding="utf-8")
    probe_page.write_text(text.replace("</body>", _PROBE + "</body>"), encoding="utf-8")
    dom = _run_chromium(exe, tmp_path / "profile1", "--virtual-time-budget=10000",
                        "--dump-dom", probe_page.as_uri())
    m = re.search(r'<pre id="img-status">(.*?)</pre>', dom.stdout, re.S)
    assert m, f"no probe output; stderr: {dom.stderr[-2000:]}"
    status = dict(item.split("=", 1) for item in m.group(1).split())
    assert set(status) == set(FIGURE_IDS)
    for fid, s in status.items():
        assert s.startswith("ok:"), (fid, s)
        w, h = (int(v) for v in s[3:].split("x"))
        assert w > 300 and h > 200, (fid, s)

    shot = tmp_path / "shot.png"
    r = _run_chromium(exe, tmp_path / "profile2", "--window-size=1100,3000",
                      "--hide-scrollbars", f"--screenshot={shot}", full_report.as_uri())
    assert shot.is_file(), r.stderr[-2000:]
    with Image.open(shot) as im:
        px = np.asarray(im.convert("L"), dtype=float)
    assert px.shape == (3000, 1100)
    assert px.std() > 20.0 and px.min() < 50.0
