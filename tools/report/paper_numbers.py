"""Published numbers of the CDDM paper, for side-by-side tables only.

Table III, minADE20 / minFDE20 (m) at K = 128, 64, 32, 16, 8, 4, 2.
"Baseline" is the H=256 model (PD-accelerated below 128 steps); DDIM, PD and
CDDM are the H=16 models. Never used for training or selection.
"""

from __future__ import annotations

import statistics
from collections.abc import Callable
from pathlib import Path
from typing import Any, Final

PAPER_STEPS: Final = (128, 64, 32, 16, 8, 4, 2)

# scene -> method -> list of (ADE, FDE) in PAPER_STEPS order
TABLE_III: Final[dict[str, dict[str, list[tuple[float, float]]]]] = {
    "eth": {
        "Baseline": [
            (0.41, 0.70),
            (0.42, 0.70),
            (0.42, 0.69),
            (0.43, 0.71),
            (0.45, 0.69),
            (0.46, 0.69),
            (0.49, 0.68),
        ],
        "DDIM": [
            (0.43, 0.76),
            (0.43, 0.75),
            (0.43, 0.75),
            (0.42, 0.74),
            (0.44, 0.80),
            (0.46, 0.84),
            (0.52, 1.02),
        ],
        "PD": [
            (0.43, 0.76),
            (0.47, 0.74),
            (0.44, 0.73),
            (0.45, 0.78),
            (0.47, 0.77),
            (0.49, 0.78),
            (0.58, 0.77),
        ],
        "CDDM": [
            (0.43, 0.76),
            (0.43, 0.74),
            (0.43, 0.69),
            (0.44, 0.69),
            (0.44, 0.70),
            (0.46, 0.69),
            (0.49, 0.74),
        ],
    },
    "hotel": {
        "Baseline": [
            (0.17, 0.28),
            (0.16, 0.28),
            (0.17, 0.30),
            (0.17, 0.31),
            (0.19, 0.33),
            (0.18, 0.29),
            (0.18, 0.31),
        ],
        "DDIM": [
            (0.17, 0.29),
            (0.17, 0.29),
            (0.16, 0.28),
            (0.17, 0.29),
            (0.18, 0.30),
            (0.19, 0.32),
            (0.24, 0.43),
        ],
        "PD": [
            (0.17, 0.29),
            (0.19, 0.33),
            (0.20, 0.35),
            (0.20, 0.36),
            (0.21, 0.36),
            (0.22, 0.38),
            (0.22, 0.36),
        ],
        "CDDM": [
            (0.17, 0.29),
            (0.17, 0.29),
            (0.19, 0.32),
            (0.19, 0.33),
            (0.17, 0.28),
            (0.18, 0.31),
            (0.18, 0.31),
        ],
    },
    "univ": {
        "Baseline": [
            (0.22, 0.42),
            (0.22, 0.42),
            (0.23, 0.42),
            (0.23, 0.42),
            (0.24, 0.43),
            (0.24, 0.43),
            (0.25, 0.43),
        ],
        "DDIM": [
            (0.23, 0.45),
            (0.23, 0.45),
            (0.23, 0.45),
            (0.23, 0.46),
            (0.24, 0.48),
            (0.26, 0.51),
            (0.30, 0.62),
        ],
        "PD": [
            (0.23, 0.45),
            (0.24, 0.47),
            (0.25, 0.46),
            (0.25, 0.43),
            (0.25, 0.44),
            (0.26, 0.45),
            (0.29, 0.45),
        ],
        "CDDM": [
            (0.23, 0.45),
            (0.23, 0.42),
            (0.24, 0.42),
            (0.23, 0.43),
            (0.24, 0.42),
            (0.26, 0.44),
            (0.27, 0.44),
        ],
    },
    "zara1": {
        "Baseline": [
            (0.21, 0.38),
            (0.20, 0.37),
            (0.21, 0.40),
            (0.21, 0.40),
            (0.22, 0.42),
            (0.21, 0.38),
            (0.21, 0.39),
        ],
        "DDIM": [
            (0.25, 0.45),
            (0.24, 0.44),
            (0.24, 0.44),
            (0.24, 0.44),
            (0.24, 0.46),
            (0.24, 0.46),
            (0.27, 0.55),
        ],
        "PD": [
            (0.25, 0.45),
            (0.25, 0.48),
            (0.27, 0.54),
            (0.28, 0.57),
            (0.31, 0.62),
            (0.32, 0.63),
            (0.32, 0.62),
        ],
        "CDDM": [
            (0.25, 0.45),
            (0.21, 0.41),
            (0.21, 0.41),
            (0.21, 0.41),
            (0.21, 0.39),
            (0.21, 0.40),
            (0.22, 0.40),
        ],
    },
    "zara2": {
        "Baseline": [
            (0.17, 0.32),
            (0.16, 0.32),
            (0.17, 0.34),
            (0.17, 0.35),
            (0.18, 0.35),
            (0.18, 0.33),
            (0.18, 0.36),
        ],
        "DDIM": [
            (0.19, 0.35),
            (0.19, 0.34),
            (0.19, 0.35),
            (0.19, 0.34),
            (0.19, 0.34),
            (0.19, 0.35),
            (0.20, 0.38),
        ],
        "PD": [
            (0.19, 0.35),
            (0.19, 0.36),
            (0.20, 0.38),
            (0.21, 0.40),
            (0.22, 0.42),
            (0.24, 0.43),
            (0.23, 0.46),
        ],
        "CDDM": [
            (0.19, 0.35),
            (0.17, 0.34),
            (0.20, 0.36),
            (0.21, 0.38),
            (0.18, 0.34),
            (0.19, 0.36),
            (0.20, 0.37),
        ],
    },
    "avg": {
        "Baseline": [
            (0.24, 0.42),
            (0.23, 0.42),
            (0.24, 0.43),
            (0.24, 0.44),
            (0.25, 0.45),
            (0.25, 0.42),
            (0.26, 0.43),
        ],
        "DDIM": [
            (0.25, 0.46),
            (0.25, 0.45),
            (0.25, 0.45),
            (0.25, 0.46),
            (0.26, 0.47),
            (0.27, 0.50),
            (0.31, 0.60),
        ],
        "PD": [
            (0.25, 0.46),
            (0.27, 0.48),
            (0.27, 0.49),
            (0.28, 0.51),
            (0.29, 0.52),
            (0.30, 0.53),
            (0.33, 0.53),
        ],
        "CDDM": [
            (0.25, 0.46),
            (0.24, 0.44),
            (0.25, 0.44),
            (0.26, 0.45),
            (0.25, 0.43),
            (0.26, 0.44),
            (0.27, 0.45),
        ],
    },
    # the vehicle benchmark (8 observed + 6 future steps at 2 Hz)
    "nuscenes": {
        "Baseline": [
            (0.47, 0.76),
            (0.52, 0.86),
            (0.54, 0.88),
            (0.55, 0.87),
            (0.54, 0.93),
            (0.58, 0.97),
            (0.66, 1.05),
        ],
        "DDIM": [
            (0.51, 0.87),
            (0.51, 0.83),
            (0.51, 0.84),
            (0.51, 0.85),
            (0.55, 0.92),
            (0.61, 1.00),
            (0.68, 1.07),
        ],
        "PD": [
            (0.51, 0.87),
            (0.54, 0.93),
            (0.57, 0.93),
            (0.56, 0.94),
            (0.59, 0.97),
            (0.62, 1.09),
            (0.74, 1.02),
        ],
        "CDDM": [
            (0.51, 0.87),
            (0.52, 0.85),
            (0.52, 0.89),
            (0.54, 0.88),
            (0.54, 0.88),
            (0.59, 0.95),
            (0.69, 0.96),
        ],
    },
}


