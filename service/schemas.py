"""HTTP request/response models (docs/service.md), the validation shared by the JSON and binary bodies, and
the wire format of the answers.

Pydantic checks structure (types, row lengths, K shape) and names the failing field; ``to_match_set``
checks values (finite, ranges, lengths against N) on numpy arrays, so the binary body gets the same rules.
``filter_document`` and ``pose_document`` turn the library's outputs (``MatchOutput``, ``PoseResult``) into
the documents the response models describe; the models forbid fields they do not name, so a test that
validates every answer against its ``response_model`` catches any drift between the two.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from model import geometry
from model.pipeline import MIN_CORRESPONDENCES, POSE_METHODS, POSE_RULES, PoseResult

if TYPE_CHECKING:  # torch is imported only where a predictor runs
    from model.predictor import MatchOutput

MAX_PIXEL = 1e6  # |pixel coordinate| and |K entry| bound: keeps fp32 features finite
MAX_NORMALIZED = 1e3  # |K⁻¹·pixel| bound (tan of a 179.9° field of view)
# Coordinates sent without K or image size must already be normalized; real normalized data stays far below
# this (tan of an 84° half field of view), while pixels of any image above 10 x 10 exceed it.
MAX_RAW_NORMALIZED = 10.0
MAX_K_CONDITION = 1e12  # beyond: K⁻¹·pixel loses every significant digit (or overflows)
MAX_IMAGE_SIDE = 1e5

Row4 = Annotated[list[float], Field(min_length=4, max_length=4)]
Row3 = Annotated[list[float], Field(min_length=3, max_length=3)]
Matrix3 = Annotated[list[Row3], Field(min_length=3, max_length=3, description="3x3, row-major")]
Size2 = Annotated[list[float], Field(min_length=2, max_length=2, description="[width, height] in pixels")]

_K_EXAMPLE = [[800.0, 0.0, 320.0], [0.0, 800.0, 240.0], [0.0, 0.0, 1.0]]
_CORR_EXAMPLE = [
    [100.0, 120.0, 110.5, 118.0], [400.0, 80.0, 405.2, 85.1], [250.0, 300.0, 262.0, 298.3],
    [50.0, 400.0, 61.9, 401.2], [600.0, 50.0, 598.0, 60.0], [320.0, 240.0, 331.0, 240.5],
    [500.0, 420.0, 511.7, 415.0], [150.0, 220.0, 160.3, 219.0], [30.0, 30.0, 300.0, 400.0],
]


class RequestError(Exception):
    """A client error: HTTP ``status`` with a message that starts with the failing field."""

    def __init__(self, field: str, message: str, status: int = 422) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.status = status
        self.reason = "too_large" if status == 413 else "invalid"


class RansacOptions(BaseModel):
    model_config = ConfigDict(strict=True, extra="forbid")
    method: Literal[POSE_METHODS] | None = Field(
        None, description="robust estimator; default: the server's pose_method setting")
    threshold_px: float = Field(1.0, gt=0, le=1000, description="inlier threshold in pixels (÷ mean focal)")
    threshold_normalized: float | None = Field(
        None, gt=0, le=1, description="threshold in normalized units; default 1e-3 for normalized input")
    confidence: float = Field(0.99999, gt=0, lt=1)
    rule: Literal[POSE_RULES] | None = Field(
        None, description="after the filter: 'filter' (the estimator on its inliers) or 'pick' (also on the part "
        "that ratio + mutual pass, the pose that fits that part better; needs ratios, mutual and K); "
        "default: the model card's pose_rule")


class FilterRequest(BaseModel):
    model_config = ConfigDict(
        strict=True, extra="forbid",
        json_schema_extra={"examples": [
            {"correspondences": _CORR_EXAMPLE, "K1": _K_EXAMPLE, "K2": _K_EXAMPLE},
            {"correspondences": _CORR_EXAMPLE, "image_size1": [640, 480], "image_size2": [640, 480],
             "ratios": [0.5, 0.6, 0.7, 0.4, 0.8, 0.55, 0.65, 0.6, 0.95], "mutual": [True] * 8 + [False]},
        ]},
    )
    correspondences: Annotated[list[Row4], Field(
        min_length=MIN_CORRESPONDENCES,
        description="N x [x1, y1, x2, y2]: pixels with K1/K2 or image sizes, else normalized coordinates")]
    K1: Matrix3 | None = Field(None, description="intrinsics of image 1 (pixels -> normalized)")
    K2: Matrix3 | None = Field(None, description="intrinsics of image 2")
    image_size1: Size2 | None = Field(None, description="instead of K: pseudo-intrinsics f = max(w, h) - 1")
    image_size2: Size2 | None = None
    ratios: list[Annotated[float, Field(ge=0, le=1)]] | None = Field(
        None, description="per-correspondence Lowe ratio d1/d2 (optional side information)")
    mutual: list[bool] | None = Field(None, description="per-correspondence mutual-nearest-neighbour flag")


class PoseRequest(FilterRequest):
    model_config = ConfigDict(json_schema_extra={"examples": [
        {"correspondences": _CORR_EXAMPLE, "K1": _K_EXAMPLE, "K2": _K_EXAMPLE,
         "ransac": {"method": "magsac", "threshold_px": 1.0, "confidence": 0.99999}}]})
    ransac: RansacOptions | None = None


class _Answer(BaseModel):
    model_config = ConfigDict(extra="forbid")  # an answer holds exactly the fields its model names


class FilterResponse(_Answer):
    probabilities: list[float] = Field(description="sigmoid(logit) per correspondence, input order")
    inliers: list[bool] = Field(description="logit > the model's threshold")
    num_inliers: int
    essential_matrix: list[list[float]] = Field(description="3x3 weighted eight-point E (normalized coords)")
    model_version: str


class Pose(_Answer):
    R: list[list[float]] = Field(description="3x3 rotation, camera 1 -> camera 2")
    t: list[float] = Field(description="unit translation (3,)")
    inliers: list[bool] = Field(description="RANSAC inliers over all N correspondences")
    num_inliers: int
    method: str
    input: Literal["filtered", "agreeing", "all"] = Field(
        description="which correspondences the estimator saw: the filter's inliers, their part that ratio + "
        "mutual also pass (rule 'pick'), or all (fewer than 8 kept)")
    focal_px: float | None = Field(None, description="poselib_shared_focal only (image sizes without K): the "
                                   "focal length in pixels estimated with the pose")


class PoseResponse(FilterResponse):
    pose: Pose | None
    pose_error: str | None = None


class ErrorResponse(_Answer):
    detail: str = Field(description="'<field>: <what is wrong>'")
    field: str | None = None


class ModelResponse(_Answer):
    name: str
    version: str
    params: int
    scan_impl: str
    dtype: str
    cpu_class: str = Field(description="the CPU class whose kernels run (its ISA level: amx, avx512_bf16, avx512, "
                                       "avx2, none)")
    cpu_isa: str = Field(description="the highest ISA level this CPU has (above cpu_class when CORRMAMBA_ISA caps it)")
    gemms: str = Field(description="where this dtype's GEMMs run")
    trained: bool
    weights: str
    sha256: str | None = Field(description="SHA-256 of the weights file (the model card's); null when untrained")
    threshold: float
    batching: dict[str, float | int]
    limits: dict[str, float | int]
    pose_method: str
    pose_rule: Literal[POSE_RULES] = Field(
        description="what /pose runs after the filter by default (the model card's)")


# --------------------------------------------------------------------------- the answers' documents
# Plain dicts in the models' field order, rendered by json.dumps (service.routers.inference.render): the
# answer's bytes stay those of the rendering, and a large answer costs no model validation per request.


def filter_document(out: MatchOutput, model_version: str) -> dict[str, Any]:
    """A ``FilterResponse`` document of one set's model output."""
    inl = np.asarray(out.inliers, dtype=bool)
    return {
        "probabilities": np.asarray(out.probabilities, dtype=np.float32).tolist(),
        "inliers": inl.tolist(),
        "num_inliers": int(inl.sum()),
        "essential_matrix": np.asarray(out.essential, dtype=np.float64).tolist(),
        "model_version": model_version,
    }


