"""Inference API shared by the service, `corrmamba eval` and `corrmamba match` (the network only; the pose
step after it is ``model.pipeline``).

A ``Predictor`` owns one network in eval mode and runs a list of correspondence sets as one padded batch.
It is not thread-safe: the service calls it from its single model worker thread.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from model.pipeline import check_pose_rule
from model.runtime import BF16_DOT_GEMMS, INT8_GEMMS, forward_threads, team_threads

log = logging.getLogger("corrmamba")


@dataclass
class MatchInput:
    """One client's set, already in normalized camera coordinates."""

    x: np.ndarray  # (N, 4) float
    ratios: np.ndarray | None = None  # (N,) Lowe ratio d1/d2 in (0, 1]
    mutual: np.ndarray | None = None  # (N,) bool

    def __len__(self) -> int:
        return len(self.x)


@dataclass
class MatchOutput:
    logits: np.ndarray  # (N,) float32, last layer, input order
    probabilities: np.ndarray  # (N,) float32 = sigmoid(logit)
    inliers: np.ndarray  # (N,) bool, logit > threshold
    essential: np.ndarray  # (3, 3) float64, weighted 8-point of the last layer


@dataclass
class ModelInfo:
    name: str
    version: str
    params: int
    scan_impl: str  # "cpu_kernel" or "reference"
    dtype: str  # "fp32" | "bf16" | "int8" (model.runtime.DTYPES)
    trained: bool
    weights: str  # path of the checkpoint, or "untrained (random init)"
    threshold: float
    pose_rule: str = "filter"  # model.pipeline.POSE_RULES: what /pose runs after the filter (the card's)
    sha256: str | None = None  # of the weights file (what a card's figures must name); None untrained
    cpu_class: str = "none"  # model.runtime.CPU_CLASSES: the ISA level the kernels run at
    cpu_isa: str = "none"  # the highest ISA level this CPU has (above cpu_class when CORRMAMBA_ISA caps it)
    gemms: str = ""  # where this dtype's GEMMs run


def _gemm_path(dtype: str) -> str:
    """Where ``dtype``'s GEMMs run in this process (the class's own dtype: its ``gemms``)."""
    from model.fast import bf16_gemm_ext, bf16_gemms_native
    from model.runtime import cpu_class

    cls = cpu_class()
    if dtype == cls.dtype:
        return cls.gemms
    if dtype == "bf16" and cls.dtype == "int8":  # the class's int8 on a CPU without AVX512_VNNI
        return BF16_DOT_GEMMS
    if dtype == "int8":
        return INT8_GEMMS
    if dtype == "bf16":
        return "the extension's bf16 GEMMs" if bf16_gemm_ext() is not None else (
            "PyTorch's bf16 GEMMs (oneDNN)" if bf16_gemms_native() else "PyTorch's plain bf16 GEMMs")
    return "the extension's linear_f32"


def side_channels(n: int, ratios: np.ndarray | None, mutual: np.ndarray | None) -> np.ndarray:
    """(N, 3) = [ratio, mutual, available]. Side information counts as available when ratios are given
    (a missing mutual flag is then 0); without ratios all three are 0, as in training drop-out."""
    side = np.zeros((n, 3), dtype=np.float32)
    if ratios is not None:
        side[:, 0] = np.asarray(ratios, dtype=np.float32)
        if mutual is not None:
            side[:, 1] = np.asarray(mutual, dtype=np.float32)
        side[:, 2] = 1.0
    return side


