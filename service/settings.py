"""Service settings: defaults < environment variables ``CORRMAMBA_<NAME>`` < `corrmamba serve` flags.

Every field of ``Settings`` is one environment variable (upper-cased name) and one flag (``--kebab-name``);
the table in docs/service.md is generated from the same metadata, so the three never drift apart.
"""

from __future__ import annotations

import argparse
import math
import os
from dataclasses import MISSING, dataclass, field, fields
from pathlib import Path

from model.pipeline import DEFAULT_POSE_METHOD, MIN_CORRESPONDENCES, POSE_METHODS
from model.runtime import DTYPES

# Requests admitted before SIGTERM get at most this share of the drain budget as their deadline.
DEADLINE_SHARE_OF_DRAIN = 0.8

ENV_PREFIX = "CORRMAMBA_"
# A JSON correspondence written with full float64 precision: a row of four 24-character numbers with
# separators (~106 bytes), its ratio (~26) and mutual flag (~7), rounded up.
BYTES_PER_CORRESPONDENCE = 160


def _opt(default, help_: str, flag: str | None = None):
    return field(default=default, metadata={"help": help_, "flag": flag})


@dataclass(frozen=True)
class Settings:
    host: str = _opt("0.0.0.0", "interface to bind (0.0.0.0 inside a container)")
    port: int = _opt(8000, "TCP port")
    weights: str | None = _opt(None, "checkpoint path; empty = the shipped default weights")
    dtype: str = _opt("auto", "compute dtype: auto (the CPU class's), fp32, bf16 or int8")
    threshold: float | None = _opt(None, "inlier logit threshold; empty = the checkpoint's")
    threads: int = _opt(0, "torch intra-op threads; 0 = the CPU limit (cgroup quota / affinity)")
    max_batch_requests: int = _opt(
        16, "most requests in one model batch (1 disables batching)", "--max-batch")
    max_batch_correspondences: int = _opt(
        4096, "padded budget of one batch: requests x largest N (keeps the working set in cache)"
    )
    solo_correspondences: int = _opt(256, "sets with more correspondences than this run alone")
    max_delay_ms: float = _opt(2.0, "longest wait for a batch to fill after its oldest request arrived")
    queue_max_requests: int = _opt(
        256, "admission bound: requests being read, parsed, queued or computed (beyond: 503 + Retry-After, "
        "before the body is read)")
    queue_max_correspondences: int = _opt(262144, "admission bound: queued correspondences (beyond: 503)")
    max_correspondences: int = _opt(8192, "largest N per request (beyond: 413)")
    max_body_bytes: int = _opt(
        0, "request body limit in bytes (beyond: 413); 0 = the largest legal JSON request at "
        "max_correspondences (BYTES_PER_CORRESPONDENCE each + 64 KiB)")
    deadline_ms: float = _opt(
        10000.0, "default deadline of a whole request: read, parse, queue, model, pose (header X-Deadline-Ms; "
        "never beyond 80 % of drain_timeout_s)")
    retry_after_s: int = _opt(1, "Retry-After seconds sent with 503")
    pose_workers: int = _opt(2, "threads for robust pose estimation (never the model thread)")
    thread_nice: int = _opt(
        10, "nice steps of the model and pose threads below the event loop (Linux per-thread nice, inherited "
        "by the model's OpenMP and kernel team), so the loop, which refuses and times out requests, gets a "
        "core first; 0 = the same priority")
    pose_method: str = _opt(DEFAULT_POSE_METHOD, "default /pose estimator: magsac, ransac or poselib")
    drain_timeout_s: float = _opt(
        30.0, "on SIGTERM: the whole drain (open connections, then the batcher) ends within this")
    stuck_batch_s: float = _opt(60.0, "a batch on the model thread longer than this fails /healthz")
    log_level: str = _opt("info", "uvicorn log level")

    def __post_init__(self) -> None:
        if self.dtype not in DTYPES:
            raise ValueError(f"dtype must be one of {', '.join(DTYPES)}, got {self.dtype!r}")
        if self.pose_method not in POSE_METHODS:
            raise ValueError(f"pose_method must be one of {POSE_METHODS}, got {self.pose_method!r}")
        for name in ("max_batch_requests", "max_batch_correspondences", "queue_max_requests",
                     "queue_max_correspondences", "pose_workers"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1")
        if self.max_body_bytes < 0 or self.stuck_batch_s <= 0:
            raise ValueError("max_body_bytes must be >= 0 and stuck_batch_s > 0")
        if not 0 <= self.thread_nice <= 19:
            raise ValueError("thread_nice must be in [0, 19]")
        if self.max_correspondences < MIN_CORRESPONDENCES:
            raise ValueError(f"max_correspondences must be >= {MIN_CORRESPONDENCES}")
        if self.max_delay_ms < 0 or self.deadline_ms <= 0 or self.drain_timeout_s < 0:
            raise ValueError("max_delay_ms, drain_timeout_s must be >= 0 and deadline_ms > 0")

    @property
    def body_limit(self) -> int:
        """Bytes one request body may have."""
        return self.max_body_bytes or self.max_correspondences * BYTES_PER_CORRESPONDENCE + 65536

    @property
    def deadline_cap_s(self) -> float:
        """Longest deadline a request gets: one admitted before SIGTERM is answered within the drain. 80 % of
        the budget, so a capped request's 504 is written before uvicorn cancels whatever is still open."""
        return DEADLINE_SHARE_OF_DRAIN * self.drain_timeout_s if self.drain_timeout_s > 0 else math.inf

    @classmethod
    def from_env(cls, environ: dict[str, str] | None = None, **overrides) -> Settings:
        """Defaults overridden by ``CORRMAMBA_*`` variables, then by ``overrides`` (flags)."""
        env = os.environ if environ is None else environ
        values = {}
        for f in fields(cls):
            raw = env.get(ENV_PREFIX + f.name.upper())
            if raw is not None:
                values[f.name] = _parse(f, raw)
        values.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**values)


