"""Stages episodes and splits on the tiny store; the reading API."""

import shutil

import numpy as np
import pytest
from helpers import TINY_PIPELINE, write_manifest

from xspine_data.config import SplitParams, load_pipeline
from xspine_data.dataset import Episodes, open_episode
from xspine_data.motion import replay
from xspine_data.pipeline import build
from xspine_data.scenes import cameras, load_volume, vertebra_frame
from xspine_data.sim.scene import Scene
from xspine_data.stages.episodes import IMAGE_SCALE
from xspine_data.stages.splits import split_all, split_of
from xspine_data.store import Store

TINY = [
    {"subject": "tiny-01", "ct": "phantom:seed=11,levels=L1-L2,inplane=1.2,slice=2.5", "dataset": "tiny"},
    {
        "subject": "tiny-02",
        "ct": "phantom:seed=12,levels=T12-L1,fracture=L1:biconcave:2,inplane=1.2,slice=2.5",
        "dataset": "tiny",
        "tags": "fracture",
    },
]


def test_every_accepted_trajectory_has_an_episode_that_replays(tiny_store):
    st = Store(tiny_store)
    accepted = [r["trajectory"] for r in st.read_table("trajectories").to_pylist() if r["accepted"]]
    eps = Episodes(st)
    assert sorted(r["trajectory"] for r in eps.rows.values()) == sorted(accepted) and len(accepted) >= 6
    p = load_pipeline(TINY_PIPELINE)
    for eid in eps.ids:
        ep = eps.open(eid)
        T = p.episodes.steps
        assert ep.steps == T and ep.actions.shape == (T, 11) and ep.poses.shape == (T, 4, 4)
        assert ep._images.shape == (T, 4, p.sim.image_px, p.sim.image_px) and ep._images.dtype == np.uint16
        assert ep._images.chunks == (16, 4, p.sim.image_px, p.sim.image_px)
        assert np.abs(replay(ep.poses[0], ep.actions)[:, :3, 3] - ep.poses[:, :3, 3]).max() <= 1e-6
        entry, target = np.array(ep.attrs["entry_mm"]), np.array(ep.attrs["target_mm"])
        axis = (target - entry) / np.linalg.norm(target - entry)
        assert np.linalg.norm(ep.poses[-1, :3, 3] - target) <= 0.01
        assert np.rad2deg(np.arccos(min(1.0, ep.poses[-1, :3, 2] @ axis))) <= 0.01
        assert set(np.unique(ep.phase)) == {0, 1, 2} and np.all(np.diff(ep.phase.astype(int)) >= 0)


