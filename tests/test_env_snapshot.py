"""ChunkVecEnv.get_state / set_state: a snapshot taken mid-episode, sent through the checkpoint
conversion (state_to_tensors -> torch.save -> torch.load(weights_only=True) -> state_from_tensors)
and restored into a freshly built env, must reproduce every later ChunkStep field bit for bit,
across episode ends, auto-resets and a final reset(None)."""

from __future__ import annotations

import io
from dataclasses import replace

import numpy as np
import pytest
import torch

from bench.suite import ChunkStep, ChunkVecEnv, GymChunkVecEnv, ObsHistory, state_from_tensors, state_to_tensors
from suites.toy import ToySuite
from tests.test_suites_real import _suite as _real_suite

FIELDS = ("obs", "reward", "terminated", "truncated", "final_obs", "success", "steps")


def roundtrip(state: dict) -> dict:
    """The checkpoint path a trial takes: tensors, torch.save, weights-only load, numpy again."""
    buf = io.BytesIO()
    torch.save(state_to_tensors(state), buf)
    buf.seek(0)
    return state_from_tensors(torch.load(buf, weights_only=True))


def random_chunks(env: ChunkVecEnv, rng: np.random.Generator) -> np.ndarray:
    """(n_envs, act_steps, act_dim) uniform in [-1, 1], the action units of every suite here."""
    return rng.uniform(-1, 1, (env.num_envs, env.spec.act_steps, env.spec.act_dim))


def replay(env: ChunkVecEnv, chunks: list[np.ndarray]) -> list[ChunkStep | np.ndarray]:
    """Step every chunk, then draw fresh initial states with reset(None)."""
    return [env.step_chunk(a) for a in chunks] + [env.reset(None)]


def differences(a: list, b: list) -> list[tuple[int, str]]:
    """(chunk index, field) of every output that is not bitwise equal."""
    out = []
    for k, (x, y) in enumerate(zip(a, b, strict=True)):
        if isinstance(x, np.ndarray):
            out += [] if np.array_equal(x, y) else [(k, "reset(None)")]
        else:
            out += [(k, f) for f in FIELDS
                    if getattr(x, f).dtype != getattr(y, f).dtype or not np.array_equal(getattr(x, f), getattr(y, f))]
    return out


def check_restore(make, n_before: int, n_after: int, seed: int = 0) -> dict:
    """A steps n_before chunks and is snapshotted; A and a restored fresh B then step the same
    n_after chunks. The snapshot is converted only after A went on (so get_state must copy).
    -> the restored snapshot, for further checks."""
    rng = np.random.default_rng(seed)
    a = make()
    try:
        a.reset(None)
        for _ in range(n_before):
            a.step_chunk(random_chunks(a, rng))
        state = a.get_state()
        assert state is not None
        chunks = [random_chunks(a, rng) for _ in range(n_after)]
        out_a = replay(a, chunks)
    finally:
        a.close()
    ended = sum(int((r.terminated | r.truncated).sum()) for r in out_a[:-1])
    assert ended >= 1, "the replayed window should cross an episode end and its auto-reset"
    restored = roundtrip(state)
    b = make()
    try:
        b.set_state(restored)
        assert differences(out_a, replay(b, chunks)) == []
    finally:
        b.close()
    c = make()  # the same env without set_state: the check above could fail
    try:
        c.reset(None)
        assert differences(out_a, replay(c, chunks)) != []
    finally:
        c.close()
    return restored


def test_state_tensor_roundtrip_keeps_plain_data():
    gen = np.random.default_rng(12345)
    gen.random(3)
    state = {"rng": gen.bit_generator.state, "mt": np.random.MT19937(3).state, "none": None, "s": "x",
             "flag": True, "i": 2**70 + 1, "f": float("nan"), "tup": (1, np.arange(3)), "lst": [np.float32(1.5)],
             "a0": np.array(7, dtype=np.int32), "nested": {"b": np.ones((2, 3), dtype=bool),
                                                          "u": np.arange(4, dtype=np.uint8)}}
    back = roundtrip(state)
    assert back["rng"] == gen.bit_generator.state  # 128-bit Python ints survive
    assert back["rng"]["state"]["state"] > 2**64 and isinstance(back["rng"]["state"]["state"], int)
    assert np.array_equal(back["mt"]["state"]["key"], state["mt"]["state"]["key"])
    assert back["mt"]["state"]["key"].dtype == np.uint32
    assert back["none"] is None and back["s"] == "x" and back["flag"] is True and back["i"] == 2**70 + 1
    assert np.isnan(back["f"]) and isinstance(back["tup"], tuple) and back["tup"][0] == 1
    assert np.array_equal(back["tup"][1], np.arange(3)) and back["lst"][0].dtype == np.float32
    assert back["a0"].shape == () and back["a0"].dtype == np.int32 and back["a0"] == 7
    assert back["nested"]["b"].dtype == bool and back["nested"]["u"].dtype == np.uint8
    restored = np.random.default_rng()
    restored.bit_generator.state = back["rng"]
    assert np.array_equal(restored.random(4), gen.random(4))


