"""The paper's 3-step multi-modal data engine (Sec. 5.1, Fig. 4; supp. B.1), one file per step:

- ``masklets.py``  Step 1, VFM-based video masklets (keyframes, detection, propagation).
- ``recon4d.py``   Step 2, 4D reconstruction, camera poses by PnP, pixel <-> voxel ray casting.
- ``fusion.py``    Step 3, cross-modal masklet fusion (vote rate, DBSCAN, merging, voxels to points,
                   cross-modal IoU score).
- ``pipeline.py``  the steps end to end, the pseudo-labelled output and the report against the truth.

CLI: ``python -m sam4d_lite.engine --data DIR --out DIR2``.
"""

from .fusion import (
                      FusedMasklet,
                      FusionConfig,
                      FusionResult,
                      dbscan,
                      fuse_masklets,
                      project_masklets,
                      vote_rate,
)
from .masklets import VFM, Detection, ModelVFM, NoisyOracle, OracleErrors, VideoMasklets, video_masklets
from .pipeline import (
                      EngineConfig,
                      EngineResult,
                      evaluate_engine,
                      masklets_json,
                      pseudo_sequence,
                      run_engine,
                      write_output,
)
from .recon4d import (
                      MappingTable,
                      Reconstruction4D,
                      cast_rays,
                      lidar_pixel_correspondences,
                      pose_error,
                      reconstruct_4d,
                      solve_pnp,
)

__all__ = [
                      "VFM",
                      "Detection",
                      "EngineConfig",
                      "EngineResult",
                      "FusedMasklet",
                      "FusionConfig",
                      "FusionResult",
                      "MappingTable",
                      "ModelVFM",
                      "NoisyOracle",
                      "OracleErrors",
                      "Reconstruction4D",
                      "VideoMasklets",
                      "cast_rays",
                      "dbscan",
                      "evaluate_engine",
                      "fuse_masklets",
                      "lidar_pixel_correspondences",
                      "masklets_json",
                      "pose_error",
                      "project_masklets",
                      "pseudo_sequence",
                      "reconstruct_4d",
                      "run_engine",
                      "solve_pnp",
                      "video_masklets",
                      "vote_rate",
                      "write_output",
]
