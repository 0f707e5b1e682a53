"""The staged pipeline gives the poses that the monolithic ``register_scans`` gave (recorded in
``tests/data/pipeline_reference.json`` by ``tests/record_pipeline_reference.py`` before the redesign).

Bit-level poses hold on one kind of CPU only (:func:`reference_cases.platform_key`): on 2026-12-18 a machine with
AVX2 and no AVX-512 gave the same code's poses 3e-8 to 2e-4 apart from the first record, and 23 instead of 21
edges on the demo room, where RANSAC drew another sample. So each platform has its own record,
``tests/data/pipeline_reference/<platform>.json``, recorded from code that matched the first record on the first
platform; a platform without a record is compared with the first one and skipped (naming the platform and the
command to record it) where that differs, rather than failing on float drift it cannot tell from a regression.

Each case runs with the voxel size it was recorded with, so a deliberate change of the automatic voxel-size rule
does not hide a change of the stages. Real-data cases skip when ``../shared/data`` is absent."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from reference_cases import CASES, LEGACY_ICP, max_pose_difference, platform_key, run_case


@pytest.fixture
def one_open3d_thread():
    """Open3D's ICP sums in a thread-dependent order: one thread makes it reproducible."""
    import open3d as o3d

    old = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(1)
    yield
    o3d.utility.set_max_threads(old)


DATA = Path(__file__).resolve().parent / "data"
FIRST = json.loads((DATA / "pipeline_reference.json").read_text())
PLATFORM_FILE = DATA / "pipeline_reference" / f"{platform_key()}.json"
REFERENCE = json.loads(PLATFORM_FILE.read_text()) if PLATFORM_FILE.exists() else FIRST


def _differences(res, ref) -> list[str]:
    out = []
    if res.placed.tolist() != ref["placed"]:
        out.append("placed scans differ")
    if res.edges.shape[1] != ref["n_edges"]:
        out.append(f"{res.edges.shape[1]} edges, recorded {ref['n_edges']}")
    d = max_pose_difference(res.poses, ref["poses"])
    if d >= 1e-9:
        out.append(f"poses differ by {d:.3g}")
    if not np.isclose(res.voxel_size, ref["voxel_size"]):
        out.append(f"voxel {res.voxel_size:g}, recorded {ref['voxel_size']:g}")
    return out


@pytest.mark.slow
@pytest.mark.parametrize("case", sorted(CASES))
def test_poses_match_the_pre_redesign_pipeline(case, one_thread, one_open3d_thread, monkeypatch):
    for name, value in LEGACY_ICP.items():
        monkeypatch.setattr(name, value)
    if case not in REFERENCE:
        pytest.skip(f"{case}: no recorded reference (its data was absent when recording)")
    ref = REFERENCE[case]
    res = run_case(case, voxel_size=ref["voxel_size"], fine="pairwise")  # the stage it was recorded with
    if res is None:
        pytest.skip(f"{case}: data absent (../shared/data)")
    diff = _differences(res, ref)
    if diff and not PLATFORM_FILE.exists():
        pytest.skip(f"{case}: no reference for this platform ({platform_key()}) and the first record differs "
                    f"({'; '.join(diff)}): record one with tests/record_pipeline_reference.py from code that "
                    "matches the first record on its platform")
    assert not diff, f"{case} ({platform_key()}): {'; '.join(diff)}"
