"""``xspine-model run-xray``: a trained policy closed-loop on static, calibrated bi-plane X-rays.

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

import hashlib
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from xspine_data.config import SimParams
from xspine_data.errors import ConfigError, InputError
from xspine_data.sim.cannula import CannulaSpec, chord_lengths
from xspine_data.sim.carm import crop_camera
from xspine_data.sim.physics import detector_weights, log_signal, mass_attenuation, nist_density
from xspine_data.sim.projector import Camera, intrinsics, look_at
from xspine_data.sim.scene import cannula_window

IMAGE_SUFFIXES = (".dcm", ".dicom", ".png", ".tif", ".tiff")
VIEW_KINDS = ("ap", "lat")
#: half the side of the cube the crops frame when no mesh is registered (a vertebra's size)
CUBE_HALF_MM = 20.0
#: largest side of the overlay frames written to the GIF
OVERLAY_PX = 384


@dataclass
class XrayImage:
    """One calibrated image: ``p`` (H, W) float32 line integrals, its camera and which view it is."""

    view: str
    p: np.ndarray
    camera: Camera
    path: str


# ---------------------------------------------------------------- reading


def read_pixels(path: str | Path) -> np.ndarray:
    """(H, W) float64 pixel values of a DICOM, PNG or TIFF gray image."""
    path = Path(path)
    if not path.exists():
        raise InputError("image does not exist", file=str(path))
    suffix = path.suffix.lower()
    if suffix in (".dcm", ".dicom") or (suffix not in IMAGE_SUFFIXES and _is_dicom(path)):
        import pydicom

        try:
            ds = pydicom.dcmread(str(path))
            a = ds.pixel_array.astype(np.float64)
        except Exception as e:  # pydicom raises many types for a bad file
            raise InputError(f"cannot read DICOM ({type(e).__name__}: {e})", file=str(path)) from None
        a = a * float(getattr(ds, "RescaleSlope", 1.0)) + float(getattr(ds, "RescaleIntercept", 0.0))
        if str(getattr(ds, "PhotometricInterpretation", "MONOCHROME2")) == "MONOCHROME1":
            a = a.max() + a.min() - a  # stored inverted: bright is low
    elif suffix in (".png", ".tif", ".tiff"):
        import cv2

        a = cv2.imread(str(path), cv2.IMREAD_UNCHANGED | cv2.IMREAD_ANYDEPTH)
        if a is None:
            raise InputError("cannot read the image (truncated or not an image?)", file=str(path))
        a = a.astype(np.float64)
    else:
        raise InputError(f"expected a DICOM, PNG or TIFF image ({', '.join(IMAGE_SUFFIXES)})", file=str(path))
    if a.ndim != 2:
        raise InputError(f"expected one 2-D gray image. Got shape {a.shape} instead", file=str(path))
    if not np.isfinite(a).all():
        raise InputError("expected finite pixel values", file=str(path))
    return a


def _is_dicom(path: Path) -> bool:
    with open(path, "rb") as f:
        head = f.read(132)
    return head[128:132] == b"DICM"


def to_line_integrals(
    pixels: np.ndarray, log: str = "intensity", i0: float | None = None, scale: float = 4096.0, path: str = ""
) -> np.ndarray:
    """Pixels -> (H, W) float32 ``p = -ln(I/I0)`` (see the module docstring)."""
    if log == "none":
        return (pixels / scale).astype(np.float32)
    if log != "intensity":
        raise ConfigError(f"Expected log intensity or none. Got {log!r} instead.", option="log")
    top = float(i0) if i0 is not None else float(np.percentile(pixels, 99.9))
    if top <= 0:
        raise InputError(f"expected positive intensities (I0 = {top:g})", file=path)
    return np.log(top / np.clip(pixels, top * 1e-7, None)).clip(0.0, None).astype(np.float32)


def read_matrix(path: str | Path) -> dict:
    """A projection-matrix JSON: ``P`` (3, 4) float64, ``view``, ``width``, ``height``."""
    path = Path(path)
    try:
        d = json.loads(path.read_text())
        P = np.asarray(d["P"], dtype=np.float64)
        view, width, height = str(d["view"]).lower(), int(d["width"]), int(d["height"])
    except FileNotFoundError:
        raise InputError("matrix file does not exist", file=str(path)) from None
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise InputError(
            f'expected JSON {{"view", "width", "height", "P": 3 x 4}} ({type(e).__name__}: {e})', file=str(path)
        ) from None
    if P.shape != (3, 4) or not np.isfinite(P).all():
        raise InputError(f"expected a finite 3 x 4 P. Got shape {P.shape} instead", file=str(path))
    if view not in VIEW_KINDS:
        raise InputError(f"expected view in {VIEW_KINDS}. Got {view!r} instead", file=str(path))
    return {"P": P, "view": view, "width": width, "height": height}


def camera_from_projection(P: np.ndarray, width: int, height: int, path: str = "") -> Camera:
    """K [R | t] of a 3 x 4 projection matrix (RQ decomposition), K[2, 2] = 1; P is taken with the sign that
    gives w > 0 in front of the source (any positive scale)."""
    from scipy.linalg import rq

    M = P[:, :3]
    s = np.linalg.svd(M, compute_uv=False)
    if s[-1] <= 1e-12 * s[0]:
        raise InputError("singular projection matrix (its left 3 x 3 has rank < 3)", file=path)
    if np.linalg.det(M) < 0:  # with w > 0 in front, K R has a positive determinant unless the image is mirrored
        raise InputError(
            "projection matrix with a negative determinant: a mirrored image (flip it and the matrix's u row), "
            "or P of the wrong sign (w must be > 0 in front of the source)",
            file=path,
        )
    K, R = rq(M)
    D = np.diag(np.sign(np.diag(K)))
    K, R = K @ D, D @ R  # K with a positive diagonal; det R = +1 follows from det M > 0
    t = np.linalg.solve(K, P[:, 3])
    K = K / K[2, 2]
    w2c = np.eye(4)
    w2c[:3, :3], w2c[:3, 3] = R, t
    return Camera(K, w2c, height, width)


def load_images(images: list[str], matrices: list[str], log: str, i0: float | None, scale: float) -> list[XrayImage]:
    """Read and check the image/matrix pairs (sizes must agree)."""
    if len(images) != len(matrices):
        raise ConfigError(f"Expected one --matrix per --image. Got {len(images)} and {len(matrices)}.", option="matrix")
    out = []
    for img, mat in zip(images, matrices):
        m = read_matrix(mat)
        px = read_pixels(img)
        if px.shape != (m["height"], m["width"]):
            raise InputError(
                f"image is {px.shape[1]} x {px.shape[0]} px, its matrix {mat} says {m['width']} x {m['height']}",
                file=str(img),
            )
        cam = camera_from_projection(m["P"], m["width"], m["height"], str(mat))
        out.append(XrayImage(m["view"], to_line_integrals(px, log, i0, scale, str(img)), cam, str(img)))
    return out


def check_level_in_view(images: list[XrayImage], centre: np.ndarray, level: str) -> None:
    """Refuse an image in which the level's centre is behind the source or outside the image."""
    for im in images:
        cam = im.camera
        depth = (cam.world_to_camera[:3, :3] @ centre + cam.world_to_camera[:3, 3])[2]
        u, v = cam.project(centre[None])[0] if depth > 0 else (np.nan, np.nan)
        if not (depth > 0 and -0.5 <= u < cam.width - 0.5 and -0.5 <= v < cam.height - 0.5):
            raise InputError(
                f"{level} (centre {np.round(centre, 1).tolist()} mm) is not in this image: "
                + (f"it projects to pixel ({u:.0f}, {v:.0f})" if depth > 0 else "it is behind the source"),
                file=im.path,
            )


