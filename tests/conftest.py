"""Shared pytest set-up: slow campaign tests are skipped when CI is set."""

import os

import pytest


def pytest_collection_modifyitems(config, items):
    if not os.environ.get("CI"):
        return
    skip_slow = pytest.mark.skip(reason="slow campaign test: skipped when CI is set")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip_slow)
