"""Figures: a layer on top of the library, never imported by it.

Every function returns matplotlib Figures and leaves matplotlib's backend alone (the caller,
a notebook or the CLI, decides how they are shown or saved): `save_figures` writes a
{file name: Figure} mapping as PNG files and closes the figures.
"""

import os
from collections.abc import Mapping

import matplotlib.pyplot as plt
from matplotlib.figure import Figure

from ..io.files import atomic_open


def save_figures(figures: Mapping[str, Figure], out_dir: str, *, dpi: int = 110) -> list[str]:
    """Write each figure as `out_dir/<name>` (PNG, atomically) and close it; returns the paths.

    Args:
        figures: {file name: Figure}. out_dir: an existing directory. dpi: resolution.
    """
    paths = []
    for name, fig in figures.items():
        path = os.path.join(out_dir, name)
        with atomic_open(path, "wb") as handle:  # no half-written PNG on a failure
            fig.savefig(handle, format="png", dpi=dpi)
        plt.close(fig)
        paths.append(path)
    return paths


__all__ = ["save_figures"]
