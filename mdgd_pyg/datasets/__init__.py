"""Dataset ground truth: the 3DMatch / 3DLoMatch benchmark logs, the kitchen fragments (0-5 and 0-19), the Stanford
Bunny, the BALM outdoor LiDAR sequence."""

from mdgd_pyg.datasets.threedmatch import (
    BENCHMARKS,
    BenchmarkScene,
    BunnyScans,
    DataNotFoundError,
    KitchenFragments,
    KitchenScene,
    LidarSequence,
    default_data_root,
    list_benchmark_scenes,
    load_benchmark_scene,
    load_bunny,
    load_kitchen_fragments,
    load_kitchen_scene,
    load_lidar_sequence,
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
    "KitchenScene",
    "load_kitchen_scene",
    "LidarSequence",
    "load_lidar_sequence",
]
