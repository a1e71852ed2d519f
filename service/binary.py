"""Compact binary bodies (``application/octet-stream``) for large N: no float text parsing on either side.

Request (little-endian)::

    0   4 bytes   magic b"CMB1"
    4   uint32    N
    8   uint32    flags: bit 0 = ratios follow, bit 1 = mutual follows
    12  uint32    M = length of the metadata JSON
    16  M bytes   UTF-8 JSON object, may be empty (M = 0): optional K1, K2, image_size1, image_size2, ransac
        float32   N x 4 correspondences, row-major
        float32   N ratios      (if bit 0)
        uint8     N mutual 0/1  (if bit 1)

Response (sent when the request has ``Accept: application/octet-stream``)::

    0   4 bytes   magic b"CMR1"
    4   uint32    N
    8   uint32    flags: bit 0 = pose inliers follow
    12  uint32    M
    16  M bytes   UTF-8 JSON: the JSON response without its per-correspondence arrays
        float32   N probabilities
        uint8     N inliers 0/1
        uint8     N pose inliers 0/1 (if bit 0)
"""

from __future__ import annotations

import json
import struct

import numpy as np

REQUEST_MAGIC = b"CMB1"
RESPONSE_MAGIC = b"CMR1"
MEDIA_TYPE = "application/octet-stream"
_HEADER = struct.Struct("<4sIII")
HAS_RATIOS, HAS_MUTUAL = 1, 2
HAS_POSE_INLIERS = 1
# The metadata holds two 3x3 matrices, two sizes and the pose options: a few hundred bytes. The bound keeps
# a hostile length from buying a large parse.
MAX_METADATA_BYTES = 16384


class BinaryFormatError(ValueError):
    pass


def encode_request(x: np.ndarray, ratios=None, mutual=None, **meta) -> bytes:
    """Body for /filter or /pose; ``meta`` takes K1, K2, image_size1, image_size2, ransac (JSON-able)."""
    x = np.ascontiguousarray(x, dtype="<f4")
    if x.ndim != 2 or x.shape[1] != 4:
        raise ValueError(f"correspondences must be N x 4, got {x.shape}")
    meta_b = json.dumps(_jsonable({k: v for k, v in meta.items() if v is not None})).encode() if meta else b""
    if meta_b == b"{}":
        meta_b = b""
    flags = (HAS_RATIOS if ratios is not None else 0) | (HAS_MUTUAL if mutual is not None else 0)
    parts = [_HEADER.pack(REQUEST_MAGIC, len(x), flags, len(meta_b)), meta_b, x.tobytes()]
    if ratios is not None:
        parts.append(np.ascontiguousarray(ratios, dtype="<f4").tobytes())
    if mutual is not None:
        parts.append(np.ascontiguousarray(mutual, dtype=bool).astype(np.uint8).tobytes())
    return b"".join(parts)


def decode_request(body: bytes, max_correspondences: int) -> tuple[np.ndarray, np.ndarray | None,
                                                                  np.ndarray | None, dict]:
    """Returns (x (N, 4) float32, ratios, mutual, meta dict); raises BinaryFormatError naming the part."""
    if len(body) < _HEADER.size:
        raise BinaryFormatError(f"header: need {_HEADER.size} bytes, got {len(body)}")
    magic, n, flags, m = _HEADER.unpack_from(body)
    if magic != REQUEST_MAGIC:
        raise BinaryFormatError(f"magic: expected {REQUEST_MAGIC!r}, got {magic!r}")
    if flags & ~(HAS_RATIOS | HAS_MUTUAL):
        raise BinaryFormatError(f"flags: unknown bits {flags:#x}")
    if m > MAX_METADATA_BYTES:
        raise BinaryFormatError(f"metadata: {m} bytes exceed the limit of {MAX_METADATA_BYTES}")
    if n > max_correspondences:
        # Checked before the size so a huge N in a short body still reads as "too many".
        raise OverflowError(n)
    expected = _HEADER.size + m + 16 * n + (4 * n if flags & HAS_RATIOS else 0)
    expected += n if flags & HAS_MUTUAL else 0
    if len(body) != expected:
        raise BinaryFormatError(f"length: header says {expected} bytes, body has {len(body)}")
    off = _HEADER.size
    try:
        meta = json.loads(body[off:off + m]) if m else {}
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise BinaryFormatError(f"metadata: invalid JSON ({exc})") from None
    except RecursionError:
        raise BinaryFormatError("metadata: nested too deeply") from None
    except ValueError as exc:  # e.g. an integer beyond Python's digit limit
        raise BinaryFormatError(f"metadata: {exc}") from None
    if not isinstance(meta, dict):
        raise BinaryFormatError("metadata: must be a JSON object")
    off += m
    x = np.frombuffer(body, dtype="<f4", count=4 * n, offset=off).reshape(n, 4).astype(np.float32)
    off += 16 * n
    ratios = mutual = None
    if flags & HAS_RATIOS:
        ratios = np.frombuffer(body, dtype="<f4", count=n, offset=off).astype(np.float32)
        off += 4 * n
    if flags & HAS_MUTUAL:
        raw = np.frombuffer(body, dtype=np.uint8, count=n, offset=off)
        if np.any(raw > 1):
            raise BinaryFormatError("mutual: bytes must be 0 or 1")
        mutual = raw.astype(bool)
    return x, ratios, mutual, meta


def encode_response(doc: dict) -> bytes:
    """Binary form of a JSON response document (probabilities/inliers/pose inliers become arrays)."""
    doc = dict(doc)
    probs = np.asarray(doc.pop("probabilities"), dtype="<f4")
    inl = np.asarray(doc.pop("inliers"), dtype=bool).astype(np.uint8)
    flags, tail = 0, b""
    pose = doc.get("pose")
    if pose is not None:
        pose = dict(pose)
        tail = np.asarray(pose.pop("inliers"), dtype=bool).astype(np.uint8).tobytes()
        doc["pose"] = pose
        flags |= HAS_POSE_INLIERS
    meta = json.dumps(_jsonable(doc)).encode()
    head = _HEADER.pack(RESPONSE_MAGIC, len(probs), flags, len(meta))
    return b"".join([head, meta, probs.tobytes(), inl.tobytes(), tail])


def decode_response(body: bytes) -> dict:
    """Inverse of ``encode_response``: the JSON document with numpy arrays in place of the lists."""
    magic, n, flags, m = _HEADER.unpack_from(body)
    if magic != RESPONSE_MAGIC:
        raise BinaryFormatError(f"magic: expected {RESPONSE_MAGIC!r}, got {magic!r}")
    off = _HEADER.size
    doc = json.loads(body[off:off + m])
    off += m
    doc["probabilities"] = np.frombuffer(body, dtype="<f4", count=n, offset=off).copy()
    off += 4 * n
    doc["inliers"] = np.frombuffer(body, dtype=np.uint8, count=n, offset=off).astype(bool)
    off += n
    if flags & HAS_POSE_INLIERS:
        doc["pose"]["inliers"] = np.frombuffer(body, dtype=np.uint8, count=n, offset=off).astype(bool)
    return doc


def _jsonable(v):
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.generic):
        return v.item()
    return v