def pose_document(result: PoseResult, focal: float | None) -> dict[str, Any]:
    """The ``pose`` and ``pose_error`` fields of a ``PoseResponse``; ``focal`` is the normalization's mean
    focal length in pixels (None for normalized input), which scales an estimated focal length to
    ``focal_px``."""
    if not result.ok:
        return {"pose": None, "pose_error": result.reason}
    pose = {"R": result.R.tolist(), "t": result.t.tolist(), "inliers": result.inliers.tolist(),
            "num_inliers": int(result.inliers.sum()), "method": result.method,
            "input": "agreeing" if result.agreeing else "filtered" if result.filtered else "all"}
    if result.focal is not None and focal is not None:
        pose["focal_px"] = float(result.focal * focal)
    return {"pose": pose, "pose_error": None}


# --------------------------------------------------------------------------- value validation


@dataclass
class MatchSet:
    """A validated request in normalized coordinates, plus what /pose needs."""

    x: np.ndarray  # (N, 4) float32
    ratios: np.ndarray | None
    mutual: np.ndarray | None
    focal: float | None  # mean focal in pixels (None for normalized input)
    focal_known: bool = True  # False: guessed from the image sizes, so /pose estimates it with the pose


def _intrinsics(name: str, K) -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    try:
        K = geometry.validate_intrinsics(K)
    except ValueError as exc:
        raise RequestError(name, str(exc)) from None
    if not np.allclose(K[2], [0.0, 0.0, 1.0]):
        raise RequestError(name, "last row must be [0, 0, 1]")
    if np.abs(K).max() > MAX_PIXEL:
        raise RequestError(name, f"entries above {MAX_PIXEL:g} pixels")
    if np.linalg.cond(K) > MAX_K_CONDITION:
        raise RequestError(name, f"ill-conditioned (condition number above {MAX_K_CONDITION:g})")
    return K


