"""Every figure of the project, one module per family: ``training``, ``comparison``, ``sweep``.

Each function takes arrays or dicts already computed and writes one PNG; none
of them runs a simulation.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def save_png(fig, path, dpi: int = 110, **savefig_kwargs) -> Path:
    """Write ``fig`` to ``path`` as PNG atomically (temp name, then rename) and close it."""
    import matplotlib.pyplot as plt

    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".png")
    os.close(fd)
    os.chmod(tmp, 0o644)
    try:
        fig.savefig(tmp, dpi=dpi, format="png", **savefig_kwargs)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    finally:
        plt.close(fig)
    return path
