"""Synthetic scenes: procedural rooms and objects, simulated depth sensors (a turntable rig, a handheld RGB-D
sequence), SGHR GT overlap."""

from mdgd_pyg.synth.generate import SynthScene, demo_scene, generate_scene, suggest_voxel_size
from mdgd_pyg.synth.overlap import overlap_matrix, voxel_downsample
from mdgd_pyg.synth.scanner import (
    KINECT_SENSOR,
    OBJECT_SENSOR,
    ROOM_SENSOR,
    STRUCTURED_LIGHT_SENSOR,
    DepthSensor,
    RGBDSensor,
    ScanSet,
    scan_handheld,
    scan_object,
    scan_room,
    scan_turntable,
)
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
    "scan_turntable",
    "scan_handheld",
    "RGBDSensor",
    "KINECT_SENSOR",
    "STRUCTURED_LIGHT_SENSOR",
    "DepthSensor",
    "ROOM_SENSOR",
    "OBJECT_SENSOR",
    "ScanSet",
    "overlap_matrix",
    "voxel_downsample",
]
