"""The read stage: the caller's scans (files, ``(K, 3)`` arrays, Open3D point clouds) as validated scan sources.

Unreadable files, empty scans and scans without finite points are skipped with a note (``on_bad_input="skip"``)
or raise (``"raise"``); rows with NaN/inf are dropped (note); the same file given twice is used once.

Each input is read by a job (:func:`read_job`, on the run's executor when there is one) that validates it,
digests its points and measures its voxel size and point spacing
(:func:`~mdgd_pyg.frontend.descriptors.voxel_and_spacing`). A file's points are then dropped: what is kept is a
:class:`~mdgd_pyg.io.sources.ScanFile` (path, digest, size) that the later jobs read again where they run, so the
main process never holds every raw cloud (a kitchen fragment is 6 MB of float64; 400 of them would be 2.5 GB).
Small sets read in this process are the exception: files of at most ``KEEP_FILE_BYTES`` together are kept as their
points, which spares the features and the fine stage two more reads of each file. Arrays and Open3D clouds are in
the caller's memory already and stay as arrays.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mdgd_pyg.config import MIN_POINTS
from mdgd_pyg.errors import ScanReadError
from mdgd_pyg.io.sources import ScanFile, ScanSource, content_digest

__all__ = ["ScanInputs", "ScanSummary", "read_job", "read_inputs", "as_points", "input_label"]


@dataclass
class ScanInputs:
    """The usable inputs, in input order: ``sources[k]`` (a :class:`~mdgd_pyg.io.sources.ScanFile` or the
    ``(K, 3)`` float64 points) of input ``kept[k]``, named ``names[k]``, with the caller's or the cloud's normals
    ``normals[k]`` (``None``: estimated), the digest of its points ``digests[k]``, and its own voxel size and
    point spacing ``voxels[k]``, ``spacings[k]`` (NaN where not measured or degenerate)."""

    sources: list[ScanSource]
    normals: list[np.ndarray | None]
    names: list[str]
    kept: list[int]
    skipped: list[tuple[str, str]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    digests: list[str] = field(default_factory=list)
    voxels: list[float] = field(default_factory=list)
    spacings: list[float] = field(default_factory=list)

    def check_enough(self) -> None:
        """Raise :class:`~mdgd_pyg.errors.ScanReadError` naming what was skipped when fewer than 2 scans are usable."""
        if len(self.sources) < 2:
            why = "; ".join(r if r.startswith(f"{s}:") else f"{s}: {r}"  # readers' errors name the file already
                            for s, r in self.skipped if r != "duplicate")
            raise ScanReadError(f"need at least 2 usable scans to register, got {len(self.sources)}"
                                + (f" ({why})" if why else ""))

    def select(self, keep: Sequence[int]) -> ScanInputs:
        """The inputs at positions ``keep`` (skips and notes kept)."""
        def pick(seq: list) -> list:
            return [seq[i] for i in keep]

        return ScanInputs(pick(self.sources), pick(self.normals), pick(self.names), pick(self.kept), self.skipped,
                          self.notes, pick(self.digests), pick(self.voxels), pick(self.spacings))

    def voxel_and_spacing(self) -> tuple[float, float]:
        """The scene's voxel size and point spacing: the medians over the scans that gave them.

        Raises:
            ScanReadError: no scan has enough spread to derive a voxel size.
        """
        from mdgd_pyg.frontend.stages import median_voxel_and_spacing

        return median_voxel_and_spacing(self.voxels, self.spacings)


def as_points(arr: Any, name: str) -> np.ndarray:
    """Validate a caller's array: ``(K, 3)``, finite rows only, at least ``MIN_POINTS``."""
    pts = np.asarray(arr, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ScanReadError(f"{name}: expected an array of shape (K, 3), got {pts.shape}")
    from mdgd_pyg.arrays import finite_rows

    finite = finite_rows(pts)
    if not finite.any():
        raise ScanReadError(f"{name}: no finite points (empty, or all NaN/inf); drop this scan")
    if not finite.all():
        pts = pts[finite]
    if len(pts) < MIN_POINTS:
        raise ScanReadError(f"{name}: only {len(pts)} finite points; a scan needs at least {MIN_POINTS}")
    return pts


def _is_path(item: Any) -> bool:
    return isinstance(item, (str, Path))


def default_names(scans: Sequence[Any]) -> list[str]:
    """File names for paths (:func:`~mdgd_pyg.io.scans.scan_display_names`), ``scan_<k>`` for the others."""
    from mdgd_pyg.io.scans import scan_display_names

    paths = [k for k, s in enumerate(scans) if _is_path(s)]
    shown = dict(zip(paths, scan_display_names([scans[k] for k in paths]), strict=True))
    return [shown.get(k, f"scan_{k}") for k in range(len(scans))]


def input_label(item: Any, name: str) -> str:
    """How messages name an input: its path as given, else its name."""
    return str(item) if _is_path(item) else name


def _read_one(item: Any, label: str, notes: list[str]) -> tuple[np.ndarray, np.ndarray | None]:
    """Points and normals (or ``None``) of one input, validated; the readers' warnings appended to ``notes``."""
    from mdgd_pyg.io.open3d_interop import cloud_arrays, is_open3d_cloud
    from mdgd_pyg.io.scans import read_scan

    if _is_path(item):  # read on a thread, perhaps: the reader's notes come back as strings, not warnings
        raw, normals = read_scan(item, notes=notes), None
    else:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            raw, normals = cloud_arrays(item, label) if is_open3d_cloud(item) else (item, None)
        notes.extend(str(w.message) for w in caught)  # e.g. "dropped 12 points with NaN/inf": kept for the report
    pts = as_points(raw, label)
    if normals is not None and len(normals) != len(pts):
        normals = None
    return pts, normals


@dataclass(frozen=True)
class ScanSummary:
    """What the read stage keeps of one input: its ``source`` (a :class:`~mdgd_pyg.io.sources.ScanFile` for a
    file), ``normals`` (arrays and clouds only), the ``digest`` of its points, its ``voxel`` size and point
    ``spacing`` (NaN: not measured, or all points coincide) and the readers' ``notes``."""

    source: ScanSource
    normals: np.ndarray | None
    digest: str
    voxel: float
    spacing: float
    notes: tuple[str, ...]


def read_job(item: Any, label: str, measure: bool = True, threads: int = 1,
             keep: bool = False) -> ScanSummary | ScanReadError:
    """Read and validate one input (a path, an array or an Open3D cloud) and, with ``measure``, its voxel size and
    point spacing (the spacing query on ``threads`` threads). A file's source is its
    :class:`~mdgd_pyg.io.sources.ScanFile`, or with ``keep`` the points read. A bad input is returned as the
    :class:`~mdgd_pyg.errors.ScanReadError` naming it, not raised, so a worker's failure reaches the report."""
    from mdgd_pyg.frontend.descriptors import voxel_and_spacing

    notes: list[str] = []
    try:
        pts, normals = _read_one(item, label, notes)
    except ScanReadError as err:
        return err
    voxel = spacing = float("nan")
    if measure:
        try:
            voxel, spacing = voxel_and_spacing(pts, workers=threads)
        except ScanReadError:  # all points coincide: reported when its features fail
            pass
    dig = content_digest(pts)
    source = ScanFile(str(Path(item).expanduser().resolve()), dig, len(pts)) if _is_path(item) and not keep else pts
    return ScanSummary(source, normals, dig, voxel, spacing, tuple(notes))


#: files read here whose sizes add up to at most this many bytes are kept in memory as their points (at most about
#: twice the bytes of a binary PLY as float64), so the features and the fine stage do not read them again; larger
#: sets, and every set on an executor, keep only each file's path (docs/architecture.md, "Memory")
KEEP_FILE_BYTES = 128 * 2**20


def _file_bytes(items: Sequence[Any]) -> int:
    """The summed sizes of the files among ``items`` (a file that cannot be stat'ed counts 0: its read fails)."""
    total = 0
    for item in items:
        if _is_path(item):
            try:
                total += Path(item).expanduser().stat().st_size
            except OSError:
                pass
    return total


def read_inputs(scans: Sequence[Any], names: Sequence[str] | None, on_bad_input: str, measure: bool = True,
                executor: Any = None, threads: int = 1, progress: bool = False) -> ScanInputs:
    """Read and validate the inputs (see the module docstring), each by a :func:`read_job` (files on ``executor``
    when given; ``measure``: also their voxel sizes and spacings, on ``threads`` threads each);
    :meth:`ScanInputs.check_enough` says whether enough of them are usable."""
    from mdgd_pyg.frontend.jobmap import map_jobs, thread_split

    names = list(names) if names is not None else default_names(scans)
    out = ScanInputs([], [], [], [])
    seen_paths: set[str] = set()
    todo: list[int] = []
    for k, item in enumerate(scans):
        if _is_path(item):
            key = str(Path(item).expanduser().resolve())
            if key in seen_paths:
                label = input_label(item, names[k])
                out.skipped.append((label, "duplicate"))
                out.notes.append(f"{label}: given more than once; using it once")
                continue
            seen_paths.add(key)
        todo.append(k)
    # Without an executor the jobs run on ``threads`` threads here, one thread each (reading and the spacing query
    # release the GIL: 0.41 -> 0.2 s for the six kitchen fragments on two cores, a one-off timing).
    pool, per_job = thread_split(threads, executor)
    keep = executor is None and _file_bytes([scans[k] for k in todo]) <= KEEP_FILE_BYTES

    def jobs(ks: list[int], job_threads: int) -> list[tuple]:
        return [(scans[k], input_label(scans[k], names[k]), measure, job_threads, keep) for k in ks]

    # Files on the executor (a worker reads the file itself); arrays and clouds here (they are in memory already,
    # and an Open3D cloud need not be picklable).
    files = [k for k in todo if _is_path(scans[k])]
    others = [k for k in todo if not _is_path(scans[k])]
    done = dict(zip(files, map_jobs(read_job, jobs(files, per_job), executor, progress and bool(files), "read", pool),
                    strict=True))
    done.update(zip(others, map_jobs(read_job, jobs(others, threads)), strict=True))  # here, in order (warnings)
    summaries = [done[k] for k in todo]
    seen_content: dict[str, str] = {}
    for k, res in zip(todo, summaries, strict=True):
        name, label = names[k], input_label(scans[k], names[k])
        if isinstance(res, ScanReadError):
            if on_bad_input == "raise":
                raise res
            out.skipped.append((label, str(res)))
            out.notes.append(f"skipped {res}")
            continue
        out.notes.extend(res.notes)  # e.g. "dropped 12 points with NaN/inf": keep them in the report
        if res.digest in seen_content:
            out.notes.append(f"{label}: same points as {seen_content[res.digest]}; both kept (they register to the "
                             "identity)")
        seen_content.setdefault(res.digest, label)
        if name in out.names:  # the caller gave two inputs one name
            name = f"{name}_{k}"
        out.sources.append(res.source)
        out.normals.append(res.normals)
        out.names.append(name)
        out.kept.append(k)
        out.digests.append(res.digest)
        out.voxels.append(res.voxel)
        out.spacings.append(res.spacing)
    return out
