"""`corrmamba ship`: a training checkpoint → compact fp16 weights in ``model/weights/`` plus the model card.

    corrmamba ship --ckpt RUN/best.pt --pose-rule filter [--eval-json reports.json]
                   [--selection-json selection.json] [--previous model/weights/corrmamba.json]

The card records the exact training command, data, steps, wall time, machine, validation metrics, the
evaluation JSON and the SHA-256 of the weights file (a test checks card and file agree), the rule /pose runs
after the filter, and the figures that chose it and the weights (``selection``: validation sets only). Real
training files (``corrmamba data posed``) enter ``data`` with their scenes and licenses, read from the files;
``--previous`` (the card being replaced) carries its data lineage over and is recorded as ``previous_model``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from model import checkpoint as ck
from model.network import count_parameters
from model.pipeline import POSE_RULES, check_pose_rule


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


def data_entries(files: list[str]) -> list[dict]:
    """Card ``data`` entries for the files among ``files`` that record the command that wrote them (`corrmamba
    data posed`, `data render`): the command, the pairs and, for posed photographs, per scene the license, kind
    and source. Other files give none."""
    import h5py

    from model.data.posed import file_stats

    entries = []
    for file in files:
        if not file.endswith(".h5") or not Path(file).exists():
            continue
        with h5py.File(file, "r") as f:
            attrs = dict(f.attrs)
            pairs = len(f["xs"]) if "xs" in f else 0
        if "command" not in attrs:
            continue
        entry = {"file": file, "command": str(attrs["command"]), "split": str(attrs["split"]), "pairs": pairs}
        if attrs.get("source") == "corrmamba data posed":
            scenes = json.loads(attrs["scenes"])
            per_scene = file_stats(file, float(attrs["inlier_px"]), float(attrs["outlier_px"]))["pairs_per_scene"]
            licenses, kinds, sources = (json.loads(attrs[k]) for k in ("licenses", "kinds", "sources"))
            entry["scenes"] = {name: {"pairs": per_scene.get(name, 0), "license": licenses[name],
                                      "kind": kinds[name], "source": sources[name]} for name in scenes}
        entries.append(entry)
    return entries


def ship(ckpt_path: str | Path, out: str | Path = ck.DEFAULT_WEIGHTS, eval_json: dict | None = None,
         threshold: float = 0.0, notes: str = "", pose_rule: str = "filter", selection: dict | None = None,
         previous: dict | None = None) -> dict:
    """Exports the checkpoint and writes its card; ``previous`` is the card being replaced (or None)."""
    check_pose_rule(pose_rule, "pose_rule")
    model, ckpt = ck.load_model(ckpt_path)
    meta = ckpt.get("meta", {})
    out = Path(out)
    ck.save_checkpoint(out, model, version=ckpt["version"], trained=True, compact=True,
                       step=int(ckpt.get("step", 0)), wall_s=float(ckpt.get("wall_s", 0.0)), meta=meta,
                       metrics=ckpt.get("metrics", {}))
    sha = ck.file_sha256(out)
    check_evaluation(eval_json or {}, sha)
    check_evaluation(selection or {}, sha)
    files = [f for key in ("data", "val") for f in str(meta.get(key) or "").split(",") if f]
    recorded = data_entries(list(dict.fromkeys(files)))
    lineage = [d for d in (previous or {}).get("data", []) if d["file"] not in {e["file"] for e in recorded}]
    card = {
        "name": "CorrMamba",
        "version": ckpt["version"],
        "weights_file": out.name,
        "sha256": sha,
        "storage": "fp16 (loaded as fp32)",
        "params": count_parameters(model),
        "config": model.config.to_dict(),
        "threshold": threshold,
        "pose_rule": pose_rule,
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
            "checkpoint": f"{Path(ckpt_path).as_posix()}: step {int(ckpt.get('step', 0))}",
        },
        "validation": ckpt.get("metrics", {}),
        "selection": selection or {},
        "evaluation": eval_json or {},
        "data": lineage + recorded,
        "notes": notes,
    }
    if previous:
        card["training"]["init"] = f"{previous['weights_file']} {previous['version']}"
        card["previous_model"] = {"version": previous["version"], "sha256": previous["sha256"],
                                  "pose_rule": previous.get("pose_rule", "filter")}
    out.with_suffix(".json").write_text(json.dumps(card, indent=2) + "\n")
    return card


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--ckpt", required=True)
    p.add_argument("--out", default=str(ck.DEFAULT_WEIGHTS))
    p.add_argument("--eval-json", default=None, help="file with `corrmamba eval --json` output(s): a JSON "
                   "object mapping a dataset name to its eval document")
    p.add_argument("--threshold", type=float, default=0.0)
    p.add_argument("--notes", default="")
    p.add_argument("--pose-rule", default="filter", choices=POSE_RULES,
                   help="what /pose runs after the filter (model.pipeline.pose_after_filter), chosen on validation")
    p.add_argument("--selection-json", default=None, help="like --eval-json: the validation evaluations that "
                   "chose the weights and the rule (measured on the shipped file)")
    p.add_argument("--previous", default=None, help="the card these weights replace: its data lineage is "
                   "carried over and it is recorded as previous_model")


def main(args: argparse.Namespace) -> int:
    def read(path: str | None) -> dict | None:
        return json.loads(Path(path).read_text()) if path else None

    card = ship(args.ckpt, args.out, read(args.eval_json), args.threshold, args.notes, args.pose_rule,
                read(args.selection_json), read(args.previous))
    print(json.dumps({"weights": args.out, "sha256": card["sha256"], "steps": card["training"]["steps"]}))
    return 0
