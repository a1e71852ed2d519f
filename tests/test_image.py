"""Smoke test of the built container image, run the way a container runtime would run it.

The image named by ``CORRMAMBA_IMAGE`` (``deploy/image/build.sh`` builds it; ``.ci/run`` builds it and sets
the variable) is mounted with buildah and started in an ``unshare`` sandbox: its own PID namespace (the
entry point is PID 1, as in a pod), its own mount namespace with the image's root filesystem read-only and a
tmpfs on /tmp (as the Deployment's readOnlyRootFilesystem and emptyDir), the image's user, environment and
entry point, and a cgroup v1 CPU quota of one CPU where the machine lets us create one. Not covered: the
network namespace (the server shares the host's loopback) and seccomp/capability profiles.

Without the image, root, buildah or unshare the tests skip and say which is missing.
"""

from __future__ import annotations

import asyncio
import json
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from conftest import poll_until

IMAGE = os.environ.get("CORRMAMBA_IMAGE", "")
CPU_QUOTA = 1  # CPUs the sandbox's cgroup allows; the service must size its torch threads to it
pytestmark = pytest.mark.slow


def _missing() -> str | None:
    if not IMAGE:
        return "CORRMAMBA_IMAGE not set (deploy/image/build.sh builds the image; .ci/run builds and tests it)"
    if os.geteuid() != 0:
        return "needs root (buildah mount, unshare, chroot)"
    for tool in ("buildah", "unshare", "chroot"):
        if shutil.which(tool) is None:
            return f"{tool} not installed"
    r = subprocess.run(["unshare", "--pid", "--fork", "--mount", "true"], capture_output=True, timeout=30)
    if r.returncode != 0:
        return f"cannot create PID and mount namespaces: {r.stderr.decode().strip()}"
    r = subprocess.run(["buildah", "inspect", "--type", "image", IMAGE], capture_output=True, timeout=60)
    if r.returncode != 0:
        return f"image {IMAGE} not in local storage: {r.stderr.decode().strip()}"
    return None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cpu_cgroup() -> Path | None:
    """A fresh cgroup v1 CPU group with a quota of CPU_QUOTA CPUs, or None where cgroups are not writable."""
    parent = Path("/sys/fs/cgroup/cpu")
    if not (parent / "cpu.cfs_quota_us").exists():
        return None
    group = parent / f"corrmamba-image-test-{os.getpid()}"
    try:
        group.mkdir()
        period = int((group / "cpu.cfs_period_us").read_text())
        (group / "cpu.cfs_quota_us").write_text(str(CPU_QUOTA * period))
    except OSError:
        if group.exists():
            group.rmdir()
        return None
    return group


@dataclass
class Sandbox:
    url: str
    proc: subprocess.Popen
    log: Path
    rootfs: Path
    config: dict[str, Any]
    cgroup: Path | None

    def server_pid(self) -> int:
        """Host PID of the entry point (PID 1 inside the sandbox): the child unshare forked."""
        (child,) = Path(f"/proc/{self.proc.pid}/task/{self.proc.pid}/children").read_text().split()
        return int(child)

    def logs(self) -> str:
        return self.log.read_text(errors="replace")


def _sandbox_script(rootfs: Path, config: dict[str, Any], env: dict[str, str], cgroup: Path | None) -> str:
    user = config.get("User") or "0"
    uid, _, gid = user.partition(":")
    r = shlex.quote(str(rootfs))
    steps = [
        "set -e",
        # The image's root read-only, /tmp writable: what readOnlyRootFilesystem plus an emptyDir give a pod.
        f"mount --bind {r} {r}",
        f"mount -o remount,bind,ro {r}",
        f"mount -t tmpfs -o size=256m,mode=1777 tmpfs {r}/tmp",
        f"mount -t proc proc {r}/proc",
        f"mount --rbind /dev {r}/dev",
        f"mount -t tmpfs -o size=1m tmpfs {r}/sys",
    ]
    if cgroup is not None:
        # The pod's own CPU cgroup at the path a container sees, and this process inside it.
        steps += [f"mkdir -p {r}/sys/fs/cgroup/cpu", f"mount --bind {shlex.quote(str(cgroup))} {r}/sys/fs/cgroup/cpu",
                  f"echo $$ > {shlex.quote(str(cgroup))}/cgroup.procs"]
    argv = [*(config.get("Entrypoint") or []), *(config.get("Cmd") or [])]
    workdir = config.get("WorkingDir") or "/"
    inner = f"cd {shlex.quote(workdir)} && exec " + " ".join(shlex.quote(a) for a in argv)
    steps.append(
        f"exec chroot --userspec={uid}:{gid or uid} {r} env -i "
        + " ".join(shlex.quote(f"{k}={v}") for k, v in env.items())
        + " sh -c " + shlex.quote(inner)
    )
    return "\n".join(steps)


