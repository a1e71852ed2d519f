"""Every `corrmamba` command answers --help (argparse formats help strings: a stray % used to crash one)."""

from __future__ import annotations

import contextlib
import io

import pytest

from model.commands import COMMANDS, build_parser


@pytest.mark.parametrize("path", sorted(COMMANDS), ids=" ".join)
def test_help(path):
    argv = [*path, "--help"]
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit) as exit_:
        build_parser(argv).parse_args(argv)
    assert exit_.value.code == 0
    assert out.getvalue().startswith("usage: corrmamba " + " ".join(path))
