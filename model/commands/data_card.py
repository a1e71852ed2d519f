"""`corrmamba data card`: make the data files a model card lists, with the card's own commands.

    corrmamba data card [--card model/weights/corrmamba.json] [--only data/val_render.h5,...] [--dry-run]

A fresh machine has the shipped weights and their card, but not ``data/``: this runs each ``data`` entry's
recorded command (``corrmamba data synth|render|posed ...``, paths relative to the repository root, as
``corrmamba train --resume`` expects them) for every file that does not exist yet (one `data posed` run
writes its train and validation files both). Existing files are never overwritten. A card entry's note says
where today's code renders other scenes than the card's run saw (a profile changed since); the command is
still the one that made the file.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path

from model import checkpoint as ck

DATA_COMMANDS = (("data", "synth"), ("data", "render"), ("data", "posed"))
# The flags that name a command's output files.
OUT_FLAGS = ("--out", "--out-train", "--out-val")


def planned(card: dict, only: set[str] | None = None) -> list[tuple[str, list[str], bool]]:
    """(file, argv after `corrmamba`, exists) for each of the card's data entries (those in ``only``)."""
    out = []
    for entry in card.get("data", []):
        argv = shlex.split(entry["command"])
        if argv[0] != "corrmamba" or tuple(argv[1:3]) not in DATA_COMMANDS:
            raise ValueError(f"the card's data command for {entry['file']} is not `corrmamba data "
                             f"synth|render|posed`: {entry['command']!r}")
        writes = [argv[i + 1] for i, a in enumerate(argv[:-1]) if a in OUT_FLAGS]
        if entry["file"] not in writes:
            raise ValueError(f"the card's data entry {entry['file']} writes {', '.join(writes) or 'nothing'}")
        if only is None or entry["file"] in only:
            out.append((entry["file"], argv[1:], Path(entry["file"]).exists()))
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--card", default=str(ck.DEFAULT_WEIGHTS.with_suffix(".json")),
                   help="model card (default: the shipped weights')")
    p.add_argument("--only", default=None, help="comma list of the card's data files to make (default: all)")
    p.add_argument("--dry-run", action="store_true", help="print what would run")
    p.add_argument("--json", action="store_true")


def main(args: argparse.Namespace) -> int:
    from model.commands import main as cli_main

    card = json.loads(Path(args.card).read_text())
    only = {s for s in args.only.split(",") if s} if args.only else None
    plan = planned(card, only)
    if only is not None and len(plan) != len(only):
        missing = sorted(only - {f for f, _, _ in plan})
        raise ValueError(f"not data files of {args.card}: {', '.join(missing)}")
    report = []
    for file, argv, _ in plan:
        if Path(file).exists():  # also when an earlier entry's command made it
            print(f"{file}: exists, kept", file=sys.stderr)
            report.append({"file": file, "status": "kept"})
            continue
        print(f"{file}: corrmamba {shlex.join(argv)}", file=sys.stderr)
        if args.dry_run:
            report.append({"file": file, "status": "planned"})
            continue
        Path(file).parent.mkdir(parents=True, exist_ok=True)
        t = time.time()
        if cli_main(argv) != 0:
            raise RuntimeError(f"making {file} failed: corrmamba {shlex.join(argv)}")
        report.append({"file": file, "status": "made", "wall_s": round(time.time() - t, 1)})
    if args.json:
        print(json.dumps({"card": args.card, "files": report}))
    return 0
