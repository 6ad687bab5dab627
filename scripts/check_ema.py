"""What the EMA without warm-up cost: a finished teacher's EMA weights (its
best/ checkpoint) against its raw last-epoch weights (from state/), on a fixed
val subset (K = 8, N = 20, bf16, seed 0). Val, not test: a check of the
training recipe. Writes JSON for docs/results.md.

Usage: python scripts/check_ema.py runs/cpu/eth/teacher results/cpu/eth/teacher_val_raw_vs_ema.json
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch

from cddm.data.ethucy import resolve_data_root
from cddm.data.windows import load_windows
from cddm.eval.evaluate import evaluate_windows, val_subset
from cddm.store import checkpoint


def main(run: Path, out: Path) -> None:
    ema, card = checkpoint.load_checkpoint(run / "best")
    raw, _ = checkpoint.load_checkpoint(run / "best")
    state = checkpoint.load_tensors(run / "state" / "state.safetensors")
    raw.load_state_dict({k[len("model.") :]: v for k, v in state.items() if k.startswith("model.")})
    raw.eval()
    scene = card.data["scene"]
    val = load_windows(resolve_data_root(None), scene, "val", full_only=True)
    idx = val_subset(val, 128, 0)
    res = {
        name: evaluate_windows(m, val, idx, num_samples=20, steps=8, seed=0, precision="bf16")
        for name, m in (("ema", ema), ("raw_last_epoch", raw))
    }
    res["ema_decay"] = (card.train_config or {})["ema_decay"]
    res["scene"], res["windows"] = scene, len(idx)
    out.write_text(json.dumps(res, indent=2) + "\n")
    print(json.dumps(res))


if __name__ == "__main__":
    torch.set_num_threads(1)
    main(Path(sys.argv[1]), Path(sys.argv[2]))
