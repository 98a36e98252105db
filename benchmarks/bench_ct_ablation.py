"""Which part of a real CT the detector fails on: the CT's structures taken out one group at a time
(TotalSegmentator's full segmentation names them), the same frames re-rendered, the detector's pixel
error per view against the CT as it is.

    python benchmarks/bench_ct_ablation.py RUN --store xspine-store-cxr5 --split train \
        --seg data/example-ct/mask.nii.gz [--groups contrast,shoulder,ribs,table,all,spine] \
        [--frames 200] [--seed 0] [--out benchmarks/out/ct-ablation.parquet]

``--store`` holds the CT (one subject) built to the episodes stage; ``--seg`` is the
TotalSegmentator ``total`` task's multilabel NIfTI of that CT (``--ml``, v2 ids), on the CT's
grid. Each variant replaces, in the imported CT, every voxel of its group's structures by muscle
(40 HU, soft tissue), or removes what lies outside the body (``table``: the couch and its
mattress, what lies under the patient), or keeps the vertebrae alone in a body of water
(``spine``). The frames are the split's seeded frames (``--frames``, ``--seed``, as the other
open-loop benchmarks draw them), each re-rendered from its episode's view offsets and cannula pose
with the same noise draw for every variant, so only the anatomy differs between rows.

A measurement of where the gap is, not a training signal: the real CT is never trained on, and no
design choice is tuned to these numbers (they say which anatomy a phantom should have).
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from frames import detector_errors, open_run, parser

from xspine_data.anatomy.tissue import HU_MUSCLE
from xspine_data.sim.materials import AIR, SOFT_TISSUE

#: TotalSegmentator v2 ``total`` class ids per group (its class map: 51 heart ... 68 iliac vena right, 69-74
#: humeri, scapulae, claviculae, 92-115 ribs, 116-118 sternum and costal cartilages).
GROUPS = {
    "contrast": tuple(range(51, 69)),  # heart, aorta, pulmonary vein, arch branches, great veins, IVC, portal, iliacs
    "shoulder": tuple(range(69, 75)),  # humeri, scapulae, claviculae
    "ribs": tuple(range(92, 119)),  # ribs 1-12 both sides, sternum, costal cartilages
}
VERTEBRAE = tuple(range(25, 51))  # sacrum, S1, L5 ... C1


def body_mask(hu: np.ndarray) -> np.ndarray:
    """The patient: the largest connected part denser than -500 HU, its inner air (lungs, airway)
    filled slice by slice; the couch and mattress lie apart from it."""
    from scipy import ndimage

    # opened slice by slice: a 3-D opening would erode the volume's first and last slices away
    parts, n = ndimage.label(ndimage.binary_opening(hu > -500, structure=np.ones((3, 3, 1), bool), iterations=2))
    if n == 0:
        return np.zeros(hu.shape, bool)
    body = parts == 1 + int(np.argmax(ndimage.sum(np.ones(hu.shape), parts, range(1, n + 1))))
    body = ndimage.binary_dilation(body, structure=np.ones((3, 3, 1), bool), iterations=2)
    for k in range(hu.shape[2]):
        body[:, :, k] = ndimage.binary_fill_holes(body[:, :, k])
    return body


def variant(name: str, hu: np.ndarray, mats: np.ndarray, seg: np.ndarray, body: np.ndarray):
    """(HU, materials) of the CT with ``name``'s structures taken out."""
    hu, mats = hu.copy(), mats.copy()
    parts = [name] if name != "all" else ["table", *GROUPS]
    if name == "spine":
        keep = np.isin(seg, VERTEBRAE)
        hu[~keep], mats[~keep] = HU_MUSCLE, SOFT_TISSUE
        hu[~body], mats[~body] = -1000.0, AIR
        return hu, mats
    for part in parts:
        if part == "table":
            hu[~body], mats[~body] = -1000.0, AIR
        elif part in GROUPS:
            where = np.isin(seg, GROUPS[part])
            hu[where], mats[where] = HU_MUSCLE, SOFT_TISSUE
        elif part != "none":
            raise SystemExit(f"unknown group {part!r}: expected one of none, table, spine, all, {', '.join(GROUPS)}")
    return hu, mats


