"""Material classes per voxel, as DeepDRR's segmentation-plus-threshold model.

Codes (uint8): 0 air, 1 soft tissue, 2 bone. Bone is any voxel of a
segmented vertebra (so low-density cancellous bone and pedicle cortex stay
bone after resampling) or above ``bone_above_hu`` (ribs, sternum, pelvis);
air is below ``air_below_hu`` outside the vertebrae; the rest soft tissue.
Default thresholds follow DeepDRR (-800 and 350 HU).
"""

from __future__ import annotations

import numpy as np

MATERIALS: tuple[str, ...] = ("air", "soft_tissue", "bone")
AIR, SOFT_TISSUE, BONE = 0, 1, 2


def assign_materials(hu: np.ndarray, vertebra: np.ndarray, air_below_hu: float, bone_above_hu: float) -> np.ndarray:
    """hu : (X, Y, Z) HU; vertebra : (X, Y, Z) bool -> (X, Y, Z) uint8 material codes."""
    out = np.full(hu.shape, SOFT_TISSUE, np.uint8)
    out[hu < air_below_hu] = AIR
    out[(hu >= bone_above_hu) | vertebra] = BONE
    return out
