"""Figures of the commands: matplotlib, imported only when a figure is asked for."""

from __future__ import annotations

from typing import Any


def pyplot() -> Any:
    """Import matplotlib's pyplot with the file-only Agg backend.

    Raises
    ------
    RuntimeError
        With an installation hint, when matplotlib is not installed.
    """
    try:
        import matplotlib
    except ImportError:
        raise RuntimeError(
            "plotting needs matplotlib, which is not installed; "
            "install it with: pip install 'loopwatch[plots]'"
        ) from None
    matplotlib.use("Agg")  # no display: the figures only go to files
    import matplotlib.pyplot as plt

    return plt


def save(fig: Any, path: Any, dpi: int = 100) -> None:
    """Lay the figure out, write it to ``path`` and free it (pyplot keeps every open figure)."""
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    pyplot().close(fig)
