"""The fixed inputs of the pipeline's regression test (``test_pipeline_reference.py``): real scans when
``../shared/data`` is present, generated scenes always."""

from __future__ import annotations

from pathlib import Path

import numpy as np

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def _kitchen():
    from mdgd_pyg.datasets import load_kitchen_fragments

    root = DATA / "3dmatch_redkitchen_frag0-5"
    return (list(load_kitchen_fragments(root).paths), {}) if root.exists() else None


def _bunny():
    from mdgd_pyg.datasets import load_bunny

    root = DATA / "stanford_bunny"
    return (list(load_bunny(root).paths), {}) if root.exists() else None


def _demo_room():
    from mdgd_pyg.synth import demo_scene

    s = demo_scene(0)
    return list(s.scans), {"voxel_size": s.voxel_size, "max_keypoints": 2500}


def _object():
    from mdgd_pyg.synth import generate_scene

    s = generate_scene("object", 3, n_scans=8)
    return list(s.scans), {"voxel_size": s.voxel_size, "max_keypoints": 1500, "sync": "hr-irls"}


def _boxes(graph: str):
    def make():
        import sys

        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from test_pipeline import box_scans

        scans, _ = box_scans()
        return scans, {"voxel_size": 0.05, "max_keypoints": 1000, "graph": graph}

    return make


CASES = {"kitchen": _kitchen, "bunny": _bunny, "demo_room": _demo_room, "object_hr_irls": _object,
         "boxes_full": _boxes("full"), "boxes_pruned": _boxes("pruned")}


def run_case(name: str, **override):
    """``register_scans`` on case ``name`` (``None`` when its data is absent)."""
    from mdgd_pyg.pipeline import register_scans

    made = CASES[name]()
    if made is None:
        return None
    scans, kwargs = made
    # the references predate the SC² re-check of weak pairs (a measured change of the default: it rescues a weak
    # bunny pair: 46 edges instead of 47; benchmarks/results/real.md), so they run without it
    kwargs = {"sc2": "off", **kwargs, **override}
    return register_scans(scans, progress=False, seed=0, **kwargs)


def max_pose_difference(a, b) -> float:
    return float(np.abs(np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)).max())


def platform_key() -> str:
    """The float code paths a reference depends on: the machine and the SIMD level PyTorch dispatches to
    (``x86_64-AVX2``). Open3D, NumPy and PyTorch pick kernels by CPU, and a RANSAC on floats that differ in the
    last bits can take another sample, so a bit-level reference holds on one kind of CPU only."""
    import platform

    import torch

    return f"{platform.machine()}-{torch.backends.cpu.get_cpu_capability()}"


#: the legacy-ICP settings the references were recorded with (``module.attribute``: value): before the pairwise
#: ICP had a source-point cap, an inlier gate and a looser stopping rule (later, measured changes:
#: frontend/pairwise.py)
LEGACY_ICP = {"mdgd_pyg.frontend.pairwise.ICP_MAX_POINTS": 0, "mdgd_pyg.frontend.pairwise.ICP_GATE": 0.0,
              "mdgd_pyg.frontend.pairwise.ICP_RELATIVE": 1e-6}
