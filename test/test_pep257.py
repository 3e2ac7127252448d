"""The ament pep257 (docstring) linter, as every ament_python package runs it."""
from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PATHS = ["cot_stereo_ros", "test", "bench", "setup.py"]


@pytest.mark.linter
@pytest.mark.pep257
def test_pep257(monkeypatch):
    import configparser

    main = pytest.importorskip("ament_pep257.main").main
    monkeypatch.chdir(ROOT)
    cfg = configparser.ConfigParser()
    cfg.read(ROOT / "setup.cfg")
    ignore = [c.strip() for c in cfg["pydocstyle"]["ignore"].split(",")]
    rc = main(argv=["--ignore", *ignore, "--", *PATHS])
    assert rc == 0, "Found code style errors / warnings"
