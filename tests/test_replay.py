"""safer_lit.replay: ring buffer, done = terminated only, seeded sampling, checkpoints."""

import io

import numpy as np
import pytest
import torch

from safer_lit.replay import FIELDS, ReplayBuffer


def transition(i, obs_dim=3, act_dim=2):
    """Transition number i, with every field recognisable from i."""
    return dict(obs=np.full(obs_dim, i, float), act=np.full(act_dim, -i, float),
                reward=float(i), cost=float(i % 2), obs_next=np.full(obs_dim, i + 0.5),
                terminated=False)


def filled(n, capacity, seed=0):
    buf = ReplayBuffer(3, 2, capacity, seed=seed)
    for i in range(n):
        buf.add(**transition(i))
    return buf


def test_stores_fields_with_shapes_and_dtype():
    buf = filled(4, capacity=10)
    data = buf.contents()
    assert set(data) == set(FIELDS) and len(buf) == 4
    assert data["obs"].shape == (4, 3) and data["act"].shape == (4, 2)
    assert data["reward"].shape == (4,) and data["obs"].dtype == np.float32
    np.testing.assert_array_equal(data["reward"], [0, 1, 2, 3])
    np.testing.assert_array_equal(data["obs_next"][2], [2.5, 2.5, 2.5])
    np.testing.assert_array_equal(data["cost"], [0, 1, 0, 1])


def test_wrap_around_overwrites_the_oldest():
    buf = filled(7, capacity=5)
    assert len(buf) == 5 and buf.ptr == 2
    np.testing.assert_array_equal(buf.contents()["reward"], [2, 3, 4, 5, 6])  # oldest first
    np.testing.assert_array_equal(buf._data["reward"], [5, 6, 2, 3, 4])        # ring slots


def test_batch_add_across_the_boundary_equals_single_adds():
    single = filled(7, capacity=5)
    batch = ReplayBuffer(3, 2, 5)
    items = [transition(i) for i in range(7)]
    stack = lambda k: np.stack([np.asarray(t[k], float) for t in items])  # noqa: E731
    batch.add(**{k: stack(k) for k in ("obs", "act", "reward", "cost", "obs_next", "terminated")})
    assert batch.ptr == single.ptr and batch.size == single.size
    for k in FIELDS:
        np.testing.assert_array_equal(batch._data[k], single._data[k])


def test_truncation_is_not_done_termination_is():
    buf = ReplayBuffer(3, 2, 10)
    base = transition(0)
    base.pop("terminated")
    buf.add(**base, terminated=False, truncated=True)   # time limit: bootstrap
    buf.add(**base, terminated=True, truncated=False)   # real end: no bootstrap
    buf.add(**base, terminated=True, truncated=True)
    buf.add(**base, terminated=False)
    np.testing.assert_array_equal(buf.contents()["done"], [0, 1, 1, 0])


def test_seeded_sampling_is_reproducible_and_uses_only_filled_slots():
    a, b, c = filled(6, 100, seed=3), filled(6, 100, seed=3), filled(6, 100, seed=4)
    sa, sb, sc = a.sample(64), b.sample(64), c.sample(64)
    for k in FIELDS:
        np.testing.assert_array_equal(sa[k], sb[k])
    assert not np.array_equal(sa["reward"], sc["reward"])
    assert set(sa["reward"]) <= set(range(6))
    assert sa["obs"].shape == (64, 3) and sa["done"].shape == (64,)
    # rows stay aligned: each sampled row is one transition
    np.testing.assert_array_equal(sa["obs"][:, 0], sa["reward"])
    np.testing.assert_array_equal(sa["act"][:, 0], -sa["reward"])


def to_tensors(state):
    return {k: torch.from_numpy(v) if isinstance(v, np.ndarray) else v for k, v in state.items()}


@pytest.mark.parametrize("n", [3, 8])   # partly filled, and wrapped around
def test_state_dict_round_trip_through_torch_weights_only(n):
    buf = filled(n, capacity=5, seed=7)
    buf.sample(10)                                           # advance the RNG
    blob = io.BytesIO()
    torch.save(to_tensors(buf.state_dict()), blob)
    blob.seek(0)
    state = torch.load(blob, weights_only=True)
    restored = ReplayBuffer(3, 2, 5, seed=999)
    restored.load_state_dict(state)
    assert (restored.ptr, restored.size) == (buf.ptr, buf.size)
    for k in FIELDS:
        np.testing.assert_array_equal(restored.contents()[k], buf.contents()[k])
    # sampling continues the same stream, and new data goes to the same slot
    original, reloaded = buf.sample(16), restored.sample(16)
    for k in FIELDS:
        np.testing.assert_array_equal(reloaded[k], original[k])
    buf.add(**transition(100))
    restored.add(**transition(100))
    for k in FIELDS:
        np.testing.assert_array_equal(restored._data[k], buf._data[k])


def test_state_dict_is_plain_numpy_and_ints():
    state = filled(3, 5).state_dict()
    for k, v in state.items():
        assert isinstance(v, (np.ndarray, int)), k
    assert state["obs"].shape == (3, 3)


def test_load_rejects_a_buffer_of_another_shape():
    state = filled(3, 5).state_dict()
    with pytest.raises(ValueError, match="capacity"):
        ReplayBuffer(3, 2, 6).load_state_dict(state)
    with pytest.raises(ValueError, match="obs_dim"):
        ReplayBuffer(4, 2, 5).load_state_dict(state)


@pytest.mark.parametrize("change", [
    {"obs": np.zeros(4)}, {"act": np.zeros(3)}, {"reward": np.zeros(2)},
    {"obs": np.array([0.0, np.nan, 0.0])}, {"terminated": 0.5},
])
def test_add_rejects_bad_transitions(change):
    buf = ReplayBuffer(3, 2, 5)
    with pytest.raises(ValueError):
        buf.add(**{**transition(0), **change})


def test_bad_construction_and_empty_sample():
    with pytest.raises(ValueError):
        ReplayBuffer(3, 2, 0)
    with pytest.raises(ValueError):
        ReplayBuffer(3, 2, 5, seed=-1)
    with pytest.raises(ValueError, match="empty"):
        ReplayBuffer(3, 2, 5).sample(4)
    with pytest.raises(ValueError):
        filled(2, 5).sample(0)
