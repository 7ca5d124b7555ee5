"""The project as a package someone else installs: a wheel that carries its runtime data and console scripts, and
the test setup's own guards (per-test timeout, strict markers, the seeded ``rng`` fixture)."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _run(cmd: list[str], cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}  # nothing but the environment's own packages
    return subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env)


@pytest.mark.slow
def test_the_wheel_installs_with_its_weights_and_scripts_and_predicts_flow(tmp_path):
    """Built, installed into a fresh virtual environment (the project itself not editable there, the working tree
    not on the path) and run from elsewhere, the wheel has the default network weights and both console scripts."""
    # the sources without .git, as from a tarball: setuptools-scm, where installed, would add every git-tracked file
    # as package data and hide a missing package-data entry
    files = _run(["git", "ls-files", "--cached", "--others", "--exclude-standard"], cwd=ROOT).stdout.split("\n")
    source = tmp_path / "src"
    for name in filter(None, files):
        if (ROOT / name).is_file():
            (source / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, source / name)
    dist = tmp_path / "dist"
    built = _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(dist),
                  str(source)], cwd=tmp_path)  # fmt: skip
    assert built.returncode == 0, built.stderr
    (wheel,) = dist.glob("ajar-*.whl")
    with zipfile.ZipFile(wheel) as zf:
        names = set(zf.namelist())
        entry_points = next(zf.read(n).decode() for n in names if n.endswith(".dist-info/entry_points.txt"))
    assert "pipeline/perception/weights/flow.pt" in names
    assert {"static/ajar.css", "static/ajar.js", "static/ajar.svg"} <= names  # the app's web assets
    assert "ajar = app.cli:entry" in entry_points and "ajar-app = app.server:entry" in entry_points

    venv = tmp_path / "venv"
    assert _run([sys.executable, "-m", "venv", str(venv)], cwd=tmp_path).returncode == 0
    python = venv / "bin" / "python"
    installed = _run([str(python), "-m", "pip", "install", "-q", "--no-deps", "--no-index", str(wheel)], cwd=tmp_path)
    assert installed.returncode == 0, installed.stderr
    # the dependencies (torch, gtsam, sapien, ...) from this environment, after the wheel on the path (their .pth
    # files too: proxsuite lives under cmeel.prefix); the wheel's own copy of the project comes first
    site = _run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], cwd=tmp_path)
    outer = sysconfig.get_paths()["purelib"]
    (Path(site.stdout.strip()) / "outer_dependencies.pth").write_text(f"import site; site.addsitedir({outer!r})\n")

    probe = (
        "import numpy as np, pipeline.perception.flow as f\n"
        "print(f.__file__)\n"
        "rng = np.random.default_rng(0)\n"
        "box = rng.uniform([-0.2, -0.3, 0.0], [0.2, 0.3, 0.6], (800, 3))\n"
        "box[:, 0] = np.where(rng.random(800) < 0.5, 0.2, box[:, 0])  # a front face\n"
        "mask = (box[:, 0] == 0.2) & (box[:, 2] > 0.3)\n"
        "flow, std = f.FlowPredictor().predict(box, mask)\n"
        "assert flow.shape == std.shape == (800, 3) and np.isfinite(flow).all() and (std > 0).all()\n"
        "from app.web import StaticSite\n"
        "assert b'ajar.css' in StaticSite().respond('/').body  # the installed app finds its web assets\n"
        "print('predicted', float(np.linalg.norm(flow[mask], axis=1).mean()))\n"
    )
    ran = _run([str(python), "-c", probe], cwd=tmp_path)
    assert ran.returncode == 0, ran.stderr
    module_file, predicted = ran.stdout.strip().splitlines()[-2:]
    assert str(venv) in module_file and str(ROOT) not in module_file  # the wheel's copy, not the working tree's
    assert float(predicted.split()[1]) > 0.0

    for script, word in (("ajar", "export"), ("ajar-app", "--kiosk")):
        shown = _run([str(venv / "bin" / script), "--help"], cwd=tmp_path)
        assert shown.returncode == 0 and word in shown.stdout, (script, shown.stdout, shown.stderr)


def _pytest_on(tmp_path: Path, source: str, *args: str) -> subprocess.CompletedProcess:
    (tmp_path / "test_probe.py").write_text(source)
    (tmp_path / "conftest.py").write_text((ROOT / "tests" / "conftest.py").read_text())
    (tmp_path / "pyproject.toml").write_text((ROOT / "pyproject.toml").read_text())  # the project's pytest options
    return _run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *args], cwd=tmp_path, timeout=120)


def test_a_hung_test_is_stopped_by_the_timeout_and_an_unknown_marker_is_refused(tmp_path):
    hung = _pytest_on(tmp_path, "import time\n\ndef test_hangs():\n    time.sleep(100)\n", "-o", "timeout=2")
    assert hung.returncode != 0 and "Timeout" in hung.stdout + hung.stderr
    typo = _pytest_on(tmp_path, "import pytest\n\n@pytest.mark.slwo\ndef test_x():\n    pass\n")
    assert typo.returncode != 0 and "slwo" in typo.stdout + typo.stderr


def test_the_rng_fixture_draws_the_same_for_a_test_whichever_tests_run(tmp_path):
    source = "def test_a(rng):\n    print('A', rng.random())\n\ndef test_b(rng):\n    print('B', rng.random())\n"
    both = _pytest_on(tmp_path, source, "-s")
    alone = _pytest_on(tmp_path, source, "-s", "-k", "test_b")
    assert both.returncode == 0 and alone.returncode == 0
    draws = dict(re.findall(r"\b([AB]) (\d\.\d+)", both.stdout))
    assert re.findall(r"\b([AB]) (\d\.\d+)", alone.stdout) == [("B", draws["B"])]
    assert draws["A"] != draws["B"]
