"""What every study's plots share: one colour per series and how a figure is saved."""

from __future__ import annotations

from pathlib import Path


def colours(n: int):
    """n distinct colours: tab20's where they suffice, else evenly spaced hues."""
    import matplotlib

    if n <= 20:
        return [matplotlib.colormaps["tab20"](i) for i in range(n)]
    return [matplotlib.colormaps["hsv"](i / n) for i in range(n)]


def save(fig, path: Path) -> Path:
    """Lay ``fig`` out, write it as a PNG and close it; the path."""
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path