def paper_value(scene: str, method: str, steps: int) -> tuple[float, float] | None:
    """(ADE, FDE) of the paper's Table III, or None where it has no such cell."""
    if steps not in PAPER_STEPS:
        return None
    return TABLE_III[scene][method][PAPER_STEPS.index(steps)]


# MID's evaluation code scales ETH errors by this; we never do (context lines only)
MID_ETH_SCALE = 0.6


def paper_avg_eth_unscaled(
    method: str, steps: int, scenes: tuple[str, ...]
) -> tuple[float, float] | None:
    """The paper's five-scene average of ``method`` at ``steps`` with only its ETH row
    divided by :data:`MID_ETH_SCALE` (the scale our unscaled ETH rows are on, if the
    paper's carry MID's factor), or None where a cell is missing. Context, never a target."""
    cells = [paper_value(sc, method, steps) for sc in scenes]
    if any(c is None for c in cells):
        return None
    scale = [MID_ETH_SCALE if sc == "eth" else 1.0 for sc in scenes]
    pairs = [(c[0] / f, c[1] / f) for c, f in zip(cells, scale, strict=True) if c is not None]
    return statistics.fmean(a for a, _ in pairs), statistics.fmean(b for _, b in pairs)


def steps_axis(ax: Any, ylabel: str, legend_size: int = 7) -> None:
    """A matplotlib axis of accuracy against K as the paper draws it: K on a base-2 log
    scale at the paper's steps, falling to the right; the shared look of the figures."""
    ax.set_xscale("log", base=2)
    ax.set_xticks(list(PAPER_STEPS), [str(k) for k in PAPER_STEPS])
    ax.invert_xaxis()
    ax.set_xlabel("sampling steps K")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=legend_size)


def ours_vs_paper_figure(
    png: Path,
    title: str,
    methods: tuple[tuple[str, str], ...],
    ours: Callable[[str, int], tuple[float, float] | None],
    paper: Callable[[str, int], tuple[float, float] | None],
) -> bool:
    """minADE20 and minFDE20 against K, one colour per ``(run, method)`` of ``methods``:
    ours (``ours(run, K)``, solid) beside the paper's (``paper(method, K)``, dotted).
    Written to ``png`` only where at least one point of ours exists; returns whether."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    drawn = False
    for i, (ax, name) in enumerate(zip(axes, ("minADE20", "minFDE20"), strict=True)):
        for (run, method), color in zip(methods, ("k", "C0", "C1", "C2"), strict=True):
            mine = [(k, v[i]) for k in PAPER_STEPS if (v := ours(run, k)) is not None]
            theirs = [(k, v[i]) for k in PAPER_STEPS if (v := paper(method, k)) is not None]
            if mine:
                ax.plot(*zip(*mine, strict=True), "o-", color=color, ms=4, label=f"{method} (ours)")
                drawn = True
            if theirs:
                label = f"{method} (paper)"
                ax.plot(*zip(*theirs, strict=True), ":", color=color, lw=1, label=label)
        steps_axis(ax, f"{name} (m)", legend_size=6)
    fig.suptitle(title)
    return save_figure(fig, png, drawn)


def save_figure(fig: Any, png: Path, drawn: bool) -> bool:
    """Lay out ``fig``, write it to ``png`` if anything was ``drawn``, close it; returns
    ``drawn``."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    if drawn:
        png.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(png, dpi=110)
    plt.close(fig)
    return drawn
