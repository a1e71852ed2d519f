"""`corrmamba serve`: the HTTP service (``service/``) under uvicorn; every setting is a flag."""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from service.settings import add_setting_flags

    add_setting_flags(parser)


def main(args: argparse.Namespace) -> int:
    from service.server import main as serve

    return serve(args)