def _image_env(config: dict[str, Any], **overrides: str) -> dict[str, str]:
    env = dict(e.split("=", 1) for e in config.get("Env") or [])
    env.update(overrides)
    return env


def _wait(what: str, check, timeout: float, box: Sandbox):
    def died():
        if box.proc.poll() is not None:
            return f"sandbox exited with {box.proc.returncode}\n{box.logs()[-4000:]}"
        return None

    return poll_until(what, check, timeout, died)


@pytest.fixture(scope="module")
def box(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Sandbox]:
    import httpx

    why = _missing()
    if why:
        pytest.skip(f"image smoke test skipped: {why}")
    info = json.loads(subprocess.run(["buildah", "inspect", "--type", "image", IMAGE], capture_output=True,
                                     text=True, check=True, timeout=60).stdout)
    config = info["Docker"]["config"]
    ctr = subprocess.run(["buildah", "from", "--pull-never", "--quiet", IMAGE], capture_output=True, text=True,
                         check=True, timeout=120).stdout.strip()
    cgroup = None
    proc = None
    try:
        rootfs = Path(subprocess.run(["buildah", "mount", ctr], capture_output=True, text=True, check=True,
                                     timeout=60).stdout.strip())
        cgroup = _cpu_cgroup()
        port = _free_port()
        # Batching off (as `docker run -e` would set it): the SIGTERM test needs requests still queued.
        env = _image_env(config, CORRMAMBA_HOST="127.0.0.1", CORRMAMBA_PORT=str(port),
                         CORRMAMBA_MAX_BATCH_REQUESTS="1")
        log = tmp_path_factory.mktemp("image") / "serve.log"
        with log.open("w") as out:
            proc = subprocess.Popen(
                ["unshare", "--pid", "--fork", "--mount", "--ipc", "--uts", "--propagation", "private",
                 "sh", "-c", _sandbox_script(rootfs, config, env, cgroup)],
                stdout=out, stderr=subprocess.STDOUT)
        b = Sandbox(f"http://127.0.0.1:{port}", proc, log, rootfs, config, cgroup)
        # Model load + warm-up on one CPU of a small shared machine; the Deployment allows 150 s.
        _wait("/readyz 200", lambda: httpx.get(b.url + "/readyz", timeout=3).status_code == 200, 240, b)
        yield b
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()  # unshare's child is PID 1 of the sandbox: when unshare goes, the kernel ends it all
            proc.wait(timeout=30)
        subprocess.run(["buildah", "umount", ctr], capture_output=True, timeout=60)
        subprocess.run(["buildah", "rm", ctr], capture_output=True, timeout=60)
        if cgroup is not None:
            for _ in range(50):  # the group empties once its processes have been reaped
                try:
                    cgroup.rmdir()
                    break
                except OSError:
                    time.sleep(0.1)


def _scene(n: int, inlier_ratio: float, seed: int) -> dict[str, Any]:
    """Normalized correspondences of a random rigid two-view scene with a share of random outliers."""
    rng = np.random.default_rng(seed)
    angle = np.deg2rad(10.0)
    R = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    t = np.array([1.0, 0.1, 0.05])
    X = np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), rng.uniform(4, 8, n)])
    x1 = X[:, :2] / X[:, 2:]
    X2 = X @ R.T + t
    x2 = X2[:, :2] / X2[:, 2:]
    outliers = rng.random(n) > inlier_ratio
    x2[outliers] = rng.uniform(-0.5, 0.5, (int(outliers.sum()), 2))
    return {"correspondences": np.hstack([x1, x2]).tolist()}


def _status_field(pid: int, name: str) -> str:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(name + ":"):
            return line.split(":", 1)[1].strip()
    raise KeyError(name)


def test_runs_as_the_image_user_on_a_read_only_root(box: Sandbox) -> None:
    pid = box.server_pid()
    want_uid = int((box.config.get("User") or "0").split(":")[0])
    assert want_uid == 10001, "the Deployment's runAsUser is 10001"
    assert [int(u) for u in _status_field(pid, "Uid").split()] == [want_uid] * 4
    assert _status_field(pid, "NSpid").split()[-1] == "1", "the entry point is not PID 1 in its namespace"
    # The process's root mount is read-only: whatever the service writes goes to /tmp.
    root = [ln.split() for ln in Path(f"/proc/{pid}/mountinfo").read_text().splitlines() if ln.split()[4] == "/"]
    assert root and "ro" in root[-1][5].split(","), root
    # No compiler in the runtime image.
    for cc in ("g++", "gcc", "cc", "c++"):
        for d in ("usr/bin", "usr/local/bin"):
            assert not (box.rootfs / d / cc).exists(), f"{d}/{cc} in the runtime image"


