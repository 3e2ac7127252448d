"""The ament flake8 linter (as every ament_python package runs it), with the project's settings in setup.cfg."""
from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PATHS = ["cot_stereo_ros", "test", "bench", "setup.py"]


@pytest.mark.flake8
@pytest.mark.linter
def test_flake8(monkeypatch):
    main_with_errors = pytest.importorskip("ament_flake8.main").main_with_errors
    monkeypatch.chdir(ROOT)
    rc, errors = main_with_errors(argv=["--config", "setup.cfg", *PATHS])
    assert rc == 0, f"Found {len(errors)} code style errors / warnings:\n" + "\n".join(errors)
