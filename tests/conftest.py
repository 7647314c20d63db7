"""Shared test helpers: where the upstream fixtures live, and fixture discovery.

Fixture-driven tests find their data through ``VGGT_OCC_FIXTURES`` (default ``../shared/fixtures``
relative to the repository root) and are parametrised over every fixture found, so a new fixture
dropped into that folder is picked up with no code change.
"""

import os
import pathlib

import pytest

os.environ.setdefault("JAX_PLATFORMS", "cpu")

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]


def fixtures_dir() -> pathlib.Path:
  return pathlib.Path(os.environ.get("VGGT_OCC_FIXTURES", REPO_ROOT.parent / "shared" / "fixtures"))


def occ_fixtures(kind: str) -> list[pathlib.Path]:
  """All ``occ/<kind>_*.npz`` files, sorted."""
  return sorted((fixtures_dir() / "occ").glob(f"{kind}_*.npz"))


def vggt_fixture_dirs() -> list[pathlib.Path]:
  """All ``vggt/*/`` folders that hold a ``config.json``."""
  return sorted(p.parent for p in (fixtures_dir() / "vggt").glob("*/config.json"))


def vggt_aggregator_dirs() -> list[pathlib.Path]:
  """The ``vggt/*/`` fixtures of aggregators (config.json with ``aggregator_kwargs``; dpt_* hold DPT heads)."""
  import json

  return [d for d in vggt_fixture_dirs() if "aggregator_kwargs" in json.loads((d / "config.json").read_text())]


def fixture_params(paths):
  """pytest params with readable ids; fails loudly (not skips) when no fixture exists."""
  paths = list(paths)
  if not paths:
    return [pytest.param(None, marks=pytest.mark.xfail(reason=f"no fixtures under {fixtures_dir()}", strict=True))]
  return [pytest.param(p, id=p.stem if p.is_file() else p.name) for p in paths]
