"""Which heavy modules ``mdgd register`` imports, and when (mdgd_pyg.preload, docs/architecture.md).

The truth these tests pin down: reading, the voxel size and FPFH import neither torch nor PyTorch Geometric, so
``mdgd register`` can import them on a background thread meanwhile; the classical path (``--sync hr-irls
--fine off``) still needs both afterwards (the pose graph is a PyG ``Data``, whose ``torch_geometric.isinstance``
imports ``torch._dynamo``), so a run without torch is not possible today."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "torch_geometric", "torch._dynamo", "open3d")

_RUN = r"""
import json, sys, threading
import mdgd_pyg.pipeline.register as R
from mdgd_pyg import cli

HEAVY = ("torch", "torch_geometric", "torch._dynamo", "open3d")
seen = {}
orig = R._match_and_register

def spy(*a, **k):  # the first stage that uses torch: what the main thread needed before it
    seen["before_matching"] = [m for m in HEAVY if m in sys.modules]
    seen["threads"] = sorted(t.name for t in threading.enumerate())
    return orig(*a, **k)

R._match_and_register = spy
code = cli.main(sys.argv[1:])
seen["end"] = [m for m in HEAVY if m in sys.modules]
seen["alive_at_end"] = sorted(t.name for t in threading.enumerate() if t.name.startswith("mdgd-background"))
print("MODULES " + json.dumps(seen))
sys.exit(code)
"""


@pytest.fixture(scope="module")
def scans(tmp_path_factory) -> list[Path]:
    from mdgd_pyg.synth import generate_scene

    scene = generate_scene("object", 0, n_scans=4)
    folder = tmp_path_factory.mktemp("scans")
    paths = []
    for k, pts in enumerate(scene.scans):
        paths.append(folder / f"scan{k}.npy")
        np.save(paths[-1], np.asarray(pts, dtype=np.float64))
    return paths


def _register(scans: list[Path], out: Path, background: bool, *extra: str) -> dict:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1",
           "MDGD_BACKGROUND_IMPORT": "1" if background else "0"}
    cmd = [sys.executable, "-c", _RUN, "register", *map(str, scans), "--out", str(out), "--quiet", "--no-figure",
           "--no-html", "--max-keypoints", "1000", *extra]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)
    assert proc.returncode in (0, 3), proc.stderr[-3000:]
    return json.loads(next(ln for ln in proc.stdout.splitlines() if ln.startswith("MODULES "))[8:])


def test_classical_path_reads_and_describes_without_torch_but_needs_pyg_later(scans, tmp_path):
    seen = _register(scans, tmp_path / "out", False, "--sync", "hr-irls", "--fine", "off")
    # read, voxel size, FPFH: NumPy and Open3D only
    assert seen["before_matching"] == ["open3d"], seen
    # then matching and RANSAC (torch) and the pose graph (a PyG Data; PyG imports torch._dynamo)
    assert seen["end"] == ["torch", "torch_geometric", "torch._dynamo", "open3d"], seen


def test_background_import_runs_during_the_features_and_is_done_before_matching(scans, tmp_path):
    seen = _register(scans, tmp_path / "out", True, "--sync", "hr-irls", "--fine", "off")
    # the pipeline waits for the background thread before matching: torch and PyG are complete by then
    assert {"torch", "torch_geometric"} <= set(seen["before_matching"]), seen
    assert "mdgd-background-import" not in seen["threads"] and not seen["alive_at_end"], seen


def test_same_poses_with_and_without_the_background_import(scans, tmp_path):
    for bg in (True, False):
        _register(scans, tmp_path / f"out{bg}", bg, "--sync", "hr-irls", "--fine", "off")
    a = json.loads((tmp_path / "outTrue" / "poses.json").read_text())
    b = json.loads((tmp_path / "outFalse" / "poses.json").read_text())
    assert a == b


def test_a_failing_background_import_raises_in_the_main_thread(tmp_path):
    fake = tmp_path / "fake" / "torch_geometric"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text("raise ImportError('broken torch_geometric for the test')\n")
    code = ("import sys\nfrom mdgd_pyg import preload\nassert preload.start(('torch_geometric',))\npreload.wait()\n"
            "assert 'torch_geometric' not in sys.modules\n"
            "try:\n    import torch_geometric\nexcept ImportError as e:\n    print('RAISED', e)\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path / "fake"), str(ROOT)])}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "RAISED broken torch_geometric for the test" in proc.stdout
    assert "Traceback" not in proc.stderr  # the background thread itself reports nothing


def test_static_sync_names_are_the_registered_methods():
    code = "import json\nfrom mdgd_pyg.sync import METHODS\nprint(json.dumps(sorted(METHODS)))"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    from mdgd_pyg.config import SYNC_METHODS

    assert json.loads(proc.stdout.splitlines()[-1]) == sorted(SYNC_METHODS)
