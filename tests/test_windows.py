"""Training windows: which (episode, step) a window draws with ``[train] phase_weights``, checked
against the share computed from the episodes' own phase counts, and that a dataset reads each
episode's metadata once however many windows it draws from it."""

import numpy as np
import pytest

from xspine_data.dataset import Episodes
from xspine_data.errors import ConfigError
from xspine_model.config import TrainConfig
from xspine_model.datasets import windows
from xspine_model.datasets.windows import ChunkDataset, Stats

STATS = Stats(tuple([0.0] * 11), tuple([1.0] * 11), 0.0, 1.0)
N = 800


def _windows(store, weights, samples=N):
    return ChunkDataset(str(store), "train", ("ap",), 5, STATS, samples, 0, phase_weights=weights)


def _phases(ds, n):
    return np.array([int(ds.open(e).phase[t]) for e, t in map(ds.draw, range(n))])


def test_equal_phase_weights_draw_exactly_what_no_weights_draw(tiny_store):
    plain, equal = _windows(tiny_store, None), _windows(tiny_store, (2.0, 2.0, 2.0))
    assert [plain.draw(k) for k in range(N)] == [equal.draw(k) for k in range(N)]


def test_phase_weights_draw_each_phase_as_often_as_its_weight_says(tiny_store):
    """An episode is drawn uniformly, then a step with probability w[phase] / sum over its steps: the
    expected share of each phase is the mean over episodes of w * counts / (w . counts)."""
    eps = Episodes(str(tiny_store), split="train")
    w = np.array([1.0, 3.0, 1.0])
    expected = np.zeros(3)
    for eid in eps.ids:
        counts = np.bincount(eps.open(eid).phase, minlength=3)
        expected += w * counts / (w * counts).sum()
    expected /= len(eps.ids)
    got = np.bincount(_phases(_windows(tiny_store, tuple(w)), N), minlength=3) / N
    uniform = np.bincount(_phases(_windows(tiny_store, None), N), minlength=3) / N
    se = np.sqrt(expected * (1 - expected) / N)
    assert np.all(np.abs(got - expected) < 4 * se), (got, expected)
    assert got[1] > uniform[1] + 4 * se[1]  # orientation drawn more often than without weights
    assert set(_phases(_windows(tiny_store, (0.0, 1.0, 0.0)), 100)) == {1}


@pytest.mark.parametrize("bad", [(1.0, 1.0), (1.0, -1.0, 1.0), (0.0, 0.0, 0.0), (1.0, float("nan"), 1.0), (True, 1, 1)])
def test_bad_phase_weights_are_refused(bad):
    with pytest.raises(ConfigError, match="phase_weights"):
        TrainConfig(phase_weights=bad)


def test_a_dataset_reads_each_episode_once(tiny_store, monkeypatch):
    """Every window of an episode after its first reuses the opened episode (its zarr group, actions
    and matrices), up to ``KEEP_OPEN`` episodes; with room for one, windows reopen them."""
    from xspine_data.store import Store

    opened = []
    real = Store.open_object

    def spy(self, stage, key):
        opened.append(key)
        return real(self, stage, key)

    monkeypatch.setattr(Store, "open_object", spy)
    for keep in (windows.KEEP_OPEN, 1):
        monkeypatch.setattr(windows, "KEEP_OPEN", keep)
        opened.clear()
        ds = _windows(tiny_store, None, samples=60)
        drawn = {ds.draw(k)[0] for k in range(60)}
        first = [ds[k]["actions"] for k in range(60)]
        again = [ds[k]["actions"] for k in range(60)]
        assert all(np.array_equal(a, b) for a, b in zip(first, again, strict=True))
        if keep > 1:
            assert len(drawn) > 1 and len(opened) == 1 + len(drawn)  # the constructor's first episode, then each once
        else:
            assert len(opened) > 1 + len(drawn)


def test_past_the_episodes_end_a_window_holds_the_stop_as_real_steps(tiny_store):
    """The last window of an episode: its real actions, then the episode's final stop (no motion,
    the insertion phase) repeated to the chunk's end, every step real; a window inside the
    episode is as the store holds it."""
    ds = ChunkDataset(str(tiny_store), "train", ("ap",), 8, STATS, 4, 0)
    eid = ds.ids[0]
    ep = ds.open(eid)
    t = ep.steps - 3
    item = ds.item(eid, t)
    acts, mask = item["actions"].numpy(), item["mask"].numpy()
    assert mask.all() and acts.shape == (8, 11)
    np.testing.assert_allclose(acts[:3], ep.actions[t:], atol=1e-6)  # float32, as normalised
    stop = ep.actions[-1]
    assert np.all(stop[0:7] == 0) and stop[9] == 1.0  # the episode ends in a stop, inserting
    np.testing.assert_allclose(acts[3:], np.repeat(stop[None], 5, axis=0), atol=1e-6)
    inside = ds.item(eid, 2)
    np.testing.assert_allclose(inside["actions"].numpy(), ep.actions[2:10], atol=1e-6)
    assert inside["mask"].numpy().all()
    # a window with no real step (never drawn) and a full one are left as they are
    none = (np.zeros((4, 11)), np.zeros(4, bool))
    assert windows.held(*none)[1].sum() == 0
