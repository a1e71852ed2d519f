"""The native library: the one C++ extension module built from model/csrc (the selective scan, the kNN, the
fused inference ops, the bf16 and fp32 GEMMs, the kernels' thread team, the native forward), its build, its
loading and the ISA level its kernels run at.

``load()`` builds it once (keyed by sources, flags and torch version, into a cache) or imports the cached
build, and returns the module, or None (with a loud warning) where it cannot be built or the CPU has no
AVX2/AVX-512: every caller then runs its plain PyTorch twin. ``python -m model.native --build`` builds it at
install time and fails if it does not load.

Environment: ``CORRMAMBA_ISA`` caps the ISA level of every kernel (``ISA_LEVELS``; default: the best the CPU
has; ``none``: no extension, the plain PyTorch twins everywhere), and ``set_isa`` does the same at run time;
``CORRMAMBA_EXT_DIR`` is the build cache.
"""

from __future__ import annotations

import argparse
import contextlib
import glob
import hashlib
import importlib.util
import logging
import os
import sys
import threading
import warnings
from types import ModuleType

import torch

log = logging.getLogger(__name__)

_CSRC = os.path.join(os.path.dirname(os.path.abspath(__file__)), "csrc")
# -fopenmp must reach the linker too, or at::parallel_for silently runs on one thread.
_CFLAGS = ["-O3", "-fopenmp", "-std=c++17"]
_LDFLAGS = ["-fopenmp"]
# The ISA levels (model/csrc/isa.h), in order: each runs the kernels of those before it too.
ISA_LEVELS = ("none", "avx2", "avx512", "avx512_bf16", "amx")
_isa_listeners: list = []  # caches of what the ISA level decides, cleared when it changes (set_isa)

_lock = threading.Lock()
_ext: ModuleType | None = None
_load_error: str | None = None
_tried = False


def _ext_dir() -> str:
    return os.environ.get("CORRMAMBA_EXT_DIR") or os.path.join(
        os.path.expanduser("~"), ".cache", "corrmamba", "torch_extensions"
    )


def _sources() -> list[str]:
    return sorted(glob.glob(os.path.join(_CSRC, "*.cpp")))


def _build_name() -> str:
    """Name keyed by sources, headers, flags and torch version: any change builds a fresh extension."""
    h = hashlib.sha256()
    for path in sorted(glob.glob(os.path.join(_CSRC, "*.cpp")) + glob.glob(os.path.join(_CSRC, "*.h"))):
        h.update(os.path.basename(path).encode())
        with open(path, "rb") as f:
            h.update(f.read())
    h.update(" ".join(_CFLAGS + ["|"] + _LDFLAGS).encode())
    h.update(torch.__version__.encode())
    return f"corrmamba_native_{h.hexdigest()[:12]}"


def _import_prebuilt(name: str, path: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot import {path}")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def load() -> ModuleType | None:
    """Build (the first time) or import the cached native library; thread-safe and idempotent.

    Returns the extension module, or None (with a warning, once) when it cannot be built or the CPU has
    no AVX2/AVX-512; callers then run their plain twins."""
    global _tried
    with _lock:
        if not _tried:
            _build()
            _tried = True
    return _ext if _ext is None or _ext.isa_level() > 0 else None


def _build() -> None:
    """Build or import the extension into ``_ext`` (a bad CORRMAMBA_ISA raises; a failed build warns)."""
    global _ext, _load_error
    want = _env_isa()
    try:
        from torch.utils.cpp_extension import load

        name = _build_name()
        build_dir = os.path.join(_ext_dir(), name)
        prebuilt = os.path.join(build_dir, f"{name}.so")
        if os.path.exists(prebuilt):
            # The name hashes sources, flags and torch: an existing .so is current. Import it directly:
            # cpp_extension.load would take a lock file, which fails on a read-only root filesystem.
            ext = _import_prebuilt(name, prebuilt)
        else:
            os.makedirs(build_dir, exist_ok=True)
            ext = load(
                name=name,
                sources=_sources(),
                extra_cflags=_CFLAGS,
                extra_ldflags=_LDFLAGS,
                extra_include_paths=[_CSRC],
                build_directory=build_dir,
                verbose=False,
            )
        if ext.cpu_isa_level() == 0:
            raise RuntimeError("CPU supports neither AVX-512 nor AVX2+FMA")
        if want is not None:
            ext.set_isa_cap(ISA_LEVELS.index(want))
        _ext = ext
    except Exception as exc:  # no compiler, headers, ISA...: keep serving, slowly, and say so loudly
        _load_error = f"{type(exc).__name__}: {exc}".strip().splitlines()[0][:500]
        msg = (
            "corrmamba: the native library (model/csrc) is unavailable "
            f"({_load_error}); falling back to the pure-PyTorch reference (~100x slower)"
        )
        log.warning(msg)
        warnings.warn(msg, RuntimeWarning, stacklevel=3)


def _env_isa() -> str | None:
    want = os.environ.get("CORRMAMBA_ISA", "").strip().lower()
    if not want:
        return None
    if want not in ISA_LEVELS:
        raise ValueError(f"CORRMAMBA_ISA must be one of {', '.join(ISA_LEVELS)}, got {want!r}")
    return want


def on_isa_change(fn):
    """Register ``fn`` (a ``functools.cache``d function of the ISA level) to be cleared by ``set_isa``."""
    _isa_listeners.append(fn)
    return fn


def isa_level() -> str:
    """The ISA level the extension's kernels run at (``ISA_LEVELS``): "none" without the extension."""
    ext = load()
    return "none" if ext is None else ISA_LEVELS[int(ext.isa_level())]


def cpu_isa_level() -> str:
    """The highest ISA level this CPU runs (whatever the cap): "none" where the extension does not load."""
    load()
    return "none" if _ext is None else ISA_LEVELS[int(_ext.cpu_isa_level())]


def set_isa(level: str | None) -> str:
    """Cap every kernel's ISA level at ``level`` (None: the CPU's best), so that one host runs the copies
    written for lesser CPUs; returns the level now in use. Models frozen before keep the packed weights of
    the level they were frozen at: freeze (build) them after the change."""
    if level is not None and level not in ISA_LEVELS:
        raise ValueError(f"ISA level must be one of {', '.join(ISA_LEVELS)}, got {level!r}")
    load()
    if _ext is not None:
        _ext.set_isa_cap(len(ISA_LEVELS) - 1 if level is None else ISA_LEVELS.index(level))
    for fn in _isa_listeners:
        fn.cache_clear()
    return isa_level()


@contextlib.contextmanager
def isa_override(level: str | None):
    """``set_isa(level)`` for the block, then back to the level before it."""
    before = None if _ext is None else ISA_LEVELS[int(_ext.isa_level())]
    cap_before = before if before != cpu_isa_level() else None
    set_isa(level)
    try:
        yield isa_level()
    finally:
        set_isa(cap_before)


def _main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m model.native", description="build/check the native library")
    parser.add_argument("--build", action="store_true", help="build (or import the cached) native library")
    args = parser.parse_args(argv)
    if args.build:
        logging.basicConfig(level=logging.WARNING)
    if load() is None:
        why = _load_error or ("capped at ISA level none" if _ext is not None else "no AVX2 or AVX-512 on this CPU")
        print(f"native library: unavailable ({why})")
        # A failed build is an install failure (an image would otherwise serve the ~100x slower reference).
        return 1 if args.build and _load_error else 0
    print(f"native library: {_ext.__name__} at ISA level {isa_level()} (CPU: {cpu_isa_level()}; cache {_ext_dir()})")
    return 0


if __name__ == "__main__":
    sys.exit(_main())
