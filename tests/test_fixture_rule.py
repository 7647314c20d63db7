"""The fixture rule itself: without the upstream fixtures the suite fails (never skips or xfails)."""

import os
import pathlib
import re
import shutil
import subprocess
import sys

from conftest import REPO_ROOT, fixtures_dir


def _pytest(fixtures: pathlib.Path, *args) -> subprocess.CompletedProcess:
  env = dict(os.environ, VGGT_OCC_FIXTURES=str(fixtures), JAX_PLATFORMS='cpu')
  return subprocess.run([sys.executable, '-m', 'pytest', '-q', '-p', 'no:xdist', '-p', 'no:cacheprovider', *args],
                        cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=300, check=False)


def test_empty_fixture_folder_fails(tmp_path):
  """Fixture-driven tests against an empty folder: a failure naming the folder and pattern, exit code 1."""
  run = _pytest(tmp_path, 'tests/test_metrics_fixtures.py', 'tests/test_losses_fixtures.py')
  assert run.returncode == 1, run.stdout[-2000:]
  assert f'no upstream fixture found: expected {tmp_path}/occ/metrics_*.npz' in run.stdout
  assert f'{tmp_path}/occ/losses_*.npz' in run.stdout and 'xfail' not in run.stdout and 'skipped' not in run.stdout


def test_partial_fixture_folder_fails(tmp_path):
  """occ/ without its sca_*.npz (everything else present): the SCA tests fail, they are not skipped."""
  shutil.copytree(fixtures_dir() / 'occ', tmp_path / 'occ', ignore=shutil.ignore_patterns('sca_*'))
  run = _pytest(tmp_path, 'tests/test_pada_sca.py', '-k', 'MISSING')
  assert run.returncode == 1, run.stdout[-2000:]
  assert f'expected {tmp_path}/occ/sca_*.npz' in run.stdout
  # The autouse check fails them at set-up, which pytest reports as errors: 3 tests, none passed or skipped.
  assert re.match(r'3 (failed|errors) in ', run.stdout.strip().splitlines()[-1]), run.stdout[-1000:]
