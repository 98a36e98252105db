"""The landmark policy (``kind = "landmarks"``): read the bi-plane images as a surgeon does.

At every step it

1. **detects** four landmarks in every view (``Detector``): the cannula tip,
   a point on the shaft ``shaft_mm`` behind it, and the planned entry and
   target of the requested side, each a heatmap read out by soft-argmax
   (sub-pixel), with a visibility probability;
2. **triangulates** each landmark from the views that see it
   (``xspine_data.geometry.triangulate``: DLT, then least squares on the
   reprojection error), through the views' 3x4 projection matrices; the
   residual in mm is its confidence;
3. **controls** the cannula with the expert's phase logic (``Controller``):
   move the tip to the entry (orientation fixed), pivot about the tip onto
   the entry -> target axis, advance along the shaft to the estimated target
   depth, then stop. Steps are bounded by the largest the train episodes
   take in each phase and shrink with the residuals (a doubtful estimate
   makes a small step, never a jump).

Inputs are what a calibrated bi-plane C-arm gives (``policies.Observation``):
images, projection matrices, side. Never the plan, never the true pose.

Two choices a reader should know:

- The anatomy does not move during a procedure (the C-arm is fixed, as in
  the study), so the entry and target estimates of all steps so far are
  averaged, weighted by 1 / (residual^2 + 0.5^2 mm^2). The tip and shaft
  move; their estimate blends the new triangulation with the prediction
  from the policy's own last command (a complementary filter, weight
  ``filter`` on the prediction), as a robot knows what it commanded.
- The actions are in the cannula's frame, whose roll about the shaft a
  cylinder does not show. The policy assumes the robot's convention at the
  start, the frame's x axis towards the patient's right (the LAT beam's
  direction, which the LAT projection matrix gives, within the C-arm's few
  degrees of offset), then carries that frame along with its own rotation
  commands. A roll error only turns the translation a little about the
  shaft; the closed loop corrects it.

Labels come from the store without any new simulation:
``xspine_data.dataset.Episode.landmarks`` projects the stored poses and plan
through the stored projection matrices.
"""

from .config import ENTRY, SHAFT, TARGET, TIP, Config, K, Stats, train_stats
from .controller import Controller, Sighting
from .dataset import LandmarkDataset, dataset
from .detector import Detector, gaussian_targets, log_prior, soft_argmax, spread
from .policy import LandmarkPolicy

Policy = LandmarkPolicy  # the kind interface's name (``policies.KINDS``)

__all__ = [
    "ENTRY", "SHAFT", "TARGET", "TIP", "K", "Config", "Controller", "Detector", "LandmarkDataset", "LandmarkPolicy",
    "Policy", "Sighting", "Stats", "dataset", "gaussian_targets", "log_prior", "soft_argmax", "spread",
    "train_stats",
]  # fmt: skip