@pytest.mark.parametrize("task,n_before,n_after", [("bandit", 2, 3), ("reach", 3, 12)])
def test_toy_snapshot_restores_bitwise(task, n_before, n_after):
    suite = ToySuite()
    state = check_restore(lambda: suite.make_env(task, 3, seed=4), n_before, n_after)
    assert set(state) == {"obs", "t", "rng"}


def test_obs_history_snapshot_restores_bitwise():
    suite = ToySuite()
    spec = replace(suite.spec("reach"), cond_steps=3)
    state = check_restore(lambda: ObsHistory(suite.make_env("reach", 3, seed=5), spec), 4, 12)
    assert state["hist"].shape == (3, 3, spec.obs_dim)
    env = ObsHistory(suite.make_env("reach", 3, seed=5), spec)  # the history itself is restored
    env.set_state(state)
    assert np.array_equal(env.hist, state["hist"])


def test_envs_without_snapshot_hooks_say_so():
    spec = ToySuite().spec("reach")
    env = GymChunkVecEnv([], spec, 0, reset_to=lambda e, s: None)
    assert env.get_state() is None
    assert ObsHistory(env, replace(spec, cond_steps=2)).get_state() is None
    with pytest.raises(NotImplementedError):
        env.set_state({"envs": []})


class _Node:
    """A small object graph: a view into a 'simulator' buffer, a Generator, a numpy scalar, a child."""

    def __init__(self, buffer: np.ndarray, child: _Node | None = None):
        self.view, self.own = buffer[1:3], np.zeros(2)
        self.rng, self.count, self.scale = np.random.default_rng(0), 0, np.float32(1.0)
        self.cache: dict = {}
        self.child, self.fn = child, (lambda: None)


def test_object_state_roundtrip_keeps_views_and_types():
    from bench.snapshot import object_state, restore_object

    buf_a, buf_b = np.arange(4.0), np.zeros(4)
    a, b = _Node(buf_a, _Node(np.ones(3))), _Node(buf_b, _Node(np.ones(3)))
    a.own[:] = 5.0
    a.rng.random(2)
    a.count, a.scale, a.cache["x"], a.child.count = 3, np.float32(2.5), np.ones(2), 7
    a.extra = (1, "s")  # created after construction
    restore_object(b, roundtrip(object_state(a, include=(__name__,))))
    assert b.view.base is not None and np.array_equal(buf_b[1:3], [1.0, 2.0])  # written through the view
    assert np.array_equal(b.own, [5.0, 5.0]) and b.rng.random() == a.rng.random()
    assert b.count == 3 and type(b.scale) is np.float32 and b.scale == 2.5 and b.child.count == 7
    assert np.array_equal(b.cache["x"], np.ones(2)) and b.extra == (1, "s")




# (suite, task, chunks before the snapshot, chunks after it): the window after it crosses an episode
# end (hopper falls under random actions; Meta-World truncates at 500 steps, Lift at 100).
REAL = [("gym", "hopper", 5, 40), ("metaworld", "reach-v3", 122, 8), ("robosuite", "Lift", 21, 8)]


@pytest.mark.slow
@pytest.mark.parametrize("name,task,n_before,n_after", REAL)
def test_real_suite_snapshot_restores_bitwise(name, task, n_before, n_after):
    suite = _real_suite(name)
    state = check_restore(lambda: suite.make_env(task, 2, seed=3), n_before, n_after)
    assert len(state["envs"]) == 2 and state["t"].shape == (2,)
    assert "mj" in state["envs"][0]  # the MuJoCo state travels as arrays


@pytest.mark.slow
@pytest.mark.parametrize("name,task", [(name, task) for name, task, _, _ in REAL])
def test_real_suite_snapshot_of_envs_never_reset(name, task):
    """A trial checkpointed at its first evaluation snapshots training envs that group methods have
    not reset yet; the resumed envs must then reset to given states and step as the originals do."""
    suite = _real_suite(name)
    rng = np.random.default_rng(0)
    a = suite.make_env(task, 2, seed=3)
    b = suite.make_env(task, 2, seed=3)
    try:
        state = a.get_state()
        chunks = [random_chunks(a, rng) for _ in range(4)]
        ids = np.array([7, 7])
        out_a = [a.reset(ids)] + replay(a, chunks)
        b.set_state(roundtrip(state))
        assert differences(out_a, [b.reset(ids)] + replay(b, chunks)) == []
    finally:
        a.close()
        b.close()
