"""Test-wide settings: tests never write outside their temporary folders."""

import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture(autouse=True, scope="session")
def _feature_cache_in_tmp(tmp_path_factory):
    # The frozen backbone's feature cache defaults to ~/.cache/resvla.
    os.environ["RESVLA_CACHE_DIR"] = str(tmp_path_factory.mktemp("feature-cache"))
    yield
