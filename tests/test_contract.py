"""The outside contract check of the estimator API (../shared/checks/estimator_api.py), run as outside checks run it."""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CHECK = ROOT.parent / "shared" / "checks" / "estimator_api.py"


@pytest.mark.skipif(not CHECK.exists(), reason="no shared/checks beside this checkout")
def test_estimator_api_contract():
    result = subprocess.run([sys.executable, str(CHECK)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "estimator API contract: ok" in result.stdout
