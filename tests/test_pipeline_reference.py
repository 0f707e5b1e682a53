"""The staged pipeline gives the poses that the monolithic ``register_scans`` gave (recorded in
``tests/data/pipeline_reference.json`` by ``tests/record_pipeline_reference.py`` before the redesign).

Each case runs with the voxel size it was recorded with, so a deliberate change of the automatic voxel-size rule
does not hide a change of the stages. Real-data cases skip when ``../shared/data`` is absent."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from reference_cases import CASES, max_pose_difference, run_case


@pytest.fixture
def one_open3d_thread():
    """Open3D's ICP sums in a thread-dependent order: one thread makes it reproducible."""
    import open3d as o3d

    old = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(1)
    yield
    o3d.utility.set_max_threads(old)


REFERENCE = json.loads((Path(__file__).resolve().parent / "data" / "pipeline_reference.json").read_text())


@pytest.mark.slow
@pytest.mark.parametrize("case", sorted(CASES))
def test_poses_match_the_pre_redesign_pipeline(case, one_thread, one_open3d_thread, monkeypatch):
    # Recorded before the pairwise ICP had a source-point cap, an inlier gate and a looser stopping rule (later,
    # measured changes: frontend/pairwise.py).
    monkeypatch.setattr("mdgd_pyg.frontend.pairwise.ICP_MAX_POINTS", 0)
    monkeypatch.setattr("mdgd_pyg.frontend.pairwise.ICP_GATE", 0.0)
    monkeypatch.setattr("mdgd_pyg.frontend.pairwise.ICP_RELATIVE", 1e-6)  # Open3D's default
    if case not in REFERENCE:
        pytest.skip(f"{case}: no recorded reference (its data was absent when recording)")
    ref = REFERENCE[case]
    res = run_case(case, voxel_size=ref["voxel_size"], fine="pairwise")  # the stage it was recorded with
    if res is None:
        pytest.skip(f"{case}: data absent (../shared/data)")
    assert res.placed.tolist() == ref["placed"]
    assert res.edges.shape[1] == ref["n_edges"]
    assert max_pose_difference(res.poses, ref["poses"]) < 1e-9, case
    assert np.isclose(res.voxel_size, ref["voxel_size"])