def _image_size(name: str, size) -> np.ndarray:
    s = np.asarray(size, dtype=np.float64)
    if s.shape != (2,) or not np.all(np.isfinite(s)) or np.any(s < 2) or np.any(s > MAX_IMAGE_SIDE):
        raise RequestError(name, f"must be [width, height] with 2 <= side <= {MAX_IMAGE_SIDE:g}")
    return s


def _first_bad(mask: np.ndarray) -> int:
    return int(np.flatnonzero(mask.reshape(len(mask), -1).any(axis=1))[0])


def to_match_set(
    x, *, K1=None, K2=None, image_size1=None, image_size2=None, ratios=None, mutual=None,
    max_correspondences: int,
) -> MatchSet:
    """Validates values and converts pixels to normalized coordinates. Raises ``RequestError``."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 4:
        raise RequestError("correspondences", f"must be N x 4, got shape {x.shape}")
    n = len(x)
    if n < MIN_CORRESPONDENCES:
        raise RequestError("correspondences", f"need at least {MIN_CORRESPONDENCES}, got {n}")
    if n > max_correspondences:
        raise RequestError("correspondences", f"{n} exceeds the limit of {max_correspondences}", 413)
    bad = ~np.isfinite(x)
    if bad.any():
        raise RequestError(f"correspondences[{_first_bad(bad)}]", "NaN or Inf")
    if (K1 is None) != (K2 is None):
        raise RequestError("K2" if K2 is None else "K1", "K1 and K2 go together")
    if (image_size1 is None) != (image_size2 is None):
        raise RequestError("image_size2" if image_size2 is None else "image_size1",
                           "image_size1 and image_size2 go together")
    if K1 is not None and image_size1 is not None:
        raise RequestError("image_size1", "give either K1/K2 or image sizes, not both")
    focal = None
    if K1 is not None or image_size1 is not None:
        if K1 is not None:
            k1, k2 = _intrinsics("K1", K1), _intrinsics("K2", K2)
        else:
            k1 = geometry.pseudo_intrinsics(*_image_size("image_size1", image_size1))
            k2 = geometry.pseudo_intrinsics(*_image_size("image_size2", image_size2))
        big = np.abs(x) > MAX_PIXEL
        if big.any():
            raise RequestError(f"correspondences[{_first_bad(big)}]", f"|pixel| above {MAX_PIXEL:g}")
        x = geometry.normalize_correspondences(x, k1, k2)
        focal = geometry.mean_focal(k1, k2)
    r = m = None
    if ratios is not None:
        r = np.asarray(ratios, dtype=np.float64).reshape(-1)
        if len(r) != n:
            raise RequestError("ratios", f"length {len(r)} != number of correspondences {n}")
        bad = ~(np.isfinite(r) & (r >= 0) & (r <= 1))
        if bad.any():
            raise RequestError(f"ratios[{_first_bad(bad)}]", "must be a finite number in [0, 1]")
        r = r.astype(np.float32)
    if mutual is not None:
        m = np.asarray(mutual).reshape(-1)
        if len(m) != n:
            raise RequestError("mutual", f"length {len(m)} != number of correspondences {n}")
        m = m.astype(bool)
    # After normalization, on what the model will see: `~(|x| <= bound)` also catches the NaN/Inf an
    # extreme K⁻¹ can produce (NaN compares false with everything).
    if focal is None:
        big = ~(np.abs(x) <= MAX_RAW_NORMALIZED)
        if big.any():
            raise RequestError(f"correspondences[{_first_bad(big)}]",
                               f"|coordinate| above {MAX_RAW_NORMALIZED:g} is not normalized: send pixels "
                               "with K1/K2 or image_size1/image_size2")
    else:
        with np.errstate(over="ignore", invalid="ignore"):
            x32 = x.astype(np.float32)
        big = ~(np.abs(x32) <= MAX_NORMALIZED)
        if big.any():
            raise RequestError(f"correspondences[{_first_bad(big)}]",
                               f"normalized coordinate not finite or above {MAX_NORMALIZED:g} (check K1/K2)")
    return MatchSet(x=x.astype(np.float32), ratios=r, mutual=m, focal=focal, focal_known=image_size1 is None)


def pydantic_error(exc) -> RequestError:
    """First pydantic error as 'field.path: message' (the body root is not named)."""
    err = exc.errors(include_url=False)[0]
    loc = err.get("loc", ())
    field = ""
    for part in loc:
        field += f"[{part}]" if isinstance(part, int) else (f".{part}" if field else str(part))
    return RequestError(field or "body", err.get("msg", "invalid"))
