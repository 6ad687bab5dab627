"""A small synthetic nuScenes prediction split in AgentFormer's label format (18
columns): vehicles on straight lanes at 5-12 m/s, some turning, rows flagged as
prediction samples at every other frame where the track has 8 past and 6 future
frames. Written by tests; never real data."""

from __future__ import annotations

from pathlib import Path

import numpy as np

TYPES = ("Car", "Truck", "Bus")


def _row(frame: int, track: int, kind: str, x: float, y: float, yaw: float, flag: int) -> str:
    cols = [f"{frame:.1f}", f"{track:.1f}", kind] + ["-1.0"] * 7
    cols += ["2.0", "1.6", "4.6", f"{x:.3f}", "1.0", f"{y:.3f}", f"{yaw:.4f}", f"{flag:.1f}"]
    return " ".join(cols)


def write_scene(path: Path, *, seed: int, vehicles: int = 8, frames: int = 40) -> Path:
    rng = np.random.default_rng(seed)
    rows = []
    for track in range(1, vehicles + 1):
        start = int(rng.integers(0, frames // 3))
        length = int(rng.integers(16, frames - start + 1))
        speed = rng.uniform(5.0, 12.0)
        heading = rng.choice([0.0, np.pi / 2, np.pi, -np.pi / 2]) + rng.normal(0, 0.05)
        turn = rng.choice([0.0, 0.0, 0.15, -0.15])
        x, y = rng.uniform(-30, 30, size=2)
        kind = TYPES[int(rng.integers(0, len(TYPES)))]
        for k in range(length):
            f = start + k
            flag = int(k >= 7 and length - k > 6 and f % 2 == 0)
            rows.append((f, track, _row(f, track, kind, x, y, heading, flag)))
            x += speed * 0.5 * np.cos(heading) + rng.normal(0, 0.02)
            y += speed * 0.5 * np.sin(heading) + rng.normal(0, 0.02)
            heading += turn * 0.5
    path.write_text("".join(r + "\n" for _, _, r in sorted(rows)))
    return path


def write_root(root: Path) -> Path:
    """train (3 scenes), val (1) and test (1)."""
    for i, (split, n) in enumerate((("train", 3), ("val", 1), ("test", 1))):
        d = root / split
        d.mkdir(parents=True)
        for j in range(n):
            write_scene(d / f"scene-{100 * i + j:04d}.txt", seed=10 * i + j)
    return root
