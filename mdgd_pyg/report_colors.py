"""The colour of each scan in the outputs: :func:`scan_colors`, shared by ``overview.png`` and ``merged.ply``
(:mod:`mdgd_pyg.report`) and ``report.html`` (:mod:`mdgd_pyg.report_html`), which both import it from here, so
neither imports the other for it."""

from __future__ import annotations

import numpy as np

__all__ = ["scan_colors"]

_TAB10 = ("1f77b4 ff7f0e 2ca02c d62728 9467bd 8c564b e377c2 7f7f7f bcbd22 17becf").split()
_TAB20 = ("1f77b4 aec7e8 ff7f0e ffbb78 2ca02c 98df8a d62728 ff9896 9467bd c5b0d5 8c564b c49c94 e377c2 f7b6d2 "
          "7f7f7f c7c7c7 bcbd22 dbdb8d 17becf 9edae5").split()


def _hex_rgb(codes: list[str]) -> np.ndarray:
    return np.array([[int(c[k : k + 2], 16) / 255.0 for k in (0, 2, 4)] for c in codes])


def scan_colors(n: int) -> np.ndarray:
    """``(n, 3)`` distinct RGB colours in ``[0, 1]``: Matplotlib's tab10, then tab20, then ``n`` hues evenly
    spaced on the HSV circle (full saturation and value). Spelled out here so that writing the outputs does not
    import Matplotlib (about 1 s on a busy machine)."""
    if n <= 10:
        return _hex_rgb(_TAB10[:n])
    if n <= 20:
        return _hex_rgb(_TAB20[:n])
    import colorsys

    return np.array([colorsys.hsv_to_rgb(h, 1.0, 1.0) for h in np.arange(n) / n])
