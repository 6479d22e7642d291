"""The README's results table is what ``farnav campaign`` gives today (slow: every preset,
300 frames, both modes)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from farnav.cli import main

README = Path(__file__).parents[1] / "README.md"


def readme_campaign_table(text: str) -> str:
    """The README's campaign table: from its ``| preset | mode |`` header to its last row."""
    lines = text.splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.startswith("| preset | mode |"))
    end = start
    while end < len(lines) and lines[end].startswith("|"):
        end += 1
    return "\n".join(lines[start:end])


def test_readme_table_is_found():
    table = readme_campaign_table(README.read_text(encoding="utf-8")).splitlines()
    assert len(table) == 2 + 2 * 9 and table[1].startswith("|---")


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("farnav._core") is None,
                    reason="farnav._core (Rust extension) not built")
def test_campaign_reproduces_the_readme_table(tmp_path):
    out = tmp_path / "campaign"
    assert main(["-q", "campaign", str(out), "--workers", "2"]) == 0
    got = readme_campaign_table((out / "campaign.md").read_text(encoding="utf-8"))
    want = readme_campaign_table(README.read_text(encoding="utf-8"))
    assert got == want, f"farnav campaign gives\n{got}\nthe README says\n{want}"