# ---------------------------------------------------------------- the scene


def warp_into(p: np.ndarray, real: Camera, view: Camera) -> np.ndarray:
    """Resample ``p`` (seen by ``real``) into ``view``, a camera at the same source turned and zoomed."""
    import cv2
    from scipy import ndimage

    if np.linalg.norm(real.source - view.source) > 1e-6 * max(1.0, np.linalg.norm(real.source)):
        raise ValueError("warp_into needs cameras at one source")
    H = real.K @ real.world_to_camera[:3, :3] @ view.world_to_camera[:3, :3].T @ np.linalg.inv(view.K)
    H = H / H[2, 2]
    s = abs(real.K[0, 0] / view.K[0, 0])  # real pixels per view pixel (at the principal point)
    src = ndimage.gaussian_filter(p, 0.5 * np.sqrt(s * s - 1.0)) if s > 1.0 else p
    return cv2.warpPerspective(
        np.ascontiguousarray(src, np.float32),
        H,
        (view.width, view.height),
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0.0,
    )


def policy_views(
    images: list[XrayImage], views: tuple[str, ...], sim: SimParams, centre: np.ndarray, points: np.ndarray
) -> dict[str, tuple[Camera, np.ndarray]]:
    """name -> (camera, base line-integral image) of each of the policy's ``views``, from the first
    image of each view kind."""
    by_kind = {}
    for im in images:
        by_kind.setdefault(im.view, im)
    out = {}
    for name in views:
        kind = name.split("-")[0]
        if kind not in by_kind:
            raise InputError(
                f"the policy needs an {kind.upper()} image (for its view {name}); the matrices name only "
                f"{sorted(by_kind)}",
                option="image",
            )
        im = by_kind[kind]
        up = -im.camera.world_to_camera[1, :3]  # the real image's up (rows run along -up)
        K = intrinsics(sim.sdd_mm, sim.detector_mm / sim.image_px, sim.image_px, sim.image_px)
        full = Camera(K, look_at(im.camera.source, centre, up), sim.image_px, sim.image_px)
        cam = crop_camera(full, points, sim.crop_px, sim.crop_margin_mm, sim.sid_mm) if name.endswith("-crop") else full
        out[name] = (cam, warp_into(im.p, im.camera, cam))
    return out


