"""`corrmamba ship`: a training checkpoint → compact fp16 weights in ``model/weights/`` plus the model card.

    corrmamba ship --ckpt RUN/best.pt [--eval-json realpairs_eval.json] [--threshold 0]

The card records the exact training command, data, steps, wall time, machine, validation metrics, the
evaluation JSON and the SHA-256 of the weights file (a test checks card and file agree).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from model import checkpoint as ck
from model.network import count_parameters


def check_evaluation(evaluation: dict, sha256: str) -> None:
    """Every evaluation document that ran a model must have run the shipped file itself: a card's figures
    from the fp32 checkpoint differ from those of its fp16 export by rounding-level near-tie swaps."""
    for name, doc in evaluation.items():
        model = doc.get("model")
        if model is None:  # classical methods only: no weights involved
            continue
        if model.get("sha256") != sha256:
            raise ValueError(f"evaluation {name!r} was measured on {model.get('weights')!r} "
                             f"(sha256 {model.get('sha256')}), not on the shipped file (sha256 {sha256}): "
                             "rerun its `corrmamba eval` with --weights set to the shipped file")


def ship(ckpt_path: str | Path, out: str | Path = ck.DEFAULT_WEIGHTS, eval_json: dict | None = None,
         threshold: float = 0.0, notes: str = "") -> dict:
    model, ckpt = ck.load_model(ckpt_path)
    meta = ckpt.get("meta", {})
    out = Path(out)
    ck.save_checkpoint(out, model, version=ckpt["version"], trained=True, compact=True,
                       step=int(ckpt.get("step", 0)), wall_s=float(ckpt.get("wall_s", 0.0)), meta=meta,
                       metrics=ckpt.get("metrics", {}))
    sha = ck.file_sha256(out)
    check_evaluation(eval_json or {}, sha)
    card = {
        "name": "CorrMamba",
        "version": ckpt["version"],
        "weights_file": out.name,
        "sha256": sha,
        "storage": "fp16 (loaded as fp32)",
        "params": count_parameters(model),
        "config": model.config.to_dict(),
        "threshold": threshold,
        "training": {
            "command": meta.get("command", ""),
            "data": meta.get("data", ""),
            "val": meta.get("val", ""),
            "batch": meta.get("batch"),
            "max_n": meta.get("max_n"),
            "bf16": meta.get("bf16"),
            "seed": meta.get("seed"),
            "steps": int(ckpt.get("step", 0)),
            "wall_s": round(float(ckpt.get("wall_s", 0.0)), 1),
            "machine": meta.get("machine", ""),
        },
        "validation": ckpt.get("metrics", {}),
        "evaluation": eval_json or {},
        "notes": notes,
    }
    out.with_suffix(".json").write_text(json.dumps(card, indent=2) + "\n")
    return card


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--ckpt", required=True)
    p.add_argument("--out", default=str(ck.DEFAULT_WEIGHTS))
    p.add_argument("--eval-json", default=None, help="file with `corrmamba eval --json` output(s): a JSON "
                   "object mapping a dataset name to its eval document")
    p.add_argument("--threshold", type=float, default=0.0)
    p.add_argument("--notes", default="")


def main(args: argparse.Namespace) -> int:
    ev = json.loads(Path(args.eval_json).read_text()) if args.eval_json else None
    card = ship(args.ckpt, args.out, ev, args.threshold, args.notes)
    print(json.dumps({"weights": args.out, "sha256": card["sha256"], "steps": card["training"]["steps"]}))
    return 0
