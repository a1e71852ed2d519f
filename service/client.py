"""Python clients for the service: ``Client`` (sync) and ``AsyncClient`` (asyncio), both over httpx and
returning numpy arrays. The binary body (service/binary.py) is the default: no float text either way.

    with Client("http://127.0.0.1:8000") as c:
        r = c.pose(pixels, K1=K1, K2=K2)        # r.inliers (N,) bool, r.R (3, 3), r.t (3,)
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

import httpx
import numpy as np

from service import binary


@dataclass
class FilterResult:
    probabilities: np.ndarray  # (N,) float32
    inliers: np.ndarray  # (N,) bool
    num_inliers: int
    essential_matrix: np.ndarray  # (3, 3) float64
    model_version: str


@dataclass
class PoseResult(FilterResult):
    R: np.ndarray | None = None  # (3, 3); None when no pose was found (see pose_error)
    t: np.ndarray | None = None  # (3,) unit
    pose_inliers: np.ndarray | None = None  # (N,) bool
    pose_method: str | None = None
    pose_input: str | None = None  # "filtered", "agreeing" or "all"
    pose_error: str | None = None


class ServiceError(Exception):
    """A non-2xx answer: ``status``, the server's ``detail`` and ``field``, and ``retry_after`` (s) on 503."""

    def __init__(self, status: int, detail: str, field: str | None = None, retry_after: float | None = None):
        super().__init__(f"HTTP {status}: {detail}")
        self.status, self.detail, self.field, self.retry_after = status, detail, field, retry_after


def _encode(correspondences, *, K1=None, K2=None, image_size1=None, image_size2=None, ratios=None,
            mutual=None, ransac: dict | None = None, use_binary: bool = True) -> tuple[bytes, dict[str, str]]:
    meta = {"K1": K1, "K2": K2, "image_size1": image_size1, "image_size2": image_size2, "ransac": ransac}
    if use_binary:
        body = binary.encode_request(np.asarray(correspondences, dtype=np.float32), ratios=ratios,
                                     mutual=mutual, **meta)
        return body, {"content-type": binary.MEDIA_TYPE, "accept": binary.MEDIA_TYPE}
    doc: dict[str, Any] = {"correspondences": np.asarray(correspondences, dtype=np.float64).tolist()}
    doc.update({k: np.asarray(v, dtype=np.float64).tolist() for k, v in meta.items()
                if v is not None and k != "ransac"})
    if ransac is not None:
        doc["ransac"] = ransac
    if ratios is not None:
        doc["ratios"] = np.asarray(ratios, dtype=np.float64).tolist()
    if mutual is not None:
        doc["mutual"] = np.asarray(mutual, dtype=bool).tolist()
    return json.dumps(doc).encode(), {"content-type": "application/json", "accept": "application/json"}


def _decode(resp: httpx.Response, pose: bool) -> FilterResult | PoseResult:
    if resp.status_code >= 400:
        try:
            err = resp.json()
            detail, field = err.get("detail", resp.text), err.get("field")
        except ValueError:
            detail, field = resp.text, None
        ra = resp.headers.get("retry-after")
        raise ServiceError(resp.status_code, str(detail), field, float(ra) if ra else None)
    if resp.headers.get("content-type", "").startswith(binary.MEDIA_TYPE):
        doc = binary.decode_response(resp.content)
    else:
        doc = resp.json()
    common = dict(
        probabilities=np.asarray(doc["probabilities"], dtype=np.float32),
        inliers=np.asarray(doc["inliers"], dtype=bool),
        num_inliers=int(doc["num_inliers"]),
        essential_matrix=np.asarray(doc["essential_matrix"], dtype=np.float64),
        model_version=doc["model_version"],
    )
    if not pose:
        return FilterResult(**common)
    p = doc.get("pose")
    if p is None:
        return PoseResult(**common, pose_error=doc.get("pose_error"))
    return PoseResult(**common, R=np.asarray(p["R"], dtype=np.float64),
                      t=np.asarray(p["t"], dtype=np.float64),
                      pose_inliers=np.asarray(p["inliers"], dtype=bool),
                      pose_method=p.get("method"),
                      pose_input=p.get("input"))