def test_an_episode_re_simulates_from_its_attrs(tiny_store):
    """Cameras rebuilt from the stored offsets give the stored projections, and
    rendering the stored poses gives the stored images exactly (uint16)."""
    st = Store(tiny_store)
    eps = Episodes(st)
    ep = eps.open(eps.ids[0])
    row = eps.rows[eps.ids[0]]
    sim = load_pipeline(TINY_PIPELINE).sim
    cams = cameras(vertebra_frame(st, row["subject"], row["level"]), sim, ep.attrs["offsets"])
    assert np.allclose(np.stack([c.P for c in cams.values()]), ep.projections, atol=1e-9)
    scene = Scene(
        load_volume(st, row["subject"], row["import_key"]), cams, sim.spectrum(), sim.cannula, step_mm=sim.step_mm
    )
    for t in (0, ep.steps // 2, ep.steps - 1):
        frames = scene.render(ep.poses[t])
        again = np.stack([np.clip(np.rint(frames[v] * IMAGE_SCALE), 0, 65535) for v in ep.views])
        assert np.array_equal(again, ep._images[t])
    # the cannula is in the images: the last frame differs from the anatomy where the shaft projects
    tip_uv = ep.project(ep.poses[-1, :3, 3][None] - 15.0 * ep.poses[-1, :3, 2])
    ap = scene.anatomy("ap")
    u, v = np.rint(tip_uv[0, 0]).astype(int)
    assert ep.images_at(ep.steps - 1)[0, v, u] > ap[v, u] + 0.3


def test_reading_api_windows_and_errors(tiny_store):
    eps = Episodes(tiny_store, split="train")
    assert len(eps) > 0 and all(eps.rows[i]["split"] == "train" for i in eps.ids)
    ep = eps.open(eps.ids[0])
    acts, mask = ep.window(ep.steps - 5, 20)
    assert acts.shape == (20, 11) and mask.sum() == 5 and np.all(acts[5:] == 0)
    assert np.array_equal(acts[:5], ep.actions[-5:])
    s = eps.sample(np.random.default_rng(1), 20)
    assert s.images.shape == (4, ep._images.shape[2], ep._images.shape[3]) and s.images.dtype == np.float32
    assert np.allclose(s.images, eps.open(s.episode).images_at(s.t))
    with pytest.raises(KeyError, match="episode id"):
        open_episode(tiny_store, "nobody/L1/left/0")
    with pytest.raises(IndexError):
        ep.images_at(ep.steps)


def test_episodes_are_deterministic_from_an_empty_store(tiny_store, tmp_path):
    m = write_manifest(tmp_path / "m.csv", TINY[:1])
    res = build(str(m), str(TINY_PIPELINE), str(tmp_path / "s"), workers=1)
    assert res.ok, res.record
    a, b = Store(tiny_store), Store(tmp_path / "s")
    built = res.record["stages"]["episodes"]["built"]
    assert len(built) >= 2
    for e in built:
        assert a.read_meta("episodes", e["key"])["digest"] == b.read_meta("episodes", e["key"])["digest"]


def test_adding_a_subject_builds_only_its_episodes_and_keeps_every_split(tiny_store, tmp_path):
    store = tmp_path / "s"
    shutil.copytree(tiny_store, store)
    before = {r["subject"]: r["split"] for r in Store(store).read_table("splits").to_pylist()}
    rows = TINY + [{"subject": "tiny-03", "ct": "phantom:seed=13,levels=L2,inplane=1.2,slice=2.5", "dataset": "tiny"}]
    res = build(str(write_manifest(tmp_path / "m.csv", rows)), str(TINY_PIPELINE), str(store), workers=1)
    assert res.ok, res.record
    built = res.record["stages"]["episodes"]["built"]
    assert built and {e["subject"] for e in built} == {"tiny-03"}
    after = {r["subject"]: r["split"] for r in Store(store).read_table("splits").to_pylist()}
    assert {k: after[k] for k in before} == before and "tiny-03" in after
    ep_splits = {r["episode"]: r["split"] for r in Store(store).read_table("episodes").to_pylist()}
    assert all(s == after[e.split("/")[0]] for e, s in ep_splits.items())
    subj = {r["subject"]: r["split"] for r in Store(store).read_table("subjects").to_pylist()}
    assert subj == after


def test_split_assignment_is_a_stable_hash_with_the_requested_shares():
    p = SplitParams()
    ids = [f"s{i:04d}" for i in range(3000)]
    got = [split_of(i, p) for i in ids]
    assert got == [split_of(i, p) for i in reversed(ids)][::-1]  # order and company do not matter
    shares = {k: got.count(k) / len(got) for k in ("train", "val", "test")}
    assert abs(shares["train"] - 0.7) < 0.03 and abs(shares["val"] - 0.2) < 0.03 and abs(shares["test"] - 0.1) < 0.02
    other = [split_of(i, SplitParams(salt="other")) for i in ids]
    assert sum(a != b for a, b in zip(got, other)) > 1000  # the salt reshuffles


def test_small_cohorts_leave_no_split_empty():
    """Hashing puts demo-01 and demo-03 in val (draws 0.757, 0.742) and demo-02 in train (0.189):
    the draw nearest test's interval [0.9, 1) moves there. A cohort that hashing fills is left as it is."""
    p = SplitParams()
    assert [split_of(s, p) for s in ("demo-01", "demo-02", "demo-03")] == ["val", "train", "val"]
    assert split_all(["demo-01", "demo-02", "demo-03"], p) == {"demo-01": "test", "demo-02": "train", "demo-03": "val"}
    assert split_all(["demo-01", "demo-03"], p) == {"demo-01": "val", "demo-03": "val"}  # under 3: hashed only
    no_test = SplitParams(train=0.8, val=0.2, test=0.0)
    assert set(split_all(["demo-01", "demo-02", "demo-03"], no_test).values()) == {"train", "val"}
    ids = [f"s{i:03d}" for i in range(60)]
    assert split_all(ids, p) == {i: split_of(i, p) for i in ids}
    for n in range(3, 12):  # any small cohort: every split filled
        assert set(split_all([f"x{i}" for i in range(n)], p).values()) == {"train", "val", "test"}, n


def test_a_subject_whose_import_failed_gets_no_split(tiny_store, tmp_path):
    store = tmp_path / "s"
    shutil.copytree(tiny_store, store)
    rows = TINY + [{"subject": "broken", "ct": str(tmp_path / "none.nii.gz"), "seg": str(tmp_path / "none.nii.gz")}]
    res = build(str(write_manifest(tmp_path / "m.csv", rows)), str(TINY_PIPELINE), str(store), workers=1)
    assert not res.ok
    splits = Store(store).read_table("splits").to_pylist()
    assert {r["subject"] for r in splits} == {r["subject"] for r in TINY}


def test_subjects_tagged_hold_out_are_test_whatever_their_draw():
    """A real CT (tag ``real``) among phantoms: test, with all its episodes, by subject or by episode;
    the others keep their hashed splits. Counted here by hand from the tags."""
    from xspine_data.stages.splits import assign, tag_set

    assert tag_set("real; fracture,  L1") == {"real", "fracture", "L1"} and tag_set(None) == set()
    ids = [f"s{i:02d}" for i in range(30)]
    p = SplitParams(hold_out=("real",))
    real = [i for i in ids if split_of(i, p) == "train"][:2]  # two that hashing alone would train on

    def tables():
        subjects = [
            {"subject": i, "dataset": "d", "tags": "real" if i in real else "fracture", "split": ""} for i in ids
        ]
        episodes = [
            {"subject": i, "dataset": "d", "episode": f"{i}/L1/left/{k}", "split": ""} for i in ids for k in (0, 1)
        ]
        return {"subjects": subjects, "episodes": episodes}

    t = tables()
    rows = assign(t, [(i, "d") for i in ids], p)
    split = {r["subject"]: r["split"] for r in rows}
    assert all(split[i] == "test" for i in real) and {r["subject"] for r in rows if r["held_out"]} == set(real)
    assert all(split[i] == split_of(i, p) for i in ids if i not in real)  # nobody else moves
    assert all(e["split"] == split[e["subject"]] for e in t["episodes"])
    t = tables()
    rows = assign(t, [(i, "d") for i in ids], SplitParams(hold_out=("real",), by="episode"))
    assert all(e["split"] == "test" for e in t["episodes"] if e["subject"] in real)
    assert any(e["split"] == "train" for e in t["episodes"])
    from xspine_data.errors import ConfigError

    with pytest.raises(ConfigError, match="hold_out"):
        SplitParams(hold_out="real")  # a bare string, not a list


def test_a_pipeline_holds_out_the_tagged_subjects(tiny_store, tmp_path):
    """``[splits] hold_out = ["fracture"]`` on the tiny store (tiny-02 is tagged fracture): only the
    splits are written again, tiny-02 and its episodes are test, and the table says why."""
    from helpers import TINY_MANIFEST

    store = tmp_path / "s"
    shutil.copytree(tiny_store, store)
    pipeline = tmp_path / "p.toml"
    pipeline.write_text(TINY_PIPELINE.read_text() + '[splits]\nhold_out = ["fracture"]\n')
    res = build(str(TINY_MANIFEST), str(pipeline), str(store), workers=1)
    assert res.ok and not any(res.record["stages"][s]["built"] for s in ("import", "plan", "episodes"))
    splits = {r["subject"]: r for r in Store(store).read_table("splits").to_pylist()}
    assert splits["tiny-02"]["split"] == "test" and splits["tiny-02"]["held_out"]
    assert not splits["tiny-01"]["held_out"]
    episodes = Store(store).read_table("episodes").to_pylist()
    assert {e["split"] for e in episodes if e["subject"] == "tiny-02"} == {"test"}
