"""The `corrmamba` dispatcher's contract (docs/architecture.md, Commands): every command answers --help
(argparse formats help strings: a stray % used to crash one), only the chosen command's module is imported,
--json prints one JSON document as the last line of stdout, a failure exits 1 with a one-line reason."""

from __future__ import annotations

import contextlib
import io
import json
import subprocess
import sys

import pytest

from model.commands import COMMANDS, build_parser, main

from conftest import ROOT


@pytest.mark.parametrize("path", sorted(COMMANDS), ids=" ".join)
def test_help(path):
    argv = [*path, "--help"]
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit) as exit_:
        build_parser(argv).parse_args(argv)
    assert exit_.value.code == 0
    assert out.getvalue().startswith("usage: corrmamba " + " ".join(path))


def test_only_the_chosen_command_module_is_imported():
    """Parsing one command imports its module and no other command's, nor the service."""
    code = ("import sys; from model.commands import build_parser; build_parser(['data', 'synth']); "
            "print(sorted(m for m in sys.modules if m.startswith(('model.commands.', 'service'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT).stdout
    assert out.strip() == "['model.commands.data_synth']"


def test_json_document_is_the_last_line_of_stdout(tmp_path, capsys, monkeypatch):
    import h5py

    import model.runtime

    tuned = []
    monkeypatch.setattr(model.runtime, "tune_allocator", lambda: tuned.append(True))
    out = tmp_path / "s.h5"
    argv = ["data", "synth", "--out", str(out), "--pairs", "2", "--n-min", "20", "--n-max", "40", "--workers", "1",
            "--json"]
    assert main(argv) == 0 and tuned == [True]  # every command tunes the allocator first
    doc = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert doc["out"] == str(out) and doc["pairs"] == 2 and 20 <= doc["n_min"] <= doc["n_max"] <= 40
    with h5py.File(out) as f:
        assert sorted(f["xs"]) == ["0", "1"]


def test_a_failure_exits_1_with_a_one_line_reason(tmp_path, capsys, monkeypatch):
    import model.runtime

    monkeypatch.setattr(model.runtime, "tune_allocator", lambda: True)
    monkeypatch.delenv("CORRMAMBA_DEBUG", raising=False)
    argv = ["ship", "--ckpt", str(tmp_path / "missing.pt"), "--out", str(tmp_path / "w" / "x.pt")]
    assert main(argv) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("corrmamba: error: FileNotFoundError: ") and "missing.pt" in err[0]
    assert not (tmp_path / "w").exists()
    monkeypatch.setenv("CORRMAMBA_DEBUG", "1")  # the traceback instead
    with pytest.raises(FileNotFoundError):
        main(argv)
