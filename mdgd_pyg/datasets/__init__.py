"""Dataset ground truth: the 3DMatch / 3DLoMatch benchmark logs, the kitchen fragments, the Stanford Bunny."""

from mdgd_pyg.datasets.threedmatch import (
    BENCHMARKS,
    BenchmarkScene,
    BunnyScans,
    DataNotFoundError,
    KitchenFragments,
    default_data_root,
    list_benchmark_scenes,
    load_benchmark_scene,
    load_bunny,
    load_kitchen_fragments,
    poses_from_pairs,
)

__all__ = [
    "BENCHMARKS",
    "BenchmarkScene",
    "DataNotFoundError",
    "default_data_root",
    "list_benchmark_scenes",
    "load_benchmark_scene",
    "poses_from_pairs",
    "KitchenFragments",
    "load_kitchen_fragments",
    "BunnyScans",
    "load_bunny",
]