class ImageScene:
    """Static images with the analytic cannula rendered in: the ``render`` contract of ``sim.scene.Scene``."""

    def __init__(self, views: dict[str, tuple[Camera, np.ndarray]], spectrum, cannula: CannulaSpec):
        self.cameras = {n: c for n, (c, _) in views.items()}
        self._base = {n: np.asarray(b, np.float32) for n, (_, b) in views.items()}
        self.cannula = cannula
        self._w = detector_weights(spectrum).astype(np.float32)
        self._mu = np.ascontiguousarray(mass_attenuation("soft_tissue", spectrum.energies_kev)[:, None], np.float32)
        self._mu_steel = (mass_attenuation("steel", spectrum.energies_kev) * nist_density("steel")).astype(np.float32)
        # water-equivalent path: p of soft tissue alone against its thickness (monotonic, so invertible)
        self._L = np.linspace(0.0, 400.0, 4001, dtype=np.float32)  # g/cm^2
        self._p = log_signal(self._L[None], self._mu, self._w, self._mu_steel, np.zeros_like(self._L))
        self._dirs = {n: c.ray_directions() for n, c in self.cameras.items()}

    def anatomy(self, name: str) -> np.ndarray:
        return self._base[name].copy()

    def render(self, pose: np.ndarray | None, rng: np.random.Generator | None = None) -> dict[str, np.ndarray]:
        out = {}
        for name, cam in self.cameras.items():
            img = self._base[name].copy()
            win = cannula_window(cam, pose, self.cannula) if pose is not None else None
            if win is not None:
                chord = chord_lengths(pose, cam.source, self._dirs[name][win], self.cannula)  # mm
                hit = chord > 0
                if hit.any():
                    sub = img[win]
                    L = np.interp(sub[hit], self._p, self._L).astype(np.float32)
                    sub[hit] = log_signal(
                        L[None], self._mu, self._w, self._mu_steel, (chord[hit] / 10.0).astype(np.float32)
                    )
                    img[win] = sub
            out[name] = img
        return out


def overlay_scene(images: list[XrayImage], spectrum, cannula: CannulaSpec) -> ImageScene:
    """Every given image at no more than ``OVERLAY_PX`` a side, for the overlay GIF."""
    import cv2

    views = {}
    for i, im in enumerate(images):
        f = min(1.0, OVERLAY_PX / max(im.camera.width, im.camera.height))
        w, h = max(2, round(im.camera.width * f)), max(2, round(im.camera.height * f))
        sx, sy = w / im.camera.width, h / im.camera.height
        S = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1.0]])  # pixel centres kept
        cam = Camera(S @ im.camera.K, im.camera.world_to_camera, h, w)
        base = cv2.resize(im.p, (w, h), interpolation=cv2.INTER_AREA) if f < 1 else im.p
        views[f"{i}:{im.view}"] = (cam, base)
    return ImageScene(views, spectrum, cannula)


