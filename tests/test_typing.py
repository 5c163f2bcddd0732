"""The package type-checks, bodies of unannotated functions included (it ships py.typed, so its
annotations are part of its interface), and the code base is ruff-clean (pyproject.toml's
rules)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def test_the_package_is_mypy_clean(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "mypy", "--check-untyped-defs",
                           str(ROOT / "ipower_cvx"), "--config-file", str(ROOT / "pyproject.toml"),
                           "--cache-dir", str(tmp_path)],
                          capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert (ROOT / "ipower_cvx" / "py.typed").is_file()


def test_the_code_is_ruff_clean():
    pytest.importorskip("ruff")
    proc = subprocess.run([sys.executable, "-m", "ruff", "check", "ipower_cvx", "tests",
                           "benchmarks"], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_the_settings_type_declares_every_core_parameter():
    """params.Settings, which mypy reads, names the table's core parameters, no more, no less."""
    from ipower_cvx.params import CORE_NAMES, Settings

    assert set(Settings.__annotations__) == set(CORE_NAMES)
