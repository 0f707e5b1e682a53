"""Synthetic training scenes: procedural rooms and objects, a simulated depth sensor, SGHR GT overlap."""

from mdgd_pyg.synth.generate import SynthScene, demo_scene, generate_scene, suggest_voxel_size
from mdgd_pyg.synth.overlap import overlap_matrix, voxel_downsample
from mdgd_pyg.synth.scanner import OBJECT_SENSOR, ROOM_SENSOR, DepthSensor, ScanSet, scan_object, scan_room
from mdgd_pyg.synth.scenes import make_object, make_room

__all__ = [
    "SynthScene",
    "generate_scene",
    "demo_scene",
    "suggest_voxel_size",
    "make_room",
    "make_object",
    "scan_room",
    "scan_object",
    "DepthSensor",
    "ROOM_SENSOR",
    "OBJECT_SENSOR",
    "ScanSet",
    "overlap_matrix",
    "voxel_downsample",
]