def pad_batch(sets: list[MatchInput]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Pads sets into x (B, Nmax, 4), side (B, Nmax, 3) and mask (B, Nmax), or None for one non-empty set
    (nothing padded). Nmax is at least 1: a batch of empty sets runs as one padded point each (the kernels
    take no zero-row operands), as an empty set padded beside others does, and gets empty outputs."""
    if len(sets) == 1 and len(sets[0]) > 0:  # one set: nothing to pad (and no copies to make)
        s, n = sets[0], len(sets[0])
        x = np.ascontiguousarray(s.x, dtype=np.float32).reshape(1, n, 4)
        return torch.from_numpy(x), torch.from_numpy(side_channels(n, s.ratios, s.mutual)[None]), None
    nmax = max(1, max(len(s) for s in sets))
    B = len(sets)
    x = np.zeros((B, nmax, 4), dtype=np.float32)
    side = np.zeros((B, nmax, 3), dtype=np.float32)
    mask = np.zeros((B, nmax), dtype=bool)
    for i, s in enumerate(sets):
        n = len(s)
        x[i, :n] = s.x
        side[i, :n] = side_channels(n, s.ratios, s.mutual)
        mask[i, :n] = True
    return torch.from_numpy(x), torch.from_numpy(side), torch.from_numpy(mask)


class Predictor:
    """One CorrMamba network in eval mode, fp32 or bf16 (weights converted once), run by the fast paths
    (``model.fast``) where this CPU has them, else plainly."""

    def __init__(self, model, info: ModelInfo, threshold: float = 0.0):
        self.model = model.eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.info = info
        self.threshold = float(threshold)
        self.dtype = info.dtype
        self.max_threads = torch.get_num_threads()  # the budget; ``forward_threads`` picks per forward
        from model.fast import FastCorrMamba, freeze, native_forward, use_int8_gemms
        from model.native import load
        from model.network import set_compute_dtype

        self._ext = load()  # its kernels' thread team (``model.runtime.team_threads``)
        set_compute_dtype(self.model, torch.float32 if info.dtype == "fp32" else torch.bfloat16)
        if info.dtype == "int8":
            use_int8_gemms(self.model)
        freeze(self.model)  # the predictor's weights never change
        self.fast = FastCorrMamba(self.model)
        # The whole forward as one extension call where it applies (``native_forward``); CORRMAMBA_NATIVE=0:
        # the Python fast forward.
        if os.environ.get("CORRMAMBA_NATIVE", "1") != "0":
            native_forward(self.fast)

    @classmethod
    def load(cls, weights: str | Path | None = None, dtype: str = "fp32",
             threshold: float | None = None) -> Predictor:
        """``weights`` None = the shipped checkpoint; when none is shipped, an untrained (random, seed 0)
        network with ``info.trained`` False — said loudly, never silently."""
        from model import checkpoint as ck
        from model.fast import bf16_gemms_native
        from model.native import cpu_isa_level, load
        from model.network import CorrMamba, count_parameters
        from model.runtime import cpu_class, resolve_dtype
        from model.scan import scan_implementation

        dtype = resolve_dtype(dtype)
        load()
        if dtype == "bf16" and not bf16_gemms_native():
            log.warning("bf16 on a CPU without bf16 GEMMs (no AMX, no AVX-512 BF16): PyTorch's plain bf16 GEMMs "
                        "run 6-10x slower than fp32 here; --dtype auto picks fp32")
        path = Path(weights) if weights is not None else ck.DEFAULT_WEIGHTS
        card: dict = {}
        sha = None
        if path.exists():
            model, ckpt = ck.load_model(path)
            version, trained, where = ckpt["version"], bool(ckpt.get("trained", True)), str(path)
            sha = ck.file_sha256(path)
            card_path = path.with_suffix(".json")
            if card_path.exists():
                card = json.loads(card_path.read_text())
        elif weights is not None:
            raise FileNotFoundError(f"weights file not found: {path}")
        else:
            torch.manual_seed(0)
            model = CorrMamba()
            version, trained, where = "untrained-0", False, "untrained (random init)"
            log.warning("no shipped weights at %s: running an UNTRAINED CorrMamba (random init)", path)
        if threshold is None:
            threshold = float(card.get("threshold", 0.0))
        # Checked at start-up, not at the first /pose.
        pose_rule = check_pose_rule(str(card.get("pose_rule", "filter")),
                                    f"model card {path.with_suffix('.json')}: pose_rule")
        info = ModelInfo(name="CorrMamba", version=version, params=count_parameters(model),
                         scan_impl=scan_implementation(), dtype=dtype, trained=trained, weights=where,
                         threshold=threshold, pose_rule=pose_rule, sha256=sha, cpu_class=cpu_class().name,
                         cpu_isa=cpu_isa_level(), gemms=_gemm_path(dtype))
        return cls(model, info, threshold)

    def _forward(self, sets: list[MatchInput], trace=None) -> dict:
        x, side, mask = pad_batch(sets)
        n = forward_threads(x.shape[0] * x.shape[1], self.max_threads, self.dtype)
        # Process-wide setting: fine, the predictor is used from one thread at a time (see the module doc).
        if torch.get_num_threads() != n:
            torch.set_num_threads(n)
        with self._team(hold=n == 1):
            # The native forward straight, not through the module call and inference mode (it builds no
            # graph): right after a forward the caches are cold, and each Python step costs tens of µs.
            if trace is None and self.fast.native is not None:
                out = self.fast.native_outputs(x, side, mask)
                if out is not None:
                    return out
            with torch.inference_mode():
                return self.fast(x, side, mask, trace=trace)

    @property
    def forward_path(self) -> str:
        """"native" where the whole forward is one extension call (``model.fast.native``), "python" where the
        Python fast forward runs it (``model.fast.forward``), else "plain" (``model.network``)."""
        from model.fast import fast_kind

        if self.fast.native is not None:
            return "native"
        return "python" if fast_kind(self.model) is not None else "plain"

    @contextlib.contextmanager
    def _team(self, hold: bool):
        """The kernels' thread team for one forward (``model.runtime.team_threads``), given back after it: the
        process may train or evaluate with OpenMP next. ``hold``: its workers stay awake for the forward's
        length, which pays only with torch on one thread; beside torch's own OpenMP workers (fp32 from 1500
        points) they sleep between regions instead of taking their core (fp32, N = 2000: 109 ms, against
        127 held)."""
        team = team_threads(self.max_threads) if self._ext is not None else 0
        if not team:
            yield
            return
        before = self._ext.set_threads(team)
        if hold:
            self._ext.hold(True)
        try:
            yield
        finally:
            if hold:
                self._ext.hold(False)
            self._ext.set_threads(before)

    def predict(self, sets: list[MatchInput], trace=None) -> list[MatchOutput]:
        """Runs all sets as one padded batch; each output equals the set run alone. ``trace`` (a
        ``model.network.DecisionTrace``) records or replays the network's discrete choices."""
        if not sets:
            return []
        out = self._forward(sets, trace)
        # Whole-batch passes, few ops: right after a forward the caches are cold, and each small op then
        # costs tens of µs. (The outputs are the forward's own fresh tensors: their arrays need no copy.)
        last = out["logits"][-1].float()  # the tensor itself where it is fp32 already
        logits = last.numpy()
        prob = torch.sigmoid(last).numpy()
        E = out["essentials"][-1].numpy().astype(np.float64)
        inliers = logits > self.threshold
        return [MatchOutput(logits=logits[i, :n], probabilities=prob[i, :n], inliers=inliers[i, :n],
                            essential=E[i]) for i, n in enumerate(len(s) for s in sets)]

    def order(self, s: MatchInput) -> np.ndarray:
        """The first layer's learned CSLB sequence: input indices in sequence order."""
        out = self._forward([s])
        return out["order"][0].numpy().copy()

    def warmup(self, sizes: tuple[int, ...] = (64, 512, 2000)) -> None:
        rng = np.random.default_rng(0)
        for n in sizes:
            self.predict([MatchInput(rng.uniform(-0.5, 0.5, (n, 4)).astype(np.float32))])
