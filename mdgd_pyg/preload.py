"""Import torch and PyTorch Geometric on a background thread while the caller does work that needs neither.

``mdgd register`` starts it before reading the scans (:func:`start`); the pipeline calls :func:`wait` after the
features stage, before the first stage that uses torch (matching), so that the two threads never import the same
modules of this package at once: the background thread imports only ``torch`` and ``torch_geometric``, which import
nothing of ``mdgd_pyg``, while the main thread reads, measures and describes the scans with NumPy, SciPy and Open3D
(docs/architecture.md, "Background import"). A failed background import is not reported here: the module is left
out of ``sys.modules`` and the main thread's own ``import`` raises the error, as without this module.
``MDGD_BACKGROUND_IMPORT=0`` in the environment turns it off (the imports then happen where they are needed).

What the front end imports (Open3D, which brings Dash, Plotly and Flask; SciPy's KD-tree; tqdm) is imported on the
calling thread before the background thread starts, so that no third-party package is ever imported by both threads
at once either (Python's per-module import locks make that safe in general, but a package whose import is circular
can then hand one thread a half-initialised module). The main thread needs them first anyway.
"""

from __future__ import annotations

import importlib
import os
import sys
import threading

__all__ = ["HEAVY_MODULES", "start", "wait", "running"]

HEAVY_MODULES = ("torch", "torch_geometric", "networkx")  # third-party only: they never import mdgd_pyg
# imported on the calling thread before the background one starts: what reading and the features import (Open3D
# brings Dash, Plotly, Flask, ...), so that no package is imported by both threads at once (see the docstring)
FRONT_END_MODULES = ("open3d", "scipy.spatial", "tqdm.auto")

_THREAD: list[threading.Thread] = []


def _import_all(modules: tuple[str, ...]) -> None:
    for name in modules:
        try:
            importlib.import_module(name)
        except Exception:  # noqa: BLE001 - the main thread's own import raises it again, with its traceback
            return


def start(modules: tuple[str, ...] = HEAVY_MODULES, first: tuple[str, ...] = FRONT_END_MODULES) -> bool:
    """Import ``first`` here (see the module docstring), then start importing ``modules`` on a daemon thread,
    unless they are imported already, a background import was started before, or ``MDGD_BACKGROUND_IMPORT=0``.
    Returns whether a thread was started."""
    if _THREAD or os.environ.get("MDGD_BACKGROUND_IMPORT", "1") == "0" or all(m in sys.modules for m in modules):
        return False
    _import_all(first)  # on this thread; a failure is raised again where the module is used
    thread = threading.Thread(target=_import_all, args=(tuple(modules),), name="mdgd-background-import", daemon=True)
    _THREAD.append(thread)
    thread.start()
    return True


def running() -> bool:
    """Whether a background import is under way."""
    return bool(_THREAD) and _THREAD[0].is_alive()


def wait() -> None:
    """Block until the background import (if any) has finished, successfully or not."""
    if _THREAD:
        _THREAD[0].join()
