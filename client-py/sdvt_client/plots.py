"""Pictures a person would rather look at: the composition heatmap (the paper's Figure 4)."""

from __future__ import annotations

import textwrap
from collections.abc import Sequence
from pathlib import Path


def composition_heatmap(tasks: Sequence[str], omegas: Sequence[Sequence[float]], title: str, path: Path) -> None:
    """Tasks x subtasks heatmap of terminal omega (rows need not sum to exactly 1)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    k = max((len(o) for o in omegas), default=0)
    grid = np.zeros((len(tasks), k))
    for i, o in enumerate(omegas):
        grid[i, : len(o)] = o
    fig, ax = plt.subplots(figsize=(1.0 + 0.55 * max(k, 1), 1.2 + 0.4 * max(len(tasks), 1)))
    image = ax.imshow(grid, vmin=0.0, vmax=1.0, cmap="viridis", aspect="auto")
    ax.set_xticks(range(k), [f"y{j + 1}" for j in range(k)])  # y1 ... yK, as in every heatmap
    ax.set_yticks(range(len(tasks)), tasks)
    for i in range(len(tasks)):
        for j in range(k):
            ax.text(
                j, i, f"{grid[i, j]:.2f}", ha="center", va="center", fontsize=7, color="w" if grid[i, j] < 0.6 else "k"
            )
    ax.set_xlabel("subtask")
    # Wrapped to the figure's width, so that a long title is not cut off.
    width_chars = max(30, int(fig.get_figwidth() * 72 / 9 * 1.6))
    ax.set_title(textwrap.fill(title, width_chars), fontsize=9)
    fig.colorbar(image, ax=ax, fraction=0.04)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
