"""Pictures a person can judge a plan or an episode by.

``episode_figure`` (the study's Fig. 3 style): each view (rows) at a few
steps (columns: start, end of navigation, end of orientation, mid and end of
insertion) with the tip's remaining path projected as coloured dots
(navigation blue, orientation orange, insertion red); ``episode_gif``
animates every step of all views side by side.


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
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from .errors import XspineError

PIXEL_MM = 0.25
HALF_MM = 40.0
_COLOURS = {True: "#2ca02c", False: "#d62728"}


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
    sub = store.open_object("import", rows[0]["import_key"])
    ct, labels = np.asarray(sub["ct"][...], np.float32), np.asarray(sub["labels"][...])
    affine = np.asarray(sub.attrs["affine"])
    labels_of = {(r["subject"], r["level"]): r["label"] for r in store.read_table("vertebrae").to_pylist()}
    if (subject, level) not in labels_of:
        raise XspineError(
            f"Expected {subject}/{level} in the vertebrae table of {store.root}. It is missing (rebuild the store)."
        )
    label = labels_of[(subject, level)]
    mask = (labels == label).astype(np.float32)
    pose = np.eye(4)
    plan = (
        store.open_object("plan", rows[0]["key"]) if rows[0]["key"] and store.has("plan", rows[0]["key"]) else None
    )  # both sides share it
    if plan is not None and "pose" in plan:
        pose = np.asarray(plan["pose"][...])
    right, sup = pose[:3, 0], pose[:3, 2]
    planned = [r for r in rows if r["length_mm"] > 0]
    if not planned:
        raise XspineError(f"{subject}/{level}: nothing to draw ({rows[0]['reason']}).")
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
    e_u = right
    e_v = np.cross(mean_dir, right)
    e_v = e_v * np.sign(e_v @ sup)
    views = [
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
            e_u,
            e_v,
            True,
        ),
    ]
    fig, axes = plt.subplots(1, 3, figsize=(15, 5.4), dpi=110)
    ext = [-HALF_MM, HALF_MM, -HALF_MM, HALF_MM]
    for ax, (title, c, u, v, en_face) in zip(axes, views):
        img = _plane_sample(ct, affine, c, u, v, order=1)
        ax.imshow(img, cmap="gray", vmin=-300, vmax=1300, extent=ext)
        ax.contour(
            np.flipud(_plane_sample(mask, affine, c, u, v, order=1)),
            levels=[0.5],
            colors="#1f77b4",
            linewidths=0.8,
            extent=ext,
        )
        for r in rows:
            if r["length_mm"] <= 0:
                continue
            col = _COLOURS[bool(r["accepted"])]
            if en_face:
                if r["isthmus_found"] and plan is not None and f"isthmus/{r['side']}" in plan:
                    poly = np.asarray(plan[f"isthmus/{r['side']}"][...])
                    pu, pv = _project(poly, c, u, v)
                    ax.plot(pu, pv, color="#ff7f0e", lw=1.2)
                # where the axis crosses this view's plane
                e, d = np.array(r["entry_mm"]), np.array(r["direction"])
                n = np.cross(u, v)
                t = ((c - e) @ n) / (d @ n)
                ax.plot(*_project(e + t * d, c, u, v), "+", color=col, ms=12, mew=2)
                continue
            (eu, ev), (tu, tv) = _project(r["entry_mm"], c, u, v), _project(r["target_mm"], c, u, v)
            ax.plot([eu, tu], [ev, tv], color=col, lw=2)
            ax.plot([eu], [ev], "o", color=col, ms=5)
            ax.plot([tu], [tv], "s", color=col, ms=5)
            (ru, rv), (qu, qv) = _project(r["reference_entry_mm"], c, u, v), _project(r["reference_target_mm"], c, u, v)
            ax.plot([ru, qu], [rv, qv], "--", color="#ffdd57", lw=1)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("mm")
        ax.set_xlim(-HALF_MM, HALF_MM)
        ax.set_ylim(-HALF_MM, HALF_MM)
    lines = [
        f"{r['side']}: {'accepted' if r['accepted'] else 'rejected'}, mean wall {r['mean_wall_mm']:.2f} mm, "
        f"transverse {r['transverse_deg']:.1f} deg, sagittal {r['sagittal_deg']:.1f} deg, "
        f"isthmus {r['isthmus_width_mm']:.1f} x {r['isthmus_height_mm']:.1f} mm"
        + ("" if r["accepted"] else f" ({r['reason'][:70]})")
        for r in rows
    ]
    fig.suptitle(
        f"{subject} {level}: planned trajectories (SSM fit RMSE {rows[0]['ssm_rmse_mm']:.2f} mm)\n" + "\n".join(lines),
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out


PHASE_COLOURS = ("#1f77b4", "#ff7f0e", "#d62728")  # navigation, orientation, insertion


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


def episode_figure(store, episode_id: str, out: str) -> str:
    """PNG: views x key steps with the remaining tip path as dots, coloured by phase."""
    return draw_episode(_episode(store, episode_id), out)


def draw_episode(ep, out: str) -> str:
    """``episode_figure`` for an opened ``dataset.Episode``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    episode_id = ep.id
    steps, wins = _key_steps(ep), _windows(ep)
    tips = ep.poses[:, :3, 3]
    uv = ep.project(tips)  # (V, T, 2)
    nv = len(ep.views)
    fig, axs = plt.subplots(nv, len(steps), figsize=(2.6 * len(steps), 2.6 * nv + 0.4), dpi=110, squeeze=False)
    for j, t in enumerate(steps):
        img = ep.images_at(t)
        for v, name in enumerate(ep.views):
            a = axs[v, j]
            a.imshow(img[v], cmap="gray", vmin=wins[v][0], vmax=wins[v][1])
            ahead = np.arange(t, ep.steps, max(1, ep.steps // 40))
            a.scatter(uv[v, ahead, 0], uv[v, ahead, 1], s=5, c=[PHASE_COLOURS[k] for k in ep.phase[ahead]])
            h, w = img[v].shape
            a.set_xlim(-0.5, w - 0.5)
            a.set_ylim(h - 0.5, -0.5)
            a.set_xticks([])
            a.set_yticks([])
            if v == 0:
                from .motion import PHASES

                a.set_title(f"t = {t} ({PHASES[int(ep.phase[t])]})", fontsize=8)
            if j == 0:
                a.set_ylabel(name, fontsize=8)
    fig.suptitle(f"{episode_id}  (blue navigation, orange orientation, red insertion: the path ahead)", fontsize=9)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out


def episode_gif(store, episode_id: str, out: str, every: int = 1, fps: int = 20) -> str:
    """GIF: every ``every``-th step, the views side by side with the remaining tip path."""
    from PIL import Image, ImageDraw

    ep = _episode(store, episode_id)
    wins = _windows(ep)
    uv = ep.project(ep.poses[:, :3, 3])
    frames = []
    for t in range(0, ep.steps, every):
        img = ep.images_at(t)
        tiles = []
        for v in range(len(ep.views)):
            lo, hi = wins[v]
            g = (np.clip((img[v] - lo) / max(hi - lo, 1e-6), 0, 1) * 255).astype(np.uint8)
            tile = Image.fromarray(g).convert("RGB")
            draw = ImageDraw.Draw(tile)
            for k in range(t, ep.steps, max(1, ep.steps // 40)):
                u, w_ = uv[v, k]
                draw.ellipse([u - 1.5, w_ - 1.5, u + 1.5, w_ + 1.5], fill=PHASE_COLOURS[int(ep.phase[k])])
            tiles.append(tile)
        strip = Image.new("RGB", (sum(t_.width for t_ in tiles), max(t_.height for t_ in tiles)))
        x = 0
        for tile in tiles:
            strip.paste(tile, (x, 0))
            x += tile.width
        frames.append(strip)
    frames[0].save(out, save_all=True, append_images=frames[1:], duration=int(1000 / fps), loop=0)
    return out
