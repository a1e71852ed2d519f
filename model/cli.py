"""`corrmamba` entry point (installed by pyproject); the commands and their dispatch: ``model.commands``."""

from __future__ import annotations

import sys

from model.commands import main

__all__ = ["main"]

if __name__ == "__main__":
    sys.exit(main())