def _base_type(f) -> type:
    t = f.type if isinstance(f.type, str) else f.type.__name__
    return {"int": int, "float": float, "str": str}[t.split("|")[0].strip()]


def _parse(f, raw: str):
    if raw == "" and "None" in str(f.type):
        return None
    try:
        return _base_type(f)(raw)
    except ValueError as exc:
        raise ValueError(f"{ENV_PREFIX}{f.name.upper()}: cannot parse {raw!r}") from exc


def flag_name(f) -> str:
    return f.metadata.get("flag") or "--" + f.name.replace("_", "-")


def add_setting_flags(parser: argparse.ArgumentParser) -> None:
    """One flag per setting; default None so that unset flags leave env/defaults in force."""
    for f in fields(Settings):
        default = f.default if f.default is not MISSING else None
        parser.add_argument(
            flag_name(f), dest=f.name, type=_base_type(f), default=None,
            # argparse formats help with %: a literal one ("80 %") must be doubled
            help=f"{f.metadata['help']} (env {ENV_PREFIX}{f.name.upper()}, default {default})".replace("%", "%%"),
        )


def settings_from_args(args: argparse.Namespace) -> Settings:
    return Settings.from_env(**{f.name: getattr(args, f.name, None) for f in fields(Settings)})


def settings_table() -> str:
    """Markdown table of all settings (docs/service.md)."""
    rows = ["| flag | environment variable | default | meaning |", "|---|---|---|---|"]
    for f in fields(Settings):
        env = ENV_PREFIX + f.name.upper()
        rows.append(f"| `{flag_name(f)}` | `{env}` | `{f.default}` | {f.metadata['help']} |")
    return "\n".join(rows)


def cpu_limit() -> int:
    """CPUs this process may use: the cgroup v2/v1 quota (a Kubernetes CPU limit) and the affinity mask."""
    n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    quota = None
    try:
        q, p = Path("/sys/fs/cgroup/cpu.max").read_text().split()[:2]
        if q != "max":
            quota = int(q) / int(p)
    except (OSError, ValueError):
        try:
            q = int(Path("/sys/fs/cgroup/cpu/cpu.cfs_quota_us").read_text())
            p = int(Path("/sys/fs/cgroup/cpu/cpu.cfs_period_us").read_text())
            if q > 0:
                quota = q / p
        except (OSError, ValueError):
            pass
    if quota is not None:
        n = min(n, max(1, math.ceil(quota)))
    return max(1, n)

