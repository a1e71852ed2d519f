"""A COLMAP database: building one (images → SIFT → matching, no verification) and reading each pair's raw
matches with the network's inputs.

Side information: COLMAP stores every image's SIFT descriptors, so for each raw match (i, j) the Lowe ratio
d(i, j) / d(i, second neighbour) and the mutual-nearest-neighbour flag are recomputed with
``model.matching.nn_match`` and passed as the network's side channels. A raw match whose j is not i's nearest
neighbour (possible with COLMAP's own matcher settings) gets ratio 1 and mutual False: its ratio
d(i, j) / d(i, nn) is ≥ 1 and the channel is clipped to (0, 1].

Pixel conventions: COLMAP puts the centre of the top-left pixel at (0.5, 0.5), OpenCV and the pairs files
at (0, 0); ``colmap_camera_params`` shifts a pairs-file K's principal point by 0.5 px.
"""

from __future__ import annotations

import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from model import geometry
from model.colmap.dependency import require_pycolmap
from model.matching import nn_match

if TYPE_CHECKING:
    import pycolmap

# --------------------------------------------------------------------------- reading the database


@dataclass
class PairData:
    """One image pair's raw matches, in the orientation the database stores them (image_id1 < image_id2)."""

    pair_id: int
    image_id1: int
    image_id2: int
    name1: str
    name2: str
    matches: np.ndarray  # (M, 2) uint32 keypoint indices into image 1 and image 2
    x: np.ndarray  # (M, 4) normalized camera coordinates
    ratios: np.ndarray  # (M,) Lowe ratio in (0, 1]
    mutual: np.ndarray  # (M,) bool
    K1: np.ndarray  # (3, 3) the cameras' calibration matrices (COLMAP pixel convention)
    K2: np.ndarray
    calibrated: bool  # both cameras carry a prior focal length (COLMAP's criterion for E over F)

    def __len__(self) -> int:
        return len(self.matches)


