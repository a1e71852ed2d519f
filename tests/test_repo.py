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


def _library_modules() -> dict[str, tuple[str, bool]]:
    """Dotted name -> (source, is a package) of every module under model/ (a package as its __init__)."""
    out = {}
    for path in sorted((ROOT / "model").rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        package = parts[-1] == "__init__"
        out[".".join(parts[:-1] if package else parts)] = (path.read_text(), package)
    return out


def _import_edges(name: str, source: str, modules: set[str], package: bool = False) -> set[str]:
    """The library modules ``name`` imports, at the top, inside a function or for type checking only (each
    is a dependency a reader follows); ``from package import module`` counts as the module."""
    package_name = name if package else name.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package_name.split(".")[: len(package_name.split(".")) - node.level + 1]
                base = ".".join(anchor + ([node.module] if node.module else []))
            out.add(base)
            out.update(f"{base}.{a.name}" for a in node.names)
    return {m for m in out if m in modules and m != name}


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of ``graph`` as the modules along it, or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(v: str) -> list[str] | None:
        state[v] = 1
        path.append(v)
        for w in sorted(graph[v]):
            if state.get(w) == 1:
                return path[path.index(w):] + [w]
            if w not in state and (found := visit(w)):
                return found
        state[v] = 2
        path.pop()
        return None

    for v in sorted(graph):
        if v not in state and (found := visit(v)):
            return found
    return None


def test_the_library_has_no_import_cycle():
    """Each module of model/ depends one way: no chain of imports, lazy or type-only ones included, leads back."""
    modules = _library_modules()
    graph = {n: _import_edges(n, src, set(modules), package) for n, (src, package) in modules.items()}
    assert _cycle(graph) is None, " -> ".join(_cycle(graph))
    # What the scan relies on: lazy, type-only and relative imports are edges, and a cycle is found.
    src = ("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from model.b import B\n"
           "def f():\n    from . import c\n")
    names = {"model.a", "model.b", "model.c", "model.p.d"}
    assert _import_edges("model.a", src, names) == {"model.b", "model.c"}
    assert _import_edges("model.p", "from . import d\n", names, package=True) == {"model.p.d"}
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]