def _ransac(method, threshold_px, confidence, threshold_normalized) -> dict | None:
    r = {"method": method, "threshold_px": threshold_px, "confidence": confidence,
         "threshold_normalized": threshold_normalized}
    r = {k: v for k, v in r.items() if v is not None}
    return r or None


class _Base:
    def __init__(self, url: str, use_binary: bool, deadline_ms: float | None) -> None:
        self.url = url.rstrip("/")
        self.use_binary = use_binary
        self._headers = {"X-Deadline-Ms": str(deadline_ms)} if deadline_ms else {}

    def _prepare(self, correspondences, pose: bool, method=None, threshold_px=None, confidence=None,
                 threshold_normalized=None, **kw) -> tuple[str, bytes, dict[str, str]]:
        ransac = _ransac(method, threshold_px, confidence, threshold_normalized) if pose else None
        body, headers = _encode(correspondences, ransac=ransac, use_binary=self.use_binary, **kw)
        return f"{self.url}/{'pose' if pose else 'filter'}", body, {**headers, **self._headers}


class Client(_Base):
    """Synchronous client. ``filter``/``pose`` take (N, 4) correspondences and optional K1/K2 (3x3),
    image_size1/image_size2 ([w, h]), ratios (N,), mutual (N,); ``pose`` also method/threshold_px/
    confidence/threshold_normalized. Raises ``ServiceError`` on a non-2xx answer."""

    def __init__(self, url: str = "http://127.0.0.1:8000", *, use_binary: bool = True, timeout: float = 60.0,
                 deadline_ms: float | None = None, **httpx_kwargs) -> None:
        super().__init__(url, use_binary, deadline_ms)
        self._http = httpx.Client(timeout=timeout, **httpx_kwargs)

    def filter(self, correspondences, **kw) -> FilterResult:
        url, body, headers = self._prepare(correspondences, False, **kw)
        return _decode(self._http.post(url, content=body, headers=headers), False)

    def pose(self, correspondences, **kw) -> PoseResult:
        url, body, headers = self._prepare(correspondences, True, **kw)
        return _decode(self._http.post(url, content=body, headers=headers), True)

    def model(self) -> dict:
        r = self._http.get(f"{self.url}/v1/model")
        r.raise_for_status()
        return r.json()

    def ready(self) -> bool:
        try:
            return self._http.get(f"{self.url}/readyz").status_code == 200
        except httpx.TransportError:
            return False

    def metrics(self) -> str:
        return self._http.get(f"{self.url}/metrics").text

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class AsyncClient(_Base):
    """The asyncio twin of ``Client`` (same methods, awaitable); one instance serves many concurrent calls."""

    def __init__(self, url: str = "http://127.0.0.1:8000", *, use_binary: bool = True, timeout: float = 60.0,
                 deadline_ms: float | None = None, **httpx_kwargs) -> None:
        super().__init__(url, use_binary, deadline_ms)
        self._http = httpx.AsyncClient(timeout=timeout, **httpx_kwargs)

    async def filter(self, correspondences, **kw) -> FilterResult:
        url, body, headers = self._prepare(correspondences, False, **kw)
        return _decode(await self._http.post(url, content=body, headers=headers), False)

    async def pose(self, correspondences, **kw) -> PoseResult:
        url, body, headers = self._prepare(correspondences, True, **kw)
        return _decode(await self._http.post(url, content=body, headers=headers), True)

    async def model(self) -> dict:
        r = await self._http.get(f"{self.url}/v1/model")
        r.raise_for_status()
        return r.json()

    async def ready(self) -> bool:
        try:
            return (await self._http.get(f"{self.url}/readyz")).status_code == 200
        except httpx.TransportError:
            return False

    async def metrics(self) -> str:
        return (await self._http.get(f"{self.url}/metrics")).text

    async def close(self) -> None:
        await self._http.aclose()

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()
