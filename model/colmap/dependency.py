"""pycolmap, the optional dependency, imported in the order that keeps Pillow's PNG writer working."""

from __future__ import annotations

from types import ModuleType


def require_pycolmap() -> ModuleType:
    """The optional dependency, or an ImportError saying how to install it."""
    # The system zlib must be loaded before pycolmap's bundled one, or Pillow's PNG writer (matplotlib's
    # savefig) later crashes in deflateEnd with "free(): invalid pointer".
    import zlib  # noqa: F401

    try:
        import pycolmap
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("pycolmap is not installed: pip install -e '.[colmap]'") from exc
    return pycolmap
