"""The `corrmamba` commands: one thin module per command, each exposing ``add_arguments(parser)`` and
``main(args) -> int``. The library they call lives in ``model/`` (and ``service/`` for the HTTP side);
only the chosen command's module is imported, so ``--help`` and start-up stay fast and ``service`` is
imported only by ``serve`` and ``bench service``.

Conventions (docs/architecture.md): with ``--json`` a command prints exactly one JSON document, on one
line, as the last line of stdout; progress and logs go to stderr; exit status 0 on success, non-zero with
a one-line reason on failure (``CORRMAMBA_DEBUG=1`` shows the traceback instead).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

# (command path) -> (module, help)
COMMANDS: dict[tuple[str, ...], tuple[str, str]] = {
    ("serve",): ("model.commands.serve", "run the HTTP service (default: shipped weights)"),
    ("bench", "scan"): ("model.commands.bench_scan", "selective scan: kernel vs pure-PyTorch reference"),
    ("bench", "model"): ("model.commands.bench_model", "end-to-end forward latency of the network"),
    ("bench", "service"): ("model.commands.bench_service", "closed-loop load on a running service"),
    ("bench", "train"): ("model.commands.bench_train", "training steps per second (forward + backward + Adam)"),
    ("bench", "colmap"): ("model.commands.bench_colmap", "COLMAP vs CorrMamba verification, mapped and scored"),
    ("colmap", "verify"): ("model.commands.colmap", "CorrMamba as COLMAP's geometric verification of a database"),
    ("colmap", "reconstruct"): ("model.commands.colmap", "images -> SIFT -> matching -> verification -> sparse model"),
    ("data", "synth"): ("model.commands.data_synth", "random-geometry two-view sets (OANet HDF5)"),
    ("data", "render"): ("model.commands.data_render", "photo-textured renders -> SIFT -> NN sets (OANet HDF5)"),
    ("data", "posed"): ("model.commands.data_posed", "real posed photographs -> SIFT -> NN sets labelled in pixels, "
                        "train/val by scene (OANet HDF5)"),
    ("data", "card"): ("model.commands.data_card", "make the data files the model card lists, with its commands"),
    ("data", "figures"): ("model.commands.figures", "figures comparing generated and real data"),
    ("train",): ("model.commands.train", "train CorrMamba with checkpoints"),
    ("eval",): ("model.commands.eval", "pose AUC of CorrMamba and classical baselines"),
    ("match",): ("model.commands.match", "match one image pair and draw inliers/outliers"),
    ("ship",): ("model.commands.ship", "ship a training checkpoint as compact weights + model card"),
}


def build_parser(argv: list[str]) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="corrmamba", description="CorrMamba correspondence filter: "
                                     "service, data, training, evaluation")
    sub = parser.add_subparsers(dest="command", required=True)
    groups: dict[str, argparse._SubParsersAction] = {}
    for path, (module, help_) in COMMANDS.items():
        if len(path) == 1:
            p = sub.add_parser(path[0], help=help_)
        else:
            if path[0] not in groups:
                g = sub.add_parser(path[0], help=f"{path[0]} subcommands")
                groups[path[0]] = g.add_subparsers(dest="subcommand", required=True)
            p = groups[path[0]].add_parser(path[1], help=help_)
        p.set_defaults(_module=module)
        if list(path) == argv[: len(path)]:  # only the chosen command's module is imported
            importlib.import_module(module).add_arguments(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser(argv).parse_args(argv)
    from model.runtime import tune_allocator

    tune_allocator()  # before any tensor exists (model/runtime.py: ~40% of a forward was page faults)
    try:
        return int(importlib.import_module(args._module).main(args) or 0)
    except KeyboardInterrupt:
        return 130
    except Exception as exc:  # a one-line reason and a non-zero exit
        if os.environ.get("CORRMAMBA_DEBUG"):
            raise
        print(f"corrmamba: error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