# ---------------------------------------------------------------- the run


def run_xray(
    run: str,
    images: list[str],
    matrices: list[str],
    level: str,
    side: str,
    out: str,
    *,
    store: str | None = None,
    subject: str | None = None,
    centre: tuple[float, float, float] | None = None,
    start_pose: str | None = None,
    log: str = "intensity",
    i0: float | None = None,
    scale: float = 4096.0,
    seed: int = 0,
    repeat: int = 0,
    init: str | None = None,
    max_steps: int | None = None,
    policy_spec: str | None = None,
    gif: bool = True,
) -> dict:
    """Check every input, roll the policy out on the images, write ``out`` (see the module docstring);
    returns the result row (graded when a plan exists)."""
    from xspine_data.episode_scene import Target, draw_start
    from xspine_data.scenes import vertebra_frame
    from xspine_data.store import Store

    from .evaluate import _seed, isthmus_of, make_policy, store_settings, vertebra_grading
    from .grading import grade
    from .rollout import rollout

    if side not in ("left", "right"):
        raise ConfigError(f"Expected side left or right. Got {side!r} instead.", option="side")
    policy = make_policy(policy_spec, run)
    if store is None:
        raise ConfigError(
            "run-xray needs --store: the store the policy was trained on (its [sim] settings).", option="store"
        )
    st = Store(store)
    sim, ep = store_settings(st)
    row, tgt, vf = None, None, None
    if subject is not None:
        t = st.read_table("trajectories")
        rows = [
            r for r in (t.to_pylist() if t is not None else []) if r["subject"] == subject and str(r["level"]) == level
        ]
        if not rows:
            raise InputError(
                f"no planned {level} of subject {subject} in the store", file=st.table_path("trajectories")
            )
        by_side = {r["side"]: r for r in rows}
        row = by_side.get(side)
        if row is None or not row["accepted"]:
            raise InputError(
                f"{subject}/{level}/{side} has no accepted plan to grade against", file=st.table_path("trajectories")
            )
        vf = vertebra_frame(st, subject, level, by_side)
        tgt = Target.of(row, vf)
        centre_mm, points = vf.isocentre, vf.points
    elif centre is not None:
        centre_mm = np.asarray(centre, float)
        points = centre_mm + CUBE_HALF_MM * np.array(
            [[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float
        )
    else:
        raise ConfigError("Expected --subject (a registered, planned CT) or --centre X,Y,Z.", option="centre")
    if policy_spec in ("expert",) or (policy_spec or "").startswith("noisy-expert"):
        if tgt is None:
            raise ConfigError("The reference policies follow the plan: give --subject.", option="policy")
    xs = load_images(images, matrices, log, i0, scale)
    check_level_in_view(xs, centre_mm, level)
    views = tuple(policy.views) if hasattr(policy, "views") else ep.views
    scene = ImageScene(policy_views(xs, views, sim, centre_mm, points), sim.spectrum(), sim.cannula)
    if start_pose is not None:
        start = _read_pose(start_pose)
        case_seed = None
    elif tgt is not None:
        case_seed = _seed(seed, row["trajectory"], repeat)
        start = draw_start(np.random.default_rng(case_seed), tgt, sim, ep, init or ep.init).pose
    else:
        raise ConfigError(
            "Without a plan the start must be given: --start-pose FILE (a 4 x 4 JSON).", option="start-pose"
        )
    if hasattr(policy, "script"):
        policy.script(start, tgt, ep, np.random.default_rng([case_seed or 0, 1]))
    steps = max_steps if max_steps is not None else (3 * ep.steps) // 2
    t0 = time.perf_counter()
    res = rollout(scene, views, policy, start, tgt, steps, side=side)
    seconds = time.perf_counter() - t0
    result = {
        "run": Path(run).name if run else policy.name,
        "policy": policy.name,
        "checkpoint_digest": getattr(policy, "meta", {}).get("dataset_digest", ""),
        "images": [str(p) for p in images],
        "image_digests": [_sha256(p) for p in images],
        "matrices": [str(p) for p in matrices],
        "level": level,
        "side": side,
        "subject": subject or "",
        "trajectory": row["trajectory"] if row else "",
        "seed": case_seed if case_seed is not None else -1,
        "repeat": repeat,
        "steps": res.steps,
        "max_steps": steps,
        "phase_reached": res.phase,
        "post_insertion_updates": res.post_insertion_updates,
        "seconds": seconds,
        "graded": row is not None,
    }
    if row is not None:
        surface, vpose, plan = vertebra_grading(st, row)
        g = grade(surface, res.final_pose, side, vpose, tgt.entry, tgt.target, isthmus=isthmus_of(row, plan))
        result.update(
            {
                "grade": g.grade,
                "acceptable": g.acceptable,
                "breach_mm": g.breach_mm,
                "inserted": g.inserted,
                "entry_mm": g.entry_mm,
                "angle_deg": g.angle_deg,
                "depth_mm": g.depth_mm,
                "reached_depth": res.reached_depth,
            }
        )
    _write_outputs(Path(out), res.poses, result, xs, sim, gif)
    return result


def _read_pose(path: str) -> np.ndarray:
    try:
        pose = np.asarray(json.loads(Path(path).read_text()), float)
    except (OSError, ValueError) as e:
        raise InputError(f"cannot read the start pose ({type(e).__name__}: {e})", file=path) from None
    if pose.shape != (4, 4) or not np.allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-6):
        raise InputError("expected a 4 x 4 rigid pose (cannula -> world, tip origin, +z along the shaft)", file=path)
    return pose


def _sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def steps_table(poses: np.ndarray):
    """One row per pose: step, tip (mm), rotation quaternion (qx, qy, qz, qw; qw >= 0), the 4 x 4 pose."""
    import pyarrow as pa

    from xspine_data.lerobot import state_of  # the export's pose state: tip + quaternion

    state = state_of(poses)
    return pa.table(
        {
            "step": pa.array(np.arange(len(poses)), pa.int32()),
            "tip_mm": pa.FixedSizeListArray.from_arrays(pa.array(state[:, :3].ravel()), 3),
            "quaternion": pa.FixedSizeListArray.from_arrays(pa.array(state[:, 3:].ravel()), 4),
            "pose": pa.FixedSizeListArray.from_arrays(pa.array(poses.reshape(-1)), 16),
        }
    )


def _write_outputs(out: Path, poses: np.ndarray, result: dict, xs: list[XrayImage], sim: SimParams, gif: bool) -> None:
    """steps.parquet, poses.npy, result.json, overlay.png (last step) and overlay.gif: written under
    temporary names, then renamed, so a failure leaves no partial file."""
    import pyarrow.parquet as pq
    from PIL import Image

    from xspine_data.sim.postprocess import to_display

    out.mkdir(parents=True, exist_ok=True)
    names = ["steps.parquet", "poses.npy", "overlay.png", "result.json"] + (["overlay.gif"] if gif else [])
    try:
        pq.write_table(steps_table(poses), _tmp(out / "steps.parquet"))
        with open(_tmp(out / "poses.npy"), "wb") as f:
            np.save(f, poses, allow_pickle=False)
        scene = overlay_scene(xs, sim.spectrum(), sim.cannula)
        windows = {n: tuple(np.percentile(scene.anatomy(n), [1.0, 99.5])) for n in scene.cameras}

        def frame(pose):
            imgs = scene.render(pose)
            h = max(i.shape[0] for i in imgs.values())
            tiles = [np.pad(to_display(imgs[n], windows[n]), ((0, h - imgs[n].shape[0]), (0, 4))) for n in imgs]
            return Image.fromarray(np.concatenate(tiles, axis=1))

        last = frame(poses[-1])
        last.save(_tmp(out / "overlay.png"), format="PNG")
        if gif:
            frames = [frame(p) for p in poses[: -1 : max(1, len(poses) // 120)]] + [last]
            frames[0].save(
                _tmp(out / "overlay.gif"), format="GIF", save_all=True, append_images=frames[1:], duration=80, loop=0
            )
        _tmp(out / "result.json").write_text(json.dumps(result, indent=1, default=float))
    except BaseException:
        for n in names:
            _tmp(out / n).unlink(missing_ok=True)
        raise
    for n in names:
        os.replace(_tmp(out / n), out / n)


def _tmp(path: Path) -> Path:
    return path.with_name(path.name + ".tmp")
