"""Pictures a person can judge a plan or an episode by.

``episode_figure`` (the study's Fig. 3 style): each view (rows) at a few
steps (columns: start, end of navigation, end of orientation, mid and end of
insertion) with the tip's remaining path projected (navigation blue dots,
orientation an orange ring at the pivot, since the tip stays put while the
shaft turns, insertion red dots) and a legend; ``episode_gif`` animates the
views side by side, labelled (view names, step, phase), at most
``GIF_MAX_BYTES`` (frames are skipped until it fits).

``plan_figure``: three oblique CT slices through one vertebra, in its own
frame (from the SSM pose), with the vertebra's outline and the planned
trajectories drawn in (green accepted, red rejected; dots: entry and
target; dashed: the propagated reference before the candidate search):

- *axial*: the plane through both trajectories (spanned by the vertebra's
  left-right axis and their mean direction);
- *sagittal*: the plane through the right trajectory and the vertebra's
  superior axis (the left one if only it was planned);
- *en face*: across the mean direction through the isthmus centres, the view
  down the pedicles (the AP "pedicle oval"), with the isthmus outlines.

Every picture carries orientation letters at its edges and a mm scale bar,
both derived from the geometry that made it (world RAS+: +x the patient's
right, +y anterior, +z superior): for a CT slice, the RAS letter of the
dominant component of its in-plane axes, and its pixel spacing; for an
X-ray view, the world directions its projection matrix maps to image right
and up, and its pixel size at the isocentre (the source-isocentre distance
over the focal length in pixels; objects nearer the source look larger).
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from .errors import XspineError

PIXEL_MM = 0.25
HALF_MM = 40.0
_COLOURS = {True: "#2ca02c", False: "#d62728"}
RAS_LETTERS = (("L", "R"), ("P", "A"), ("I", "S"))  # (-, +) along world x, y, z (RAS+)
MARKER_COLOUR = "#ffd400"  # orientation letters and scale bars
VERTEBRA_COLOUR = "#1f77b4"
ISTHMUS_COLOUR = "#ff7f0e"
REFERENCE_COLOUR = "#ffdd57"


# -- geometry of the pictures (world RAS+ mm) ---------------------------------------------------


def orientation_letter(direction) -> str:
    """The patient-direction letter (R/L, A/P, S/I) of a world RAS+ ``direction``: that of
    its largest component (R for +x, A for +y, S for +z)."""
    d = np.asarray(direction, float)
    if d.shape != (3,) or not np.all(np.isfinite(d)) or not np.any(d):
        raise ValueError(f"Expected a finite, non-zero 3-vector (world RAS+). Got {d!r} instead.")
    axis = int(np.argmax(np.abs(d)))
    return RAS_LETTERS[axis][int(d[axis] > 0)]


def edge_letters(right, up) -> dict[str, str]:
    """Letters for the image edges of a picture whose +column direction is the world RAS+
    vector ``right`` and whose towards-the-top-row direction is ``up``."""
    r, u = np.asarray(right, float), np.asarray(up, float)
    return {
        "left": orientation_letter(-r),
        "right": orientation_letter(r),
        "top": orientation_letter(u),
        "bottom": orientation_letter(-u),
    }


def projection_axes(P) -> tuple[np.ndarray, np.ndarray]:
    """World RAS+ unit directions that move a point's image right (+u) and up (-v).

    ``P`` (3, 4) maps world mm to homogeneous pixels (u w, v w, w) with w > 0 in front of
    the source (``K [R | t]``). Moving along d changes the image by (m1 . d, m2 . d) / w
    when m3 . d = 0 (m_i: P's rows, first three columns), so image right is the direction
    normal to m2 and m3 with m1 . d > 0, and image down the one normal to m3 and m1 with
    m2 . d > 0."""
    m = np.asarray(P, float)[:, :3]
    right = np.cross(m[1], m[2])
    right *= np.sign(right @ m[0])
    down = np.cross(m[2], m[0])
    down *= np.sign(down @ m[1])
    return right / np.linalg.norm(right), -down / np.linalg.norm(down)


def projection_pixel_mm(P, depth_mm: float) -> float:
    """mm per image column of ``P`` (see ``projection_axes``) on the plane parallel to the
    detector ``depth_mm`` from the source (for a C-arm view: the isocentre at the
    source-isocentre distance). With P's third row scaled to unit length w is the depth in
    mm, and one mm along image right moves (m1 . right) / depth pixels."""
    m = np.asarray(P, float)
    m = m / np.linalg.norm(m[2, :3])
    right, _ = projection_axes(m)
    return float(depth_mm / (m[0, :3] @ right))


def nice_length_mm(field_mm: float, fraction: float = 0.25) -> float:
    """A scale bar's length: the longest 1, 2 or 5 x 10^k mm not over ``fraction`` of ``field_mm``."""
    target = fraction * field_mm
    if not target > 0:
        raise ValueError(f"Expected a positive field of view. Got {field_mm} mm instead.")
    k = math.floor(math.log10(target))
    return float(next(m * 10.0**k for m in (5, 2, 1) if m * 10.0**k <= target))


def scale_bar_px(length_mm: float, pixel_mm: float) -> float:
    """Length in pixels of a ``length_mm`` bar on an image of ``pixel_mm`` mm per pixel."""
    return length_mm / pixel_mm


@dataclass(frozen=True)
class ViewMarks:
    """What to mark on one X-ray view: edge letters, mm per pixel at the isocentre, the bar."""

    letters: dict[str, str]
    pixel_mm: float
    bar_mm: float

    @property
    def bar_px(self) -> float:
        return scale_bar_px(self.bar_mm, self.pixel_mm)


def isocentre_depth_mm(ep) -> float:
    """The source-isocentre distance the episode was simulated with (its ``[sim]`` params)."""
    from .sim.carm import CarmParams

    sim = ep.attrs.get("xspine", {}).get("params", {}).get("sim", {})
    return float(sim.get("sid_mm", CarmParams.sid_mm))


def view_marks(ep, width_px: int) -> list[ViewMarks]:
    """Per view of ``ep`` (an opened ``dataset.Episode``) with images ``width_px`` wide: the
    letters and the scale at the isocentre, from the stored projection matrices."""
    depth = isocentre_depth_mm(ep)
    out = []
    for P in ep.projections:
        right, up = projection_axes(P)
        pixel_mm = projection_pixel_mm(P, depth)
        out.append(ViewMarks(edge_letters(right, up), pixel_mm, nice_length_mm(width_px * pixel_mm)))
    return out


# -- matplotlib marks -----------------------------------------------------------------------------

_EDGE_SPOTS = {  # axes fraction x, y and alignment of each edge's letter
    "top": (0.5, 0.985, "center", "top"),
    "bottom": (0.5, 0.015, "center", "bottom"),
    "left": (0.015, 0.5, "left", "center"),
    "right": (0.985, 0.5, "right", "center"),
}


def _draw_letters(ax, letters: dict[str, str], fontsize: float = 8) -> None:
    """Orientation letters inside the edges of ``ax`` (texts with gid ``orientation-<edge>``)."""
    for edge, (x, y, ha, va) in _EDGE_SPOTS.items():
        ax.text(
            x,
            y,
            letters[edge],
            transform=ax.transAxes,
            ha=ha,
            va=va,
            color=MARKER_COLOUR,
            fontsize=fontsize,
            fontweight="bold",
            gid=f"orientation-{edge}",
            bbox={"boxstyle": "square,pad=0.15", "fc": "black", "ec": "none", "alpha": 0.55},
        )


def _draw_scale_bar(ax, x0: float, y0: float, length: float, text: str, fontsize: float = 7) -> None:
    """A horizontal bar ``length`` data units long from (x0, y0) (gid ``scale-bar``), ``text`` above it."""
    from matplotlib import patheffects

    outline = [patheffects.withStroke(linewidth=2, foreground="black")]
    ax.plot(
        [x0, x0 + length], [y0, y0], color=MARKER_COLOUR, lw=2.5, solid_capstyle="butt", gid="scale-bar", label="_bar"
    )
    ax.annotate(
        text,
        (x0 + length / 2, y0),
        xytext=(0, 2.5),
        textcoords="offset points",
        ha="center",
        va="bottom",
        color=MARKER_COLOUR,
        fontsize=fontsize,
        gid="scale-bar-text",
        path_effects=outline,
    )


def _once(seen: set, label: str) -> str:
    """``label`` the first time (a legend entry), a hidden label after (matplotlib skips ``_``)."""
    if label in seen:
        return "_" + label
    seen.add(label)
    return label


# -- plan pictures --------------------------------------------------------------------------------


def _plane_sample(volume: np.ndarray, affine: np.ndarray, centre, u, v, order: int) -> np.ndarray:
    """Sample ``volume`` on a plane (centre + a u + b v, |a|, |b| <= HALF_MM); rows run along -v."""
    g = np.arange(-HALF_MM, HALF_MM + 1e-9, PIXEL_MM)
    a, b = np.meshgrid(g, -g)  # image rows top (+v) to bottom
    world = centre + a[..., None] * u + b[..., None] * v
    ijk = (world - affine[:3, 3]) @ np.linalg.inv(affine[:3, :3]).T
    return ndimage.map_coordinates(
        volume, np.moveaxis(ijk, -1, 0), order=order, mode="constant", cval=volume.min() if order else 0
    )


def _project(p, centre, u, v):
    d = np.asarray(p) - centre
    return d @ u, d @ v


def plan_figure(store, subject: str, level: str, out: str) -> str:
    """Draw the plan of ``subject``'s ``level`` into ``out`` (PNG); returns ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plan_plot(store, subject, level)
    fig.savefig(out)
    plt.close(fig)
    return out


def plan_views(rows: list[dict], pose: np.ndarray) -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray, bool]]:
    """The three slices of ``plan_figure``: (title, centre, u, v, en face) in world RAS+ mm,
    u the image's +column and v its towards-the-top direction (unit vectors)."""
    right, sup = pose[:3, 0], pose[:3, 2]
    planned = [r for r in rows if r["length_mm"] > 0]
    dirs = np.array([r["direction"] for r in planned])
    mean_dir = dirs.mean(axis=0) / np.linalg.norm(dirs.mean(axis=0))
    mids = np.array([(np.array(r["entry_mm"]) + np.array(r["target_mm"])) / 2 for r in planned])
    ist = [np.array(r["isthmus_centre_mm"]) for r in planned if r["isthmus_found"]]
    fwd = mean_dir - (mean_dir @ right) * right
    fwd /= np.linalg.norm(fwd)
    side_row = next((r for r in planned if r["side"] == "right"), planned[0])
    d_side = np.array(side_row["direction"])
    s_u = d_side - (d_side @ sup) * sup
    s_u /= np.linalg.norm(s_u)
    s_v = sup - (sup @ s_u) * s_u
    s_v /= np.linalg.norm(s_v)
    e_v = np.cross(mean_dir, right)
    e_v = e_v * np.sign(e_v @ sup)
    return [
        ("axial (through both trajectories)", mids.mean(axis=0), right, fwd, False),
        (
            f"sagittal ({side_row['side']} trajectory)",
            (np.array(side_row["entry_mm"]) + np.array(side_row["target_mm"])) / 2,
            s_u,
            s_v,
            False,
        ),
        (
            "en face (down the pedicles, at the isthmus)",
            np.mean(ist, axis=0) if ist else mids.mean(axis=0),
            right,
            e_v,
            True,
        ),
    ]


def _plan_rows(store, subject: str, level: str) -> list[dict]:
    traj = store.read_table("trajectories")
    if traj is None:
        raise XspineError(
            f"Expected a trajectories table in store {store.root}. Got none (build the plan stage first)."
        )
    rows = [r for r in traj.to_pylist() if r["subject"] == subject and r["level"] == level]
    if not rows:
        known = sorted({f"{r['subject']}/{r['level']}" for r in traj.to_pylist()})
        raise XspineError(
            f"Expected a planned vertebra. Got {subject}/{level}, "
            f"which is not in the trajectories table (e.g. {', '.join(known[:5])})."
        )
    return rows


def plan_plot(store, subject: str, level: str):
    """The ``plan_figure`` as a matplotlib Figure (the caller saves and closes it)."""
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    rows = _plan_rows(store, subject, level)
    sub = store.open_object("import", rows[0]["import_key"])
    ct, labels = np.asarray(sub["ct"][...], np.float32), np.asarray(sub["labels"][...])
    affine = np.asarray(sub.attrs["affine"])
    labels_of = {(r["subject"], r["level"]): r["label"] for r in store.read_table("vertebrae").to_pylist()}
    if (subject, level) not in labels_of:
        raise XspineError(
            f"Expected {subject}/{level} in the vertebrae table of {store.root}. It is missing (rebuild the store)."
        )
    mask = (labels == labels_of[(subject, level)]).astype(np.float32)
    pose = np.eye(4)
    plan = (
        store.open_object("plan", rows[0]["key"]) if rows[0]["key"] and store.has("plan", rows[0]["key"]) else None
    )  # both sides share it
    if plan is not None and "pose" in plan:
        pose = np.asarray(plan["pose"][...])
    if not any(r["length_mm"] > 0 for r in rows):
        raise XspineError(f"{subject}/{level}: nothing to draw ({rows[0]['reason']}).")
    fig, axes = plt.subplots(1, 3, figsize=(15, 6.2), dpi=110)
    ext = [-HALF_MM, HALF_MM, -HALF_MM, HALF_MM]  # the outer samples' centres (contour's extent)
    edge = HALF_MM + PIXEL_MM / 2
    pixels = [-edge, edge, -edge, edge]  # their outer edges (imshow's extent): PIXEL_MM per image pixel
    seen: set = set()
    bar_mm = nice_length_mm(2 * HALF_MM)
    for ax, (title, c, u, v, en_face) in zip(axes, plan_views(rows, pose)):
        img = _plane_sample(ct, affine, c, u, v, order=1)
        ax.imshow(img, cmap="gray", vmin=-300, vmax=1300, extent=pixels)
        ax.contour(
            np.flipud(_plane_sample(mask, affine, c, u, v, order=1)),
            levels=[0.5],
            colors=VERTEBRA_COLOUR,
            linewidths=0.8,
            extent=ext,
        )
        for r in rows:
            if r["length_mm"] > 0:
                _draw_trajectory(ax, r, plan, c, u, v, en_face, seen)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("mm (in the slice plane)")
        ax.set_xlim(-HALF_MM, HALF_MM)
        ax.set_ylim(-HALF_MM, HALF_MM)
        _draw_letters(ax, edge_letters(u, v), fontsize=10)
        # axes units are mm: the bar's scale_bar_px(bar_mm, PIXEL_MM) pixels span bar_mm here
        _draw_scale_bar(ax, -0.88 * HALF_MM, -0.86 * HALF_MM, bar_mm, f"{bar_mm:g} mm", fontsize=9)
    handles = [Line2D([], [], color=VERTEBRA_COLOUR, lw=0.8, label="vertebra outline (CT labels)")]
    handles += [h for a in axes for h in a.get_lines() if not h.get_label().startswith("_")]
    fig.legend(handles=handles, loc="lower center", ncol=4, fontsize=8, frameon=False)
    lines = [
        f"{r['side']}: {'accepted' if r['accepted'] else 'rejected'}, mean wall {r['mean_wall_mm']:.2f} mm, "
        f"transverse {r['transverse_deg']:.1f} deg, sagittal {r['sagittal_deg']:.1f} deg, "
        f"isthmus {r['isthmus_width_mm']:.1f} x {r['isthmus_height_mm']:.1f} mm"
        + ("" if r["accepted"] else f" ({r['reason'][:70]})")
        for r in rows
    ]
    fig.suptitle(
        f"{subject} {level}: planned trajectories (SSM fit RMSE {rows[0]['ssm_rmse_mm']:.2f} mm; "
        f"letters: patient directions R/L, A/P, S/I; scale bar {bar_mm:g} mm)\n" + "\n".join(lines),
        fontsize=9,
    )
    fig.tight_layout(rect=(0, 0.1, 1, 1))
    return fig


def _draw_trajectory(ax, r: dict, plan, c, u, v, en_face: bool, seen: set) -> None:
    """One planned side on one slice; each kind of line or marker labelled once for the legend."""
    col = _COLOURS[bool(r["accepted"])]
    status = "accepted" if r["accepted"] else "rejected"
    if en_face:
        if r["isthmus_found"] and plan is not None and f"isthmus/{r['side']}" in plan:
            pu, pv = _project(np.asarray(plan[f"isthmus/{r['side']}"][...]), c, u, v)
            ax.plot(pu, pv, color=ISTHMUS_COLOUR, lw=1.2, label=_once(seen, "isthmus outline"))
        # where the axis crosses this view's plane
        e, d = np.array(r["entry_mm"]), np.array(r["direction"])
        n = np.cross(u, v)
        t = ((c - e) @ n) / (d @ n)
        ax.plot(
            *_project(e + t * d, c, u, v),
            "+",
            color=col,
            ms=12,
            mew=2,
            label=_once(seen, f"{status} axis through the en face plane"),
        )
        return
    (eu, ev), (tu, tv) = _project(r["entry_mm"], c, u, v), _project(r["target_mm"], c, u, v)
    ax.plot([eu, tu], [ev, tv], color=col, lw=2, label=_once(seen, f"{status} trajectory"))
    ax.plot([eu], [ev], "o", color=col, ms=5, label=_once(seen, f"{status} entry"))
    ax.plot([tu], [tv], "s", color=col, ms=5, label=_once(seen, f"{status} target"))
    (ru, rv), (qu, qv) = _project(r["reference_entry_mm"], c, u, v), _project(r["reference_target_mm"], c, u, v)
    ax.plot([ru, qu], [rv, qv], "--", color=REFERENCE_COLOUR, lw=1, label=_once(seen, "reference (before the search)"))


# -- episode pictures -----------------------------------------------------------------------------

PHASE_COLOURS = ("#1f77b4", "#ff7f0e", "#d62728")  # navigation, orientation, insertion
PHASE_LABELS = ("navigation: tip path ahead", "orientation: pivot about the tip", "insertion: tip path ahead")
PATH_DOTS = 40  # about this many dots mark the whole path


def _episode(store, episode_id: str):
    from .dataset import open_episode

    return open_episode(store, episode_id)


def _windows(ep) -> list[tuple[float, float]]:
    """A display window per view from the first frame (the anatomy with the cannula off to the side)."""
    first = ep.images_at(0)
    return [tuple(np.percentile(first[v], [0.5, 99.5])) for v in range(len(ep.views))]


def _key_steps(ep) -> list[int]:
    n_nav, n_or = int(ep.attrs["phase_steps"]["navigation"]), int(ep.attrs["phase_steps"]["orientation"])
    last = ep.steps - 1
    return sorted({0, n_nav, n_nav + n_or, (n_nav + n_or + last) // 2, last})


def path_ahead(phase: np.ndarray, t: int) -> dict[int, np.ndarray]:
    """Steps >= t to mark, per phase index: every (T // PATH_DOTS)-th step and the first of
    each phase (a fixed grid, so the marks only disappear as t passes)."""
    steps = len(phase)
    firsts = np.flatnonzero(np.r_[True, phase[1:] != phase[:-1]])
    grid = np.union1d(np.arange(0, steps, max(1, steps // PATH_DOTS)), firsts)
    ahead = grid[grid >= t]
    return {k: ahead[phase[ahead] == k] for k in range(len(PHASE_COLOURS)) if np.any(phase[ahead] == k)}


def view_title(name: str) -> str:
    """A view's display name: ap -> AP, lat-crop -> LAT crop."""
    base, _, rest = name.partition("-")
    return base.upper() + (f" {rest}" if rest else "")


def episode_figure(store, episode_id: str, out: str) -> str:
    """PNG: views x key steps with the remaining tip path, coloured by phase."""
    return draw_episode(_episode(store, episode_id), out)


def draw_episode(ep, out: str) -> str:
    """``episode_figure`` for an opened ``dataset.Episode``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = episode_plot(ep)
    fig.savefig(out)
    plt.close(fig)
    return out


def episode_plot(ep):
    """The ``episode_figure`` of an opened episode as a matplotlib Figure (views in rows, key
    steps in columns; letters, scale bars at the isocentre, a legend of the phase marks)."""
    import matplotlib.pyplot as plt

    from .motion import PHASES

    steps, wins = _key_steps(ep), _windows(ep)
    uv = ep.project(ep.poses[:, :3, 3])  # (V, T, 2)
    nv = len(ep.views)
    fig, axs = plt.subplots(nv, len(steps), figsize=(2.6 * len(steps), 2.6 * nv + 0.9), dpi=110, squeeze=False)
    marks = None
    seen: set = set()
    for j, t in enumerate(steps):
        img = ep.images_at(t)
        h, w = img.shape[-2:]
        marks = marks or view_marks(ep, w)
        for v, name in enumerate(ep.views):
            a = axs[v, j]
            a.imshow(img[v], cmap="gray", vmin=wins[v][0], vmax=wins[v][1])
            _draw_path_ahead(a, uv[v], ep.phase, t, seen)
            a.set_xlim(-0.5, w - 0.5)
            a.set_ylim(h - 0.5, -0.5)
            a.set_xticks([])
            a.set_yticks([])
            _draw_letters(a, marks[v].letters, fontsize=7)
            _draw_scale_bar(a, 0.06 * w, 0.93 * h, marks[v].bar_px, f"{marks[v].bar_mm:g} mm", fontsize=6)
            if v == 0:
                a.set_title(f"t = {t} ({PHASES[int(ep.phase[t])]})", fontsize=8)
            if j == 0:
                a.set_ylabel(view_title(name), fontsize=8)
    handles = [h for a in axs.flat for h in a.collections if not h.get_label().startswith("_")]
    handles.sort(key=lambda h: PHASE_LABELS.index(h.get_label()))
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=8, frameon=False)
    fig.suptitle(
        f"{ep.id}: the tip's path ahead by phase; letters: patient directions; scale bars at the isocentre",
        fontsize=9,
    )
    fig.tight_layout(rect=(0, 0.6 / fig.get_figheight(), 1, 1))
    return fig


def _draw_path_ahead(ax, uv: np.ndarray, phase: np.ndarray, t: int, seen: set) -> None:
    """The tip's remaining path on one view (pixels ``uv`` (T, 2)): dots for the moving phases,
    a ring at the pivot for orientation (drawn last: the tip does not move while it turns)."""
    ahead = path_ahead(phase, t)
    for k in sorted(ahead, key=lambda k: k == 1):
        at = ahead[k]
        label = _once(seen, PHASE_LABELS[k])
        if k == 1:
            ax.scatter(
                uv[at, 0],
                uv[at, 1],
                s=36,
                facecolors="none",
                edgecolors=PHASE_COLOURS[k],
                lw=1.3,
                label=label,
                zorder=3,
            )
        else:
            ax.scatter(uv[at, 0], uv[at, 1], s=5, color=PHASE_COLOURS[k], label=label, zorder=2)


# -- the GIF --------------------------------------------------------------------------------------

GIF_MAX_BYTES = 2_000_000
GIF_TILE_PX = 160
GIF_GREYS = 64  # grey levels of the images (palette 0..63)
_INK_MARKER, _INK_PHASE, _INK_BAND, _INK_TEXT = GIF_GREYS, GIF_GREYS + 1, GIF_GREYS + 4, GIF_GREYS - 1
GIF_TRANSPARENT = 127  # "unchanged since the last frame" in delta frames
_HEADER_PX = 16


def gif_palette() -> list[int]:
    """The GIF's fixed 128-colour palette (flat RGB): greys, the marker and phase colours,
    the label band, and the transparent index."""

    def rgb(hex_colour: str) -> list[int]:
        return [int(hex_colour[i : i + 2], 16) for i in (1, 3, 5)]

    pal = []
    for i in range(GIF_GREYS):
        pal += [round(i * 255 / (GIF_GREYS - 1))] * 3
    pal += rgb(MARKER_COLOUR) + sum((rgb(c) for c in PHASE_COLOURS), []) + [24, 24, 24]
    pal += [0, 0, 0] * (GIF_TRANSPARENT - len(pal) // 3) + [255, 0, 255]
    return pal


def gif_steps(steps: int, every: int) -> list[int]:
    """The steps a GIF shows: every ``every``-th from 0, and the last (the plan reached)."""
    out = list(range(0, steps, every))
    return out if out[-1] == steps - 1 else [*out, steps - 1]


def gif_label(ep, t: int) -> str:
    """The per-frame label of step ``t``."""
    from .motion import PHASES

    return f"{ep.id}   t = {t} / {ep.steps - 1}   {PHASES[int(ep.phase[t])]}"


class GifFrames:
    """Frames of one episode as palette-index arrays (fixed palette, so unchanged pixels
    keep their index between frames), rendered on demand and kept."""

    def __init__(self, ep, tile_px: int):
        from PIL import ImageFont

        self.ep, self.tile = ep, tile_px
        self.wins = _windows(ep)
        self.uv = ep.project(ep.poses[:, :3, 3])
        self.width = int(ep.images_at(0).shape[-1])
        self.marks = view_marks(ep, self.width)
        self.font = ImageFont.load_default(size=11)
        self.small = ImageFont.load_default(size=10)
        self.legend = self._legend_layout(tile_px * len(ep.views))
        self.height = _HEADER_PX + tile_px + 17 + 15 * (1 + max(y for _, y, _ in self.legend))
        self.cache: dict[int, np.ndarray] = {}

    def __call__(self, t: int) -> np.ndarray:
        if t not in self.cache:
            self.cache[t] = self._render(t)
        return self.cache[t]

    def _legend_layout(self, width: int) -> list[tuple[int, int, int]]:
        """(x, line, item) of each legend item (PHASE_LABELS, then the scale note), wrapped to ``width``."""
        from PIL import Image, ImageDraw

        measure = ImageDraw.Draw(Image.new("P", (1, 1)))  # palette text is not antialiased: its own widths
        texts = [*PHASE_LABELS, "scale bars at the isocentre"]
        out, x, line = [], 4, 0
        for i, text in enumerate(texts):
            w = (12 if i < len(PHASE_LABELS) else 0) + math.ceil(measure.textbbox((0, 0), text, font=self.small)[2])
            if x > 4 and x + w > width - 4:
                x, line = 4, line + 1
            out.append((x, line, i))
            x += w + 12
        return out

    def _render(self, t: int) -> np.ndarray:
        from PIL import Image, ImageDraw

        ep, s = self.ep, self.tile
        img = ep.images_at(t)
        strip = Image.new("P", (s * len(ep.views), self.height), _INK_BAND)
        for v in range(len(ep.views)):
            strip.paste(self._tile(img[v], v), (v * s, _HEADER_PX))
        draw = ImageDraw.Draw(strip)
        for v, name in enumerate(ep.views):
            self._marks(draw, v, t, view_title(name))
        self._footer(draw, t)
        return np.asarray(strip)

    def _tile(self, image: np.ndarray, v: int):
        from PIL import Image

        lo, hi = self.wins[v]
        g = np.clip((image - lo) / max(hi - lo, 1e-6), 0, 1).astype(np.float32)
        g = np.asarray(Image.fromarray(g).resize((self.tile, self.tile), Image.Resampling.BILINEAR))
        idx = np.round(np.clip(g, 0, 1) * (GIF_GREYS - 1)).astype(np.uint8)
        return Image.frombytes("P", (self.tile, self.tile), idx.tobytes())

    def _marks(self, draw, v: int, t: int, title: str) -> None:
        """View ``v``'s name above its tile; on it the path ahead, the letters and the scale bar."""
        s, x0, y0 = self.tile, v * self.tile, _HEADER_PX
        k = s / self.width  # tile pixels per image pixel
        draw.text((x0 + s / 2, 2), title, fill=_INK_TEXT, font=self.font, anchor="mt")
        for ph, at in sorted(path_ahead(self.ep.phase, t).items(), key=lambda kv: kv[0] == 1):
            for u, w in (self.uv[v, at] + 0.5) * k - 0.5:
                if 0 <= u < s and 0 <= w < s:
                    r = 4.5 if ph == 1 else 1.6
                    box = [x0 + u - r, y0 + w - r, x0 + u + r, y0 + w + r]
                    if ph == 1:
                        draw.ellipse(box, outline=_INK_PHASE + ph, width=2)
                    else:
                        draw.ellipse(box, fill=_INK_PHASE + ph)
        m = self.marks[v]
        ink = {"fill": _INK_MARKER, "stroke_width": 1, "stroke_fill": 0}
        for edge, (xy, anchor) in {
            "top": ((x0 + s / 2, y0 + 2), "mt"),
            "bottom": ((x0 + s / 2, y0 + s - 2), "mb"),
            "left": ((x0 + 3, y0 + s / 2), "lm"),
            "right": ((x0 + s - 3, y0 + s / 2), "rm"),
        }.items():
            draw.text(xy, m.letters[edge], font=self.font, anchor=anchor, **ink)
        bar = m.bar_px * k
        bx, by = x0 + 0.06 * s, y0 + s - 6
        draw.rectangle([bx - 1, by - 2, bx + bar + 1, by + 2], fill=0)
        draw.rectangle([bx, by - 1, bx + bar, by + 1], fill=_INK_MARKER)
        draw.text((bx + bar / 2, by - 3), f"{m.bar_mm:g} mm", font=self.small, anchor="mb", **ink)

    def _footer(self, draw, t: int) -> None:
        """The step and phase (in the phase's colour), then the legend of the marks."""
        y0 = _HEADER_PX + self.tile + 2
        draw.text((4, y0), gif_label(self.ep, t), fill=_INK_PHASE + int(self.ep.phase[t]), font=self.font)
        for x, line, i in self.legend:
            y = y0 + 15 * (line + 1)
            if i == len(PHASE_LABELS):
                draw.text((x, y), "scale bars at the isocentre", fill=_INK_MARKER, font=self.small)
                continue
            if i == 1:
                draw.ellipse([x, y + 1, x + 9, y + 10], outline=_INK_PHASE + i, width=2)
            else:
                draw.ellipse([x + 2, y + 3, x + 7, y + 8], fill=_INK_PHASE + i)
            draw.text((x + 12, y), PHASE_LABELS[i], fill=_INK_TEXT, font=self.small)


def _encode_gif(frames: list[np.ndarray], duration_ms: int, comment: str) -> bytes:
    """GIF bytes: the first frame whole, each later one with its unchanged pixels transparent."""
    from PIL import Image

    pal = gif_palette()
    images = []
    for i, f in enumerate(frames):
        d = f if i == 0 else np.where(f == frames[i - 1], GIF_TRANSPARENT, f).astype(np.uint8)
        im = Image.frombytes("P", (d.shape[1], d.shape[0]), np.ascontiguousarray(d).tobytes())
        im.putpalette(pal)
        images.append(im)
    buf = io.BytesIO()
    images[0].save(
        buf,
        format="GIF",
        save_all=True,
        append_images=images[1:],
        duration=duration_ms,
        loop=0,
        disposal=1,
        transparency=GIF_TRANSPARENT,
        optimize=False,
        comment=comment,
    )
    return buf.getvalue()


def write_episode_gif(
    ep, out: str, every: int = 1, fps: int = 20, tile_px: int = GIF_TILE_PX, max_bytes: int = GIF_MAX_BYTES
) -> tuple[str, list[int]]:
    """``episode_gif`` for an opened episode; returns ``out`` and the steps it shows. Starts at
    every ``every``-th step and skips more (each frame shown as long as the steps it stands
    for, so the GIF keeps the episode's pace) until the file is at most ``max_bytes``."""
    render = GifFrames(ep, tile_px)
    stride = max(1, int(every))
    while True:
        steps = gif_steps(ep.steps, stride)
        comment = f"xspine episode {ep.id}: every {stride}-th step; scale bars at the isocentre"
        data = _encode_gif([render(t) for t in steps], max(20, round(1000 * stride / fps)), comment)
        if len(data) <= max_bytes or len(steps) <= 2:
            break
        stride = max(stride + 1, math.ceil(stride * len(data) / max_bytes))
    if len(data) > max_bytes:
        raise XspineError(
            f"Expected a GIF of at most {max_bytes} bytes. Got {len(data)} bytes with only the first and last "
            f"steps of {ep.id} (use a smaller tile than {tile_px} px)."
        )
    with open(out, "wb") as f:
        f.write(data)
    return out, steps


def episode_gif(
    store,
    episode_id: str,
    out: str,
    every: int = 1,
    fps: int = 20,
    tile_px: int = GIF_TILE_PX,
    max_bytes: int = GIF_MAX_BYTES,
) -> str:
    """GIF: the views side by side (each ``tile_px`` square) with the remaining tip path,
    orientation letters and scale bars, view names above and the step and phase below;
    every ``every``-th step or fewer, so that the file stays within ``max_bytes``."""
    return write_episode_gif(_episode(store, episode_id), out, every, fps, tile_px, max_bytes)[0]
