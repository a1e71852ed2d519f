"""The repository stands alone: no committed file points at a machine path, at documents that are not in
the repository, or at issue numbers of a tracker; every doc link inside the repo resolves."""

from __future__ import annotations

import ast
import re
import subprocess

import pytest

from conftest import ROOT

# Absolute paths of the machines the project was built on; code takes paths from flags instead.
MACHINE_PATH = re.compile(r"(?<![\w.~-])/(?:work|root|farm|home/\w+)/")
# Documents outside the repository (the repo's own docs/ explain what is needed).
OUTSIDE_DOC = re.compile(r"design\s*§|design\.md|shared[/]docs", re.IGNORECASE)
# Citations of a tracker's issues: "issue 6", "issue #6", "issues 3 and 4", "(#12)".
ISSUE_REF = re.compile(r"\bissues?\s*#?\d+|\(#\d+\)", re.IGNORECASE)


def _tracked_text_files() -> list[str]:
    try:
        out = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout: the tracked file list is unknown")
    files = []
    for name in out.decode().split("\0"):
        path = ROOT / name
        if not name or not path.is_file():
            continue
        data = path.read_bytes()
        if b"\0" not in data[:8192]:  # text only (weights and PNGs are binary)
            files.append(name)
    return files


def test_no_machine_paths_outside_docs_or_issue_citations():
    problems = []
    for name in _tracked_text_files():
        if name == "tests/test_repo.py":  # holds the patterns and their examples
            continue
        text = (ROOT / name).read_text(errors="replace")
        for i, line in enumerate(text.splitlines(), 1):
            for what, rx in (("machine path", MACHINE_PATH), ("outside document", OUTSIDE_DOC),
                             ("issue citation", ISSUE_REF)):
                if rx.search(line):
                    problems.append(f"{name}:{i}: {what}: {line.strip()[:100]}")
    assert not problems, "\n".join(problems)


def test_patterns_catch_what_they_are_for():
    # The test vectors are assembled so that this file itself holds no such path or reference.
    work, root = "/wo" + "rk/", "/ro" + "ot/"
    assert MACHINE_PATH.search(f'default="{work}data/train.h5"') and MACHINE_PATH.search(f"see {root}x")
    assert not MACHINE_PATH.search("../shared/data/realpairs") and not MACHINE_PATH.search(f"docs{work}x")
    design, shared = "des" + "ign", "sha" + "red/docs"
    assert OUTSIDE_DOC.search(f"({design} §4)") and OUTSIDE_DOC.search(f"see {shared}/{design}.md")
    assert ISSUE_REF.search("(issue 7)") and ISSUE_REF.search("fixes issue #12")
    assert not ISSUE_REF.search("no issues here") and not OUTSIDE_DOC.search("the design of the batcher")


def test_doc_links_resolve():
    broken = []
    for doc in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        for target in re.findall(r"\]\(([^)#\s]+)\)", doc.read_text()):
            if "://" not in target and not (doc.parent / target).exists():
                broken.append(f"{doc.relative_to(ROOT)} -> {target}")
    assert not broken, broken


def _imported_modules(source: str) -> set[str]:
    """Every module a file imports, at the top or inside a function."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module)
    return out


def test_the_library_imports_nothing_from_the_service():
    """model/ is the library; only the commands (model/commands/) may talk to the service."""
    offenders = []
    for path in sorted((ROOT / "model").rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        if rel.startswith("model/commands/"):
            continue
        for name in _imported_modules(path.read_text()):
            if name == "service" or name.startswith("service."):
                offenders.append(f"{rel}: {name}")
    assert not offenders, offenders
    assert "service.client" in _imported_modules("def f():\n    from service.client import Client\n")
