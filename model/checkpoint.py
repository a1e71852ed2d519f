"""Checkpoints: config + weights + version string, loadable with ``torch.load(weights_only=True)``.

Two kinds share one format: full training checkpoints (fp32 weights, optimizer, step, RNG) kept outside
the repo, and the compact shipped checkpoint (fp16 weights only) in ``model/weights/``.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import torch

from model.network import CorrMamba, CorrMambaConfig

FORMAT = "corrmamba-checkpoint-v1"
WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
DEFAULT_WEIGHTS = WEIGHTS_DIR / "corrmamba.pt"


def save_checkpoint(path: str | Path, model: CorrMamba, version: str, trained: bool = True,
                    compact: bool = False, **extra: Any) -> Path:
    """Write atomically (tmp + rename) so an interrupted save never leaves a broken file. The bytes do not
    depend on the file name (torch names the archive after a path it is given, not after a file object), so a
    candidate keeps its SHA-256, and the evaluations that name it, when it is copied into place."""
    state = model.state_dict()
    if compact:  # fp16 storage for float weights: half the size, well inside fp32 inference tolerance
        state = {k: (v.half() if v.is_floating_point() else v) for k, v in state.items()}
    ckpt = {"format": FORMAT, "version": version, "trained": trained,
            "config": model.config.to_dict(), "state_dict": state, **extra}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "wb") as fh:
        torch.save(ckpt, fh)
    tmp.replace(path)
    return path


def read_checkpoint(path: str | Path) -> dict:
    ckpt = torch.load(Path(path), map_location="cpu", weights_only=True)
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise ValueError(f"{path} is not a CorrMamba checkpoint ({FORMAT})")
    return ckpt


def model_from_checkpoint(ckpt: dict) -> CorrMamba:
    model = CorrMamba(CorrMambaConfig.from_dict(ckpt["config"]))
    state = {k: v.float() if v.is_floating_point() else v for k, v in ckpt["state_dict"].items()}
    model.load_state_dict(state)
    return model


def load_model(path: str | Path) -> tuple[CorrMamba, dict]:
    ckpt = read_checkpoint(path)
    return model_from_checkpoint(ckpt), ckpt


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()