def side_information(desc1: np.ndarray, desc2: np.ndarray, matches: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lowe ratio and mutual-NN flag of each raw match (M, 2) from the two images' descriptors."""
    m = np.asarray(matches, dtype=np.int64).reshape(-1, 2)
    ratios = np.ones(len(m), np.float32)
    mutual = np.zeros(len(m), bool)
    if len(m) == 0 or len(desc1) < 2 or len(desc2) < 2:  # no second neighbour: nothing distinctive to say
        return ratios, mutual
    d1, d2 = desc1.astype(np.float32), desc2.astype(np.float32)
    # Only the matched rows and columns: a row's neighbours and ratio depend on that row alone, so two
    # (M x K) searches give the same values as the full (K1 x K2) one, ~K/M times cheaper.
    _, nn2, ratio, _ = nn_match(d1[m[:, 0]], d2)  # each i's nearest neighbour in image 2
    _, nn1, _, _ = nn_match(d2[m[:, 1]], d1)  # each j's nearest neighbour in image 1
    is_nn = nn2 == m[:, 1]
    ratios[is_nn] = ratio[is_nn]
    mutual[:] = is_nn & (nn1 == m[:, 0])
    return ratios, mutual


class DatabaseReader:
    """Per-image keypoints (normalized by the image's camera) and descriptors, cached, from an open Database."""

    def __init__(self, db: pycolmap.Database) -> None:
        self.db = db
        self.images = {im.image_id: im for im in db.read_all_images()}
        self.cameras = {cam.camera_id: cam for cam in db.read_all_cameras()}
        self._cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def features(self, image_id: int) -> tuple[np.ndarray, np.ndarray]:
        """(K, 2) normalized keypoints and (K, 128) descriptors; empty arrays for an image without them."""
        if image_id not in self._cache:
            cam = self.cameras[self.images[image_id].camera_id]
            kp = self.db.read_keypoints(image_id) if self.db.exists_keypoints(image_id) else np.zeros((0, 2))
            kp = np.asarray(kp, dtype=np.float64).reshape(-1, kp.shape[1] if kp.ndim == 2 and kp.size else 2)
            xy = cam.cam_from_img(np.ascontiguousarray(kp[:, :2])) if len(kp) else np.zeros((0, 2))
            desc = np.zeros((0, 128), np.uint8)
            if self.db.exists_descriptors(image_id):
                desc = np.asarray(self.db.read_descriptors(image_id).data)
            self._cache[image_id] = (np.asarray(xy, dtype=np.float64), desc)
        return self._cache[image_id]

    def camera(self, image_id: int) -> pycolmap.Camera:
        return self.cameras[self.images[image_id].camera_id]

    def pair(self, pair_id: int, matches: np.ndarray, min_matches: int = 0) -> PairData | None:
        """The pair's data, or None when a match index is out of range (a corrupt or foreign database).
        Side information is computed only for pairs with at least ``min_matches`` matches (the others are
        not filtered)."""
        import pycolmap

        id1, id2 = pycolmap.pair_id_to_image_pair(pair_id)
        (xy1, d1), (xy2, d2) = self.features(id1), self.features(id2)
        m = np.asarray(matches, dtype=np.uint32).reshape(-1, 2)
        if len(m) and (m[:, 0].max() >= len(xy1) or m[:, 1].max() >= len(xy2)):
            return None
        x = np.concatenate([xy1[m[:, 0]], xy2[m[:, 1]]], axis=1) if len(m) else np.zeros((0, 4))
        if len(m) >= min_matches:
            ratios, mutual = side_information(d1, d2, m)
        else:
            ratios, mutual = np.ones(len(m), np.float32), np.zeros(len(m), bool)
        c1, c2 = self.camera(id1), self.camera(id2)
        return PairData(pair_id, id1, id2, self.images[id1].name, self.images[id2].name, m, x, ratios, mutual,
                        np.asarray(c1.calibration_matrix()), np.asarray(c2.calibration_matrix()),
                        bool(c1.has_prior_focal_length and c2.has_prior_focal_length))


# --------------------------------------------------------------------------- building a database


def colmap_camera_params(K: np.ndarray) -> str:
    """PINHOLE parameters "fx,fy,cx,cy" for COLMAP from an OpenCV-convention K (principal point + 0.5 px)."""
    K = geometry.validate_intrinsics(K)
    return ",".join(repr(float(v)) for v in (K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5))


IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


def list_images(folder: str | Path) -> list[str]:
    """Image file names directly in ``folder``, sorted (other files, e.g. a pairs list, are left out)."""
    return sorted(p.name for p in Path(folder).iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)


def build_database(
    images: str | Path,
    database: str | Path,
    *,
    camera_params: str | None = None,
    max_features: int = 2000,
    matcher: str = "exhaustive",
    overlap: int = 10,
    max_ratio: float = 0.8,
    cross_check: bool = True,
    threads: int = 2,
    image_names: list[str] | None = None,
) -> dict:
    """Images → one shared camera (PINHOLE with ``camera_params`` when given, else COLMAP's guess) → SIFT
    (CPU) → matching without COLMAP's geometric verification. Returns counts and timings."""
    pycolmap = require_pycolmap()
    if matcher not in ("exhaustive", "sequential"):
        raise ValueError(f"matcher must be exhaustive or sequential, got {matcher!r}")
    images, database = Path(images), Path(database)
    if not images.is_dir():
        raise FileNotFoundError(f"image folder not found: {images}")
    if database.exists():
        raise FileExistsError(f"database exists already: {database}")
    database.parent.mkdir(parents=True, exist_ok=True)
    pycolmap.Database.open(str(database)).close()
    reader = pycolmap.ImageReaderOptions()
    if camera_params:
        reader.camera_model = "PINHOLE"
        reader.camera_params = camera_params
    names = list(image_names) if image_names else list_images(images)
    if not names:
        raise FileNotFoundError(f"no images (.jpg, .jpeg, .png) in {images}")
    t0 = time.perf_counter()
    pycolmap.import_images(str(database), str(images), camera_mode=pycolmap.CameraMode.SINGLE,
                           image_names=names, options=reader)
    ext = pycolmap.FeatureExtractionOptions()
    ext.num_threads = threads
    ext.sift.max_num_features = max_features
    pycolmap.extract_features(str(database), str(images), image_names=names, extraction_options=ext,
                              device=pycolmap.Device.cpu)
    t1 = time.perf_counter()
    mopts = pycolmap.FeatureMatchingOptions()
    mopts.num_threads = threads
    mopts.skip_geometric_verification = True
    mopts.sift.max_ratio = max_ratio
    mopts.sift.cross_check = cross_check
    if matcher == "exhaustive":
        pycolmap.match_exhaustive(str(database), matching_options=mopts, device=pycolmap.Device.cpu)
    else:
        seq = pycolmap.SequentialPairingOptions()
        seq.overlap = overlap
        pycolmap.match_sequential(str(database), matching_options=mopts, pairing_options=seq,
                                  device=pycolmap.Device.cpu)
    t2 = time.perf_counter()
    with pycolmap.Database.open(str(database)) as db:
        n_img, n_pairs, n_kp = db.num_images(), db.num_matched_image_pairs(), db.num_keypoints()
    return {"images": n_img, "matched_pairs": n_pairs, "keypoints": n_kp, "extract_s": t1 - t0,
            "match_s": t2 - t1}


def copy_database(src: str | Path, dst: str | Path) -> None:
    """A copy of a database (the same matches for two verifiers)."""
    shutil.copyfile(src, dst)