def seg_on_import(seg_path: str, import_group) -> np.ndarray:
    """The multilabel segmentation resampled (nearest) onto the imported CT's grid."""
    import nibabel as nib
    from scipy import ndimage

    img = nib.load(seg_path)
    lab = np.asarray(img.dataobj).astype(np.int16)
    affine = np.asarray(import_group.attrs["affine"], float)
    shape = import_group["ct"].shape
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), axis=-1).reshape(-1, 3)
    world = idx @ affine[:3, :3].T + affine[:3, 3]
    inv = np.linalg.inv(img.affine)
    vox = world @ inv[:3, :3].T + inv[:3, 3]
    return ndimage.map_coordinates(lab, vox.T, order=0, mode="constant", cval=0).reshape(shape)


def main() -> None:
    ap = parser(__doc__)
    ap.set_defaults(split="train")
    ap.add_argument("--seg", required=True, help="TotalSegmentator total-task multilabel NIfTI of the CT")
    ap.add_argument("--groups", default="none,table,contrast,shoulder,ribs,all,spine")
    ap.add_argument("--out", default=None, help="Parquet of the per-frame errors.")
    args = ap.parse_args()

    from xspine_data.episode_scene import episode_scene
    from xspine_data.scenes import cameras, vertebra_frame
    from xspine_data.sim.projector import Volume
    from xspine_data.sim.quantise import dequantise, quantise
    from xspine_model.evaluation.evaluate import store_settings

    policy, eps, frames = open_run(args)
    subjects = {eps.rows[e]["subject"] for e, _ in frames}
    if len(subjects) != 1:
        raise SystemExit(f"{args.store}: expected one subject in the {args.split} split, got {sorted(subjects)}")
    store = eps.store
    sim = store_settings(store)[0]
    g = store.open_object("import", _import_key(store))
    hu0 = np.asarray(g["ct"][...], np.float32)
    mats0 = np.asarray(g["materials"][...])
    affine = np.asarray(g.attrs["affine"], float)
    seg = seg_on_import(args.seg, g)
    body = body_mask(hu0)
    by_episode: dict[str, list[int]] = {}
    for eid, t in frames:
        by_episode.setdefault(eid, []).append(t)

    # what does not depend on the anatomy, once: each episode's frame, its views checked against the stored ones
    episodes = {}
    for eid in by_episode:
        ep = eps.open(eid)
        vf = vertebra_frame(store, ep.attrs["subject"], ep.attrs["level"])
        stored = dict(zip(ep.views, ep.projections))
        for v, cam in cameras(vf, sim, ep.attrs["offsets"], tuple(ep.views)).items():
            if not np.allclose(cam.P, stored[v], rtol=1e-9, atol=1e-6):
                raise SystemExit(f"{eid}: view {v} rebuilt unlike the stored one")
        episodes[eid] = ep, vf

    rows = []
    for name in args.groups.split(","):
        hu, mats = variant(name, hu0, mats0, seg, body)
        volume = Volume.from_ct(hu, mats, affine)
        for eid, (ep, vf) in episodes.items():
            scene = episode_scene(vf, volume, sim, tuple(ep.views), ep.attrs["offsets"])
            side, sel = int(ep.actions[0, 10]), [ep.views.index(v) for v in policy.views]
            for t in by_episode[eid]:
                rendered = scene.render(ep.poses[t], np.random.default_rng([int(ep.attrs["seed"]), 1, t]))
                images = np.stack([dequantise(quantise(rendered[v]), ep.scale) for v in ep.views])
                found = policy.detect(images[sel], side, str(ep.attrs["level"]))[0]
                for landmark, view, px in detector_errors(policy, ep, t, found):
                    rows.append({"variant": name, "episode": eid, "t": t, "level": str(ep.attrs["level"]),
                                 "landmark": landmark, "view": view, "px": px})  # fmt: skip
        print(f"  {name}: done", flush=True)
    df = pd.DataFrame(rows)
    pd.set_option("display.width", 200)
    order = args.groups.split(",")
    print(f"{args.run} on {args.store} {args.split}: {args.frames} frames, seed {args.seed}; mean pixel error")
    table = df.pivot_table(index="view", columns="variant", values="px", aggfunc="mean")[order]
    table.loc["all views"] = df.groupby("variant")["px"].mean()[order]
    table.loc["all views, median"] = df.groupby("variant")["px"].median()[order]
    print(table.round(2).to_string())
    if args.out:
        df.to_parquet(args.out, index=False)


def _import_key(store) -> str:
    keys = set(store.read_table("trajectories").to_pandas()["import_key"])
    if len(keys) != 1:
        raise SystemExit(f"{store}: expected one imported CT, got {len(keys)}")
    return keys.pop()


if __name__ == "__main__":
    main()
