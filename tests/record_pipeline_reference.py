"""Record the poses that ``register_scans`` gives on fixed inputs, for ``tests/test_pipeline_reference.py``.

Run (as ``make test`` runs the suite, one BLAS/OpenMP thread):
    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1 .venv/bin/python tests/record_pipeline_reference.py

The first file (``tests/data/pipeline_reference.json``) was recorded with the monolithic ``register_scans``
(before the pipeline became stages), so the test checks that the redesign changed no pose. This script writes the
record of the machine it runs on, ``tests/data/pipeline_reference/<platform>.json``
(:func:`reference_cases.platform_key`), with the settings the test runs (the legacy ICP, ``fine="pairwise"``,
each case at the first record's voxel size): run it on a new kind of CPU from code that passes the test on a
platform that has a record. Re-record only for a deliberate, measured change.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from reference_cases import CASES, LEGACY_ICP, platform_key, run_case  # noqa: E402

DATA = Path(__file__).resolve().parent / "data"


def main() -> None:
    import open3d as o3d

    # Open3D's ICP reduces in parallel (TBB) in a run-dependent order unless it has one thread: the monolithic
    # pipeline was only reproducible to ~1e-5 with more threads.
    o3d.utility.set_max_threads(1)
    import importlib

    import torch

    torch.set_num_threads(1)  # as the test's one_thread fixture

    for name, value in LEGACY_ICP.items():
        module, attr = name.rsplit(".", 1)
        setattr(importlib.import_module(module), attr, value)
    first = json.loads((DATA / "pipeline_reference.json").read_text())
    out_path = DATA / "pipeline_reference" / f"{platform_key()}.json"
    out = {}
    for name in CASES:
        if name not in first:
            continue
        res = run_case(name, voxel_size=first[name]["voxel_size"], fine="pairwise")
        if res is None:
            print(f"{name}: data absent, not recorded")
            continue
        out[name] = {"voxel_size": res.voxel_size, "placed": res.placed.tolist(),
                     "poses": np.asarray(res.poses).round(12).tolist(),
                     "n_edges": int(res.edges.shape[1])}
        print(f"{name}: {res.num_scans} scans, voxel {res.voxel_size:.6g}, {res.edges.shape[1]} edges, "
              f"{res.times['total']:.1f} s")
    out_path.parent.mkdir(exist_ok=True)
    out_path.write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {out_path}")


if __name__ == "__main__":
    main()