def test_model_endpoint_reports_kernel_and_trained_weights(box: Sandbox) -> None:
    import httpx

    info = httpx.get(box.url + "/v1/model", timeout=10).json()
    assert info["scan_impl"] == "cpu_kernel", info
    assert info["trained"] is True, info
    health = box.config.get("Healthcheck", {}).get("Test", [])
    assert health and health[0] == "CMD", health
    # The image's own HEALTHCHECK, run inside the image as its user, against the live server.
    env = _image_env(box.config, CORRMAMBA_PORT=box.url.rsplit(":", 1)[1])
    user = box.config["User"]
    r = subprocess.run(["chroot", f"--userspec={user}", str(box.rootfs), "env", "-i",
                        *[f"{k}={v}" for k, v in env.items()], *health[1:]], capture_output=True, timeout=30)
    assert r.returncode == 0, r.stderr.decode()


def test_filter_and_pose_answer_real_requests(box: Sandbox) -> None:
    import httpx

    body = _scene(400, 0.6, seed=3)
    r = httpx.post(box.url + "/filter", json=body, timeout=120)
    assert r.status_code == 200, r.text
    doc = r.json()
    assert len(doc["probabilities"]) == 400 and len(doc["inliers"]) == 400
    assert np.array(doc["essential_matrix"]).shape == (3, 3)
    r = httpx.post(box.url + "/pose", json=body, timeout=120)
    assert r.status_code == 200, r.text
    pose = r.json()["pose"]
    assert pose is not None, r.json().get("pose_error")
    R = np.array(pose["R"])
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-6)
    bad = httpx.post(box.url + "/filter", json={"correspondences": [[0, 0, 0]]}, timeout=30)
    assert bad.status_code == 422, bad.text


def test_threads_follow_the_cgroup_cpu_quota(box: Sandbox) -> None:
    if box.cgroup is None:
        pytest.skip("cgroup CPU quota not tested: /sys/fs/cgroup/cpu is not a writable cgroup v1 hierarchy here")
    threads = re.findall(r"torch threads: (\d+)", box.logs())
    assert threads == [str(CPU_QUOTA)], box.logs()[-2000:]
    # The quota is enforced on the server, not only read by it.
    assert str(box.server_pid()) in (box.cgroup / "cgroup.procs").read_text().split()
    stat = dict(line.split() for line in (box.cgroup / "cpu.stat").read_text().splitlines())
    assert int(stat["nr_periods"]) > 0


def test_sigterm_answers_requests_in_flight_and_exits_zero(box: Sandbox) -> None:
    import httpx

    bodies = [_scene(1000, 0.5, seed=10 + k) for k in range(8)]

    def gauges() -> tuple[float, float]:
        """(requests in flight, requests admitted and validated so far)."""
        got = {}
        for line in httpx.get(box.url + "/metrics", timeout=10).text.splitlines():
            name, _, value = line.partition(" ")
            if name in ("corrmamba_in_flight_requests", "corrmamba_request_correspondences_count"):
                got[name] = float(value)
        return got.get("corrmamba_in_flight_requests", 0.0), got.get("corrmamba_request_correspondences_count", 0.0)

    async def load() -> list[Any]:
        async with httpx.AsyncClient(timeout=180, limits=httpx.Limits(max_connections=16)) as c:
            tasks = [asyncio.create_task(c.post(box.url + "/filter", json=b)) for b in bodies]

            async def all_admitted() -> bool:  # every request admitted and validated, several still open
                # (in flight alone also counts requests not yet admitted, which SIGTERM rightly refuses)
                n, validated = await asyncio.to_thread(gauges)
                return n >= 2 and validated >= len(tasks)

            t_stop = time.monotonic() + 60
            while not await all_admitted() and time.monotonic() < t_stop:
                await asyncio.sleep(0.02)
            os.kill(box.server_pid(), signal.SIGTERM)
            return await asyncio.gather(*tasks, return_exceptions=True)

    results = asyncio.run(load())
    codes = [r.status_code if isinstance(r, httpx.Response) else repr(r) for r in results]
    assert codes == [200] * len(bodies), codes
    # PID 1 ignores a re-raised SIGTERM it has no handler for, so the server's own exit status shows.
    assert box.proc.wait(timeout=120) == 0, box.logs()[-4000:]
    assert "Traceback" not in box.logs(), box.logs()[-4000:]
