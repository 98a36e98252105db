"""Real X-ray mode (``xspine-model run-xray``): a trained policy closed-loop on static, calibrated bi-plane X-rays.

As in the study's sim-to-real test, the anatomy does not move: the images
are taken once, and at every step the analytic cannula is rendered into
them through their projection matrices, the policy sees the result and
moves the cannula.

**Images** (``read_pixels``): DICOM (pydicom; Rescale Slope/Intercept
applied, MONOCHROME1 inverted) or 16-bit PNG/TIFF (OpenCV), one 2-D gray
image each. ``to_line_integrals`` turns them into ``p = -ln(I/I0)``, what
the simulator renders: ``log="intensity"`` (default) for pixels linear in
the detected intensity, ``p = ln(I0 / I)`` with ``I0`` given or, by
default, the image's 99.9th percentile (the open beam); ``log="none"`` for
pixels that already hold ``p`` times ``scale`` (xspine's own 16-bit DRRs:
4096).

**Matrices** (``read_matrix``), one JSON per image::

    {"view": "ap", "width": 1024, "height": 1024,
     "P": [[p11, p12, p13, p14], [p21, ...], [p31, ...]]}

``P`` maps homogeneous world points (x, y, z, 1) in mm to (u w, v w, w):
``u`` the column and ``v`` the row in pixels, the first pixel's centre at
(0, 0), ``w > 0`` in front of the source. The world frame is the one the
level's position (``--centre``) or the registered CT (``--store`` with
``--subject``: world RAS+ mm of its import) is given in. ``view`` is ``ap``
or ``lat``: which of the policy's views the image stands for. A matrix that
is singular or mirrored (its left 3 x 3 has a negative determinant: flip
the image and the matrix's u row first), an image whose size is not the
matrix's, or a level that does not project inside the image in front of
the source, is refused before any rollout.

**The policy's views.** The policy was trained on the simulator's views:
``image_px`` square full views with the simulator's focal length, looking
at the vertebra, and crops framed round it. Each is resampled from the real
image by the homography of a camera turned about the same source
(``K_real R_real R_view^T K_view^-1``), after a Gaussian pre-blur where the
real image is finer (anti-aliasing). The crops are framed round the
vertebra's mesh when a CT is registered, else round a 40 mm cube at
``--centre``.

**The cannula** is the simulator's (steel, the store's diameter, length
and spectrum). Under it the anatomy's line integral is replaced by the
soft-tissue thickness that attenuates as much (a water-equivalent path),
so the steel's contribution carries the beam hardening the simulator's
has; elsewhere the image is the real one.

**Grading.** With ``--store S --subject ID`` (a CT of the subject, imported
and planned in S, registered to the images: the matrices are in its world
frame), the start is drawn as ``eval`` draws it for (seed, trajectory,
repeat) and the final pose is graded as ``eval`` grades (Gertzbein-Robbins
A-E, entry and angle errors). Without a plan, ``--centre`` and
``--start-pose`` are needed and nothing is graded.
"""

from __future__ import annotations

from .images import XrayImage, camera_from_projection, load_images, read_matrix, read_pixels, to_line_integrals
from .run import run_xray
from .views import ImageScene, policy_views, warp_into

__all__ = [
    "ImageScene", "XrayImage", "camera_from_projection", "load_images", "policy_views", "read_matrix",
    "read_pixels", "run_xray", "to_line_integrals", "warp_into",
]  # fmt: skip
