"""CorrMamba as COLMAP's geometric verification, and the end-to-end mapping benchmark.

One module an operation:

- ``database``: build a database (images → SIFT → matching, no verification) and read each pair's raw
  matches with the network's inputs (normalized coordinates, Lowe ratio, mutual flag);
- ``verify``: the network as the verification step (``verify_database``) and COLMAP's own (``colmap_verify``);
- ``mapping``: incremental mapping and the model's statistics;
- ``groundtruth``: ground-truth poses and the Sim(3)-aligned score of a reconstruction;
- ``plots``: the trajectory figure.

The library runs the network in-process; ``model.commands.colmap`` adds the filter over a running service.
"""

from model.colmap.database import (
    IMAGE_SUFFIXES,
    DatabaseReader,
    PairData,
    build_database,
    colmap_camera_params,
    copy_database,
    list_images,
    side_information,
)
from model.colmap.dependency import require_pycolmap
from model.colmap.groundtruth import (
    align_and_score,
    centers,
    chain_pairs,
    is_pairs_file,
    read_ground_truth,
)
from model.colmap.mapping import camera_poses, map_database, reconstruction_stats
from model.colmap.plots import plot_trajectories
from model.colmap.verify import (
    BATCH_BUDGET,
    MAX_ERROR_PX,
    MIN_INLIERS,
    FilterFn,
    SummaryBuilder,
    VerifySummary,
    colmap_verify,
    filter_in_process,
    is_verified,
    is_verified_inliers,
    read_pair_list,
    two_view_geometry,
    verify_database,
)

__all__ = [
    "BATCH_BUDGET", "IMAGE_SUFFIXES", "MAX_ERROR_PX", "MIN_INLIERS", "DatabaseReader", "FilterFn", "PairData",
    "SummaryBuilder", "VerifySummary", "align_and_score", "build_database", "camera_poses", "centers",
    "chain_pairs", "colmap_camera_params", "colmap_verify", "copy_database", "filter_in_process",
    "is_pairs_file", "is_verified", "is_verified_inliers", "list_images", "map_database", "plot_trajectories",
    "read_ground_truth", "read_pair_list", "reconstruction_stats", "require_pycolmap", "side_information",
    "two_view_geometry", "verify_database",
]
