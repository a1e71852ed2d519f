"""Shared test data: two-view scenes (normalized and in pixels), OANet dumps, request bodies and the
shipped predictor. Test modules import the plain generators (``from conftest import ...``) where they
need them at collection time (parametrize tables) and take the fixtures otherwise."""

from __future__ import annotations

import math
from pathlib import Path

import h5py
import numpy as np
import pytest

from model import geometry, native

ROOT = Path(__file__).resolve().parents[1]
# Real image pairs with GT live beside the repository, not in it; tests that need them skip without them.
REALPAIRS = ROOT.parent / "shared" / "data" / "realpairs"

# The ISA levels this run exercises (model.native.ISA_LEVELS from avx2 up to the CPU's, or up to the cap of
# CORRMAMBA_ISA): the kernel tests run once at each, so that one host also exercises the copies written for
# lesser CPUs; under CORRMAMBA_ISA=none there are none and only the plain twins run.
_RANK = {level: i for i, level in enumerate(native.ISA_LEVELS)}
HOST_ISA_LEVELS = [lv for lv in native.ISA_LEVELS[1:] if _RANK[lv] <= _RANK[native.isa_level()]]
# Whether the int8 GEMMs (dtype int8) run here: the bf16 GEMMs' levels and AVX512_VNNI.
INT8_GEMMS = (ext := native.load()) is not None and ext.int8_gemm_available()


def pytest_report_header(config) -> list[str]:
    """The CPU class, the ISA levels whose kernel copies run and those that cannot, and whether int8 ran: in
    the header, and again in the summary (``pytest_terminal_summary``), which ``-q`` (``make test``) keeps."""
    from model.runtime import cpu_class

    cls = cpu_class()
    missing = [lv for lv in native.ISA_LEVELS[1:] if lv not in HOST_ISA_LEVELS]
    return [f"CPU class: {cls.name} (auto: {cls.dtype} on {cls.gemms}; ISA cap from CORRMAMBA_ISA: "
            f"{native.isa_level() if native.isa_level() != native.cpu_isa_level() else 'none'})",
            f"kernel copies tested at ISA levels: {', '.join(HOST_ISA_LEVELS) or 'none (the plain twins only)'}; "
            f"not run: {', '.join(missing) or 'none'}",
            f"int8 GEMMs: {'tested' if INT8_GEMMS else 'not run (no AVX512_VNNI with AVX512_BF16 here)'}"]


def pytest_terminal_summary(terminalreporter) -> None:
    terminalreporter.section("kernel paths")
    for line in pytest_report_header(terminalreporter.config):
        terminalreporter.write_line(line)


@pytest.fixture(params=HOST_ISA_LEVELS)
def isa_level(request) -> str:
    """Runs the test with the extension's kernels capped at each ISA level this host runs; a test marked
    ``isa_min(level)`` skips below that level."""
    need = request.node.get_closest_marker("isa_min")
    if need is not None and _RANK[request.param] < _RANK[need.args[0]]:
        pytest.skip(f"needs ISA level {need.args[0]}")
    with native.isa_override(request.param):
        yield request.param


# The two pixel cameras of the service scenes.
K1 = np.array([[520.0, 0, 320], [0, 520, 240], [0, 0, 1]])
K2 = np.array([[600.0, 0, 330], [0, 590, 250], [0, 0, 1]])


