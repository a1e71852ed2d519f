"""`corrmamba` command line (design §3). Each subcommand lives in the module that owns the concept and
exposes ``add_arguments(parser)`` and ``main(args) -> int``; modules are imported only when used."""

from __future__ import annotations

import argparse
import importlib
import sys

# (command path) -> (module, help)
COMMANDS: dict[tuple[str, ...], tuple[str, str]] = {
    ("serve",): ("service.server", "run the HTTP service (default: shipped weights)"),
    ("bench", "scan"): ("model.scan_bench", "selective scan: kernel vs pure-PyTorch reference"),
    ("bench", "model"): ("model.bench", "end-to-end forward latency of the network"),
    ("bench", "service"): ("service.bench", "closed-loop load on a running service"),
    ("data", "synth"): ("model.data.synth", "random-geometry two-view sets (OANet HDF5)"),
    ("data", "render"): ("model.data.render", "photo-textured renders -> SIFT -> NN sets (OANet HDF5)"),
    ("train",): ("model.train", "train CorrMamba with checkpoints"),
    ("eval",): ("model.evaluate", "pose AUC of CorrMamba and classical baselines"),
    ("match",): ("model.match", "match one image pair and draw inliers/outliers"),
}


def _build_parser(argv: list[str]) -> tuple[argparse.ArgumentParser, str | None]:
    parser = argparse.ArgumentParser(prog="corrmamba", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    groups: dict[str, argparse._SubParsersAction] = {}
    selected = None
    for path, (module, help_) in COMMANDS.items():
        if len(path) == 1:
            p = sub.add_parser(path[0], help=help_)
        else:
            if path[0] not in groups:
                g = sub.add_parser(path[0], help=f"{path[0]} subcommands")
                groups[path[0]] = g.add_subparsers(dest="subcommand", required=True)
            p = groups[path[0]].add_parser(path[1], help=help_)
        p.set_defaults(_module=module)
        # Only the chosen command's module is imported (keeps --help and start-up fast).
        if list(path) == argv[: len(path)]:
            selected = module
            importlib.import_module(module).add_arguments(p)
    return parser, selected


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser, _ = _build_parser(argv)
    args = parser.parse_args(argv)
    try:
        return int(importlib.import_module(args._module).main(args) or 0)
    except KeyboardInterrupt:
        return 130
    except Exception as exc:  # one-line reason, non-zero exit (design §3)
        if "--debug" in argv or __import__("os").environ.get("CORRMAMBA_DEBUG"):
            raise
        print(f"corrmamba: error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
