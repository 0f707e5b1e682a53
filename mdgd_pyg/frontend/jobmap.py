"""Mapping a job function over its items: in order in this process, on threads of this process, or on any
``executor`` with a ``concurrent.futures``-style ``map(fn, *iterables)`` (:func:`map_jobs`), optionally behind a
job cache (:func:`cached_map_jobs`), with the C heap handed back as the jobs go (:func:`release_memory`).

The front end's stages (:mod:`mdgd_pyg.frontend.stages`), the retrieval screen (:mod:`mdgd_pyg.frontend.retrieval`),
the pipeline's read and refine stages and the fine stage's pyramids all run their jobs through here; this module
imports none of them.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from typing import Any

from mdgd_pyg.errors import ScanReadError

__all__ = ["map_jobs", "thread_split", "cached_map_jobs", "progress_bar", "release_memory", "TRIM_EVERY"]


def progress_bar(iterable: Iterable, progress: bool, desc: str, total: int | None = None) -> Iterable:
    """``iterable`` wrapped in a tqdm bar on stderr when ``progress``."""
    if not progress:
        return iterable
    from tqdm.auto import tqdm

    return tqdm(iterable, desc=desc, total=total, leave=False, dynamic_ncols=True)


def release_memory() -> None:
    """Hand the C heap's free pages back to the operating system (glibc's ``malloc_trim``; a no-op elsewhere).

    A job's large short-lived buffers (``mutual_nn``'s 1.3 MB score blocks) come from the heap once glibc's adaptive
    mmap threshold has risen above them, and the small results the pipeline keeps (matches, statistics) sit between
    them, so the freed blocks stay resident: matching every pair of a 50-scan floor (1225 jobs in one process) grew
    the resident memory by 2.2 GB for 21 MB of kept matches. ``map_jobs`` calls this every ``TRIM_EVERY`` jobs and at
    the end (0.01-0.2 ms a call; after every job it cost 28 % of the matching time: docs/architecture.md, "Memory")."""
    global _TRIM
    if _TRIM is None:
        import ctypes
        import ctypes.util

        try:
            _TRIM = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").malloc_trim
        except (OSError, AttributeError):  # not glibc (macOS, Windows, musl without it)
            _TRIM = False
    if _TRIM:
        _TRIM(0)


_TRIM: Any = None


TRIM_EVERY = 32  # jobs run here between two release_memory calls


def thread_split(threads: int, executor: Any = None) -> tuple[int, int]:
    """``(jobs at once on threads of this process, threads inside each job)`` for jobs whose result does not depend
    on their thread count: ``threads`` one-thread jobs at once without an ``executor`` (:func:`map_jobs`), one job at
    a time with ``threads`` inside it on an executor's workers."""
    return (threads, 1) if executor is None and threads > 1 else (1, threads)


def map_jobs(fn: Callable, items: Sequence[tuple], executor: Any = None, progress: bool = False,
             desc: str = "", threads: int = 1, inner_threads: int = 1) -> list:
    """``[fn(*item) for item in items]``, in order (:func:`release_memory` every ``TRIM_EVERY`` jobs and at the
    end); on ``executor.map`` when one is given. Without one, ``threads > 1`` runs the jobs on that many threads of
    this process, with ``inner_threads`` torch and Open3D threads for the whole map (set here, once: the jobs' own
    :func:`~mdgd_pyg.frontend.jobs.limit_threads`, given the same count, then changes nothing, so no thread toggles
    a process-wide setting under another). Only for jobs that spend most of their time outside the GIL and whose
    items ask for ``inner_threads`` each (docs/architecture.md, "Threads": reading, matching, RANSAC + ICP with one;
    pyramids with every core, for Open3D's normals, which hold the GIL; not FPFH)."""
    if executor is None:
        from contextlib import ExitStack

        with ExitStack() as stack:
            if threads > 1 and len(items) > 1:
                from concurrent.futures import ThreadPoolExecutor

                from mdgd_pyg.frontend.jobs import limit_threads

                stack.enter_context(limit_threads(inner_threads))
                pool = stack.enter_context(ThreadPoolExecutor(min(threads, len(items))))
                results: Iterable = pool.map(fn, *zip(*items, strict=True))
            else:
                results = (fn(*item) for item in items)
            out = []
            for k, r in enumerate(progress_bar(results, progress, desc, total=len(items))):
                out.append(r)
                if k % TRIM_EVERY == TRIM_EVERY - 1:
                    release_memory()
        release_memory()
        return out
    out = list(progress_bar(executor.map(fn, *zip(*items, strict=True)) if items else [], progress, desc,
                            total=len(items)))
    release_memory()  # the arguments pickled for the workers and the results unpickled here
    return out


def cached_map_jobs(fn: Callable, items: Sequence[tuple], keys: Sequence[str] | None, kind: str, cache: Any = None,
                    executor: Any = None, progress: bool = False, desc: str = "", threads: int = 1) -> list:
    """:func:`map_jobs` that takes what it can from ``cache`` (a :class:`~mdgd_pyg.frontend.cache.JobCache`, by
    ``keys``) and runs the rest; results that are a :class:`ScanReadError` are not stored."""
    if cache is None or keys is None:
        return map_jobs(fn, items, executor, progress, desc, threads)
    out = [cache.get(kind, k) for k in keys]
    todo = [i for i, r in enumerate(out) if r is None]
    for i, r in zip(todo, map_jobs(fn, [items[i] for i in todo], executor, progress, desc, threads), strict=True):
        if not isinstance(r, ScanReadError):
            cache.put(kind, keys[i], r)
        out[i] = r
    return out