def random_pose(rng: np.random.Generator, max_deg: float = 30.0) -> tuple[np.ndarray, np.ndarray]:
    """A rotation of 5..``max_deg`` degrees about a random axis and a unit translation."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    R = geometry.angle_axis_to_rotation(axis * math.radians(rng.uniform(5, max_deg)))
    t = rng.normal(size=3)
    return R, t / np.linalg.norm(t)


def two_view_set(rng: np.random.Generator, n: int = 200, pose=None, noise: float = 0.0, width: float = 2.0,
                 depth: tuple[float, float] = (4.0, 10.0), outliers: float = 0.0, outlier_range: float = 0.5):
    """Normalized correspondences (n, 4) of random 3D points seen by two cameras (x2 = R x1 + t).

    ``pose``: (R, t), or a function of ``rng`` drawing one after the points, or None for ``random_pose``.
    Gaussian ``noise`` on every coordinate; the last ``round(outliers * n)`` get a uniform second point in
    ±``outlier_range``. Returns (x, R, t, inlier mask)."""
    X = np.column_stack([rng.uniform(-width, width, (n, 2)), rng.uniform(*depth, n)])
    R, t = pose(rng) if callable(pose) else (random_pose(rng) if pose is None else pose)
    X2 = X @ R.T + t
    x = np.concatenate([X[:, :2] / X[:, 2:], X2[:, :2] / X2[:, 2:]], 1)
    if noise:
        x = x + noise * rng.normal(size=(n, 4))
    inlier = np.arange(n) < n - int(round(outliers * n))
    if not inlier.all():
        x[~inlier, 2:] = rng.uniform(-outlier_range, outlier_range, (int((~inlier).sum()), 2))
    return x, R, t, inlier


def pixel_scene(n: int, seed: int, outliers: float = 0.3) -> np.ndarray:
    """(n, 4) pixel correspondences (K1 → K2) of a random forward-sideways motion, 0.5 px noise, a random
    fraction ``outliers`` of them with a uniform second point: the service tests' request sets."""
    rng = np.random.default_rng(seed)

    def motion(r: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        return geometry.angle_axis_to_rotation(r.normal(0, 0.1, 3)), np.array([1.0, 0.1, 0.2]) + r.normal(0, 0.05, 3)

    x, *_ = two_view_set(rng, n, motion, depth=(4.0, 8.0))
    ones = np.ones((n, 1))
    p1, p2 = np.c_[x[:, :2], ones] @ K1.T, np.c_[x[:, 2:], ones] @ K2.T
    pix = np.c_[p1[:, :2], p2[:, :2]] + rng.normal(0, 0.5, (n, 4))
    bad = rng.random(n) < outliers
    pix[bad, 2:] = rng.uniform(0, 640, (int(bad.sum()), 2))
    return pix


def write_oanet_dump(path: Path, n_pairs: int = 4, n: int = 240, inlier_frac: float = 0.6, seed: int = 0,
                     side: bool = True, focal: float = 500.0) -> None:
    """Two-view sets in the OANet HDF5 layout: 0.3 px noise at ``focal``, the first ``inlier_frac`` true,
    the rest uniform outliers; ys = squared symmetric epipolar distance; ratios/mutual that separate the
    two kinds like real SIFT side information."""
    rng = np.random.default_rng(seed)
    with h5py.File(path, "w") as f:
        groups = {g: f.create_group(g) for g in ("xs", "ys", "Rs", "ts", "ratios", "mutuals", "f1s", "f2s")}
        for i in range(n_pairs):
            R = geometry.angle_axis_to_rotation(rng.normal(0, 0.15, 3))
            t = rng.normal(0, 1, 3)
            t = t / np.linalg.norm(t)
            x, _, _, inlier = two_view_set(rng, n, (R, t), noise=0.3 / focal, width=1.5, depth=(4.0, 8.0),
                                           outliers=1.0 - inlier_frac)
            ys = geometry.symmetric_epipolar_distance_np(x, R, t)
            ratios = np.where(inlier, rng.uniform(0.2, 0.7, n), rng.uniform(0.75, 1.0, n))
            mutual = inlier | (rng.random(n) < 0.2)
            k = str(i)
            groups["xs"][k] = x[None].astype(np.float64)
            groups["ys"][k] = ys[:, None]
            groups["Rs"][k] = R
            groups["ts"][k] = t[:, None]
            if side:
                groups["ratios"][k] = ratios[:, None].astype(np.float32)
                groups["mutuals"][k] = mutual[:, None]
            groups["f1s"][k] = np.array([focal])
            groups["f2s"][k] = np.array([focal])


@pytest.fixture(scope="session")
def predictor():
    """The shipped predictor (loaded once per test session)."""
    from model.predictor import Predictor

    return Predictor.load()


@pytest.fixture(scope="session")
def good_body() -> list[list[float]]:
    """A valid /filter or /pose correspondence list (16 pixel matches)."""
    return pixel_scene(16, 5).tolist()


def poll_until(what: str, check, timeout: float, died=None):
    """Polls ``check()`` every 0.5 s until it returns something truthy (returned) or ``timeout`` passes.
    ``died()`` may return a reason (e.g. "process exited with 1" and its log) to fail at once."""
    import time

    end = time.monotonic() + timeout
    last = None
    while time.monotonic() < end:
        reason = died() if died is not None else None
        if reason:
            pytest.fail(f"{what}: {reason}")
        try:
            last = check()
            if last:
                return last
        except Exception as exc:  # not up yet
            last = exc
        time.sleep(0.5)
    pytest.fail(f"{what}: not reached in {timeout:.0f} s (last: {last!r})")


class LiveServer:
    """The app on an ephemeral port of 127.0.0.1, served by uvicorn in a thread, with the test's predictor (a real
    HTTP server, for clients that open their own connections). ``with LiveServer(predictor) as srv: srv.url``."""

    def __init__(self, predictor, **settings) -> None:
        import socket
        import threading

        import uvicorn

        from service.app import create_app
        from service.settings import Settings

        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.url = f"http://127.0.0.1:{self.sock.getsockname()[1]}"
        app = create_app(Settings(**{"max_delay_ms": 5.0, "threads": 1, **settings}), predictor=predictor)
        self.server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="on"))
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.sock]}, daemon=True)

    def __enter__(self) -> LiveServer:
        import httpx

        self.thread.start()
        poll_until("service ready", lambda: httpx.get(self.url + "/readyz", timeout=5).status_code == 200, 240)
        return self

    def __exit__(self, *exc) -> None:
        self.server.should_exit = True
        self.thread.join(60)
