"""The compact margin buffers sample what the standard ones sample, from about half the memory."""

import pickle
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from sb3_hjsafe.hj import compact_buffers
from sb3_hjsafe.hj.buffers import MarginDictReplayBuffer, MarginReplayBuffer, MarginReplayBufferSamples
from sb3_hjsafe.hj.compact_buffers import (
    CompactMarginDictReplayBuffer,
    CompactMarginReplayBuffer,
    check_buffer_memory,
    transition_nbytes,
)

N_ENVS = 2
#: 13 rows of 2 envs: a stream of 60 steps wraps around 4 times.
BUFFER_SIZE = 26
IMAGE = spaces.Box(0, 255, (3, 8, 8), np.uint8)
PROPRIO = spaces.Box(-1, 1, (4,), np.float32)
DICT = spaces.Dict({"image": IMAGE, "proprio": PROPRIO})
DISCRETE_ACTION = spaces.Discrete(3)
BOX_ACTION = spaces.Box(-1, 1, (2,), np.float32)

SPACES = {
    "image-discrete": (IMAGE, DISCRETE_ACTION),
    "image-box": (IMAGE, BOX_ACTION),
    "discrete-obs": (spaces.Discrete(5), BOX_ACTION),
    "dict-discrete": (DICT, DISCRETE_ACTION),
    "dict-box": (DICT, BOX_ACTION),
}


class Step(NamedTuple):
    obs: Any
    next_obs: Any
    action: np.ndarray
    reward: np.ndarray
    done: np.ndarray
    infos: list[dict[str, Any]]
    margins: np.ndarray
    next_margins: np.ndarray


def random_obs(space: spaces.Space, rng: np.random.Generator) -> Any:
    if isinstance(space, spaces.Dict):
        return {key: random_obs(subspace, rng) for key, subspace in space.spaces.items()}
    if isinstance(space, spaces.Discrete):
        return np.int64(rng.integers(space.n))
    if space.dtype == np.uint8:
        return rng.integers(0, 256, space.shape, dtype=np.uint8)
    return rng.standard_normal(space.shape).astype(space.dtype)


def stack(observations: list[Any]) -> Any:
    if isinstance(observations[0], dict):
        return {key: np.stack([obs[key] for obs in observations]) for key in observations[0]}
    return np.stack(observations)


def stream(observation_space: spaces.Space, action_space: spaces.Space, n_steps: int, seed=0, max_length=5):
    """Consecutive steps of N_ENVS envs, as SB3's off-policy algorithms add them: an episode of 1 to ``max_length``
    steps ends by termination or truncation (``TimeLimit.truncated``), its next obs is the terminal observation, and
    the next step starts from a reset observation."""
    rng = np.random.default_rng(seed)
    current = [random_obs(observation_space, rng) for _ in range(N_ENVS)]
    left = rng.integers(1, max_length + 1, N_ENVS)
    steps = []
    for _ in range(n_steps):
        next_obs, done, infos, following = [], [], [], []
        for env_index in range(N_ENVS):
            observation = random_obs(observation_space, rng)
            left[env_index] -= 1
            ended = left[env_index] == 0
            next_obs.append(observation)
            done.append(ended)
            if ended:
                info: dict[str, Any] = {"terminal_observation": observation}
                if rng.random() < 0.5:
                    info["TimeLimit.truncated"] = True
                infos.append(info)
                following.append(random_obs(observation_space, rng))  # the reset observation
                left[env_index] = rng.integers(1, max_length + 1)
            else:
                infos.append({})
                following.append(observation)
        if isinstance(action_space, spaces.Discrete):
            action = rng.integers(action_space.n, size=N_ENVS)
        else:
            action = rng.uniform(-1, 1, (N_ENVS, *action_space.shape)).astype(np.float32)
        margins, next_margins = rng.standard_normal((2, N_ENVS)).astype(np.float32)
        reward = rng.standard_normal(N_ENVS).astype(np.float32)
        done_row = np.array(done)
        steps.append(Step(stack(current), stack(next_obs), action, reward, done_row, infos, margins, next_margins))
        current = following
    return steps


def make_buffers(observation_space: spaces.Space, action_space: spaces.Space, buffer_size: int = BUFFER_SIZE):
    is_dict = isinstance(observation_space, spaces.Dict)
    standard_class = MarginDictReplayBuffer if is_dict else MarginReplayBuffer
    compact_class = CompactMarginDictReplayBuffer if is_dict else CompactMarginReplayBuffer
    args = (buffer_size, observation_space, action_space)
    return standard_class(*args, device="cpu", n_envs=N_ENVS), compact_class(*args, device="cpu", n_envs=N_ENVS)


def add(buffers, steps: list[Step]) -> None:
    for step in steps:
        for buffer in buffers:
            buffer.add(*step[:6], margins=step.margins, next_margins=step.next_margins)


def assert_equal_tensors(a: Any, b: Any, field: str) -> None:
    if isinstance(a, dict):
        assert a.keys() == b.keys(), field
        for key in a:
            assert_equal_tensors(a[key], b[key], f"{field}[{key!r}]")
    elif a is None:
        assert b is None, field
    else:
        assert a.dtype == b.dtype and a.shape == b.shape, field
        assert th.equal(a, b), field


def assert_same_samples(standard, compact, seeds=range(12), batch_size: int = 32) -> None:
    for seed in seeds:
        np.random.seed(seed)
        expected = standard.sample(batch_size)
        np.random.seed(seed)
        sampled = compact.sample(batch_size)
        for field in MarginReplayBufferSamples._fields:
            assert_equal_tensors(getattr(expected, field), getattr(sampled, field), f"seed {seed}: {field}")


@pytest.mark.parametrize("name", SPACES)
def test_samples_equal_the_standard_buffer(name):
    observation_space, action_space = SPACES[name]
    standard, compact = make_buffers(observation_space, action_space)
    steps = stream(observation_space, action_space, 60)
    done = 0
    for start, stop in [(0, 1), (1, 6), (6, 13), (13, 14), (14, 31), (31, 60)]:  # not full, just full, wrapped
        add([standard, compact], steps[start:stop])
        assert_same_samples(standard, compact)
        done += int(standard.dones.sum())
    # the stream holds what the compact buffer must get right: episode ends of both kinds
    assert done > 0 and standard.timeouts.sum() > 0 and (standard.dones - standard.timeouts).sum() > 0


@pytest.mark.parametrize("name", ["image-discrete", "dict-box"])
def test_extend_equals_adds(name):
    observation_space, action_space = SPACES[name]
    standard, compact = make_buffers(observation_space, action_space)
    steps = stream(observation_space, action_space, 40, seed=1)
    add([standard], steps)
    # SB3's extend zips its arguments: a list of dict observations, as zip() would iterate the keys of a dict
    keep_lists = {5} | ({0, 1} if isinstance(observation_space, spaces.Dict) else set())
    batch = [[step[field] for step in steps] for field in range(8)]
    batch = [values if field in keep_lists else np.stack(values) for field, values in enumerate(batch)]
    compact.extend(*batch[:6], margins=batch[6], next_margins=batch[7])
    assert_same_samples(standard, compact)


def next_obs_nbytes(buffer) -> int:
    if isinstance(buffer.next_observations, dict):
        return sum(array.nbytes for array in buffer.next_observations.values())
    return buffer.next_observations.nbytes


def obs_nbytes(buffer) -> int:
    if isinstance(buffer.observations, dict):
        return sum(array.nbytes for array in buffer.observations.values())
    return buffer.observations.nbytes


@pytest.mark.parametrize("name", ["image-discrete", "dict-box"])
def test_memory_is_about_half(name):
    observation_space, action_space = SPACES[name]
    standard, compact = make_buffers(observation_space, action_space, buffer_size=400)
    add([standard, compact], stream(observation_space, action_space, 300, max_length=40))
    assert next_obs_nbytes(compact) == 0  # an empty array (a dict of them), not one SB3 allocated
    compact_nbytes = obs_nbytes(compact) + compact.next_observation_nbytes()
    ratio = compact_nbytes / (obs_nbytes(standard) + next_obs_nbytes(standard))
    # one observation per stored episode end (about 1 in 20 here) and the pending one of each env
    assert 0.5 < ratio < 0.56, ratio


def test_side_store_holds_the_episode_ends_stored():
    standard, compact = make_buffers(IMAGE, DISCRETE_ACTION)
    steps = stream(IMAGE, DISCRETE_ACTION, 60, max_length=3)
    for count, step in enumerate(steps, start=1):
        add([standard, compact], [step])
        stored = compact.buffer_size if compact.full else compact.pos
        ends = {(index, env) for index, env in zip(*np.nonzero(compact.dones[:stored]), strict=True)}
        assert set(compact.side_store_keys) == ends, count
    assert compact.full and len(compact.side_store_keys) <= compact.buffer_size * N_ENVS
    assert sum(step.done.sum() for step in steps) > len(compact.side_store_keys)  # wrapping dropped entries


@pytest.mark.parametrize("name", ["image-box", "dict-discrete"])
def test_non_consecutive_add_is_refused(name):
    observation_space, action_space = SPACES[name]
    _, compact = make_buffers(observation_space, action_space)
    first, second = stream(observation_space, action_space, 2, seed=2, max_length=10)
    assert not first.done.any()  # so that both envs must go on from their next obs
    compact.add(*first[:6], margins=first.margins, next_margins=first.next_margins)
    obs = stack([random_obs(observation_space, np.random.default_rng(9)) for _ in range(N_ENVS)])
    if isinstance(obs, dict):
        mixed = {key: np.stack([second.obs[key][0], obs[key][1]]) for key in obs}
    else:
        mixed = np.stack([second.obs[0], obs[1]])
    with pytest.raises(ValueError, match=r"obs of env 1 is not the next_obs .* consecutive transitions of each env"):
        compact.add(mixed, *second[1:6], margins=second.margins, next_margins=second.next_margins)
    assert compact.pos == 1  # nothing was stored
    compact.add(*second[:6], margins=second.margins, next_margins=second.next_margins)
    assert compact.pos == 2


def test_detach_last_transitions_lets_the_envs_restart():
    standard, compact = make_buffers(DICT, BOX_ACTION)
    before, after = stream(DICT, BOX_ACTION, 17, seed=2, max_length=8), stream(DICT, BOX_ACTION, 30, seed=3)
    add([standard, compact], before)
    with pytest.raises(ValueError, match="detach_last_transitions"):
        add([compact], after[:1])
    compact.detach_last_transitions()
    add([standard, compact], after[:1])
    assert_same_samples(standard, compact)  # the detached next obs is read from the side store
    add([standard, compact], after[1:])
    assert_same_samples(standard, compact)


COMPACT_CLASSES = [(CompactMarginReplayBuffer, IMAGE), (CompactMarginDictReplayBuffer, DICT)]


@pytest.mark.parametrize("buffer_class, space", COMPACT_CLASSES)
def test_optimize_memory_usage_is_refused(buffer_class, space):
    with pytest.raises(ValueError, match=r"optimize_memory_usage=True.*already stores each observation once"):
        buffer_class(10, space, BOX_ACTION, optimize_memory_usage=True, handle_timeout_termination=False)


def test_transition_nbytes():
    image = 3 * 8 * 8 * 1  # uint8
    scalars = 5 * 4  # float32 reward, done, timeout, h(s), h(s')
    assert transition_nbytes(IMAGE, DISCRETE_ACTION) == image + 8 + scalars == 220  # one int64 action
    assert transition_nbytes(IMAGE, DISCRETE_ACTION, compact=False) == 2 * image + 8 + scalars == 412
    observation = image + 4 * 4  # and the float32 proprio
    assert transition_nbytes(DICT, BOX_ACTION) == observation + 2 * 4 + scalars == 236
    # SB3 stores float64 actions as float32
    assert transition_nbytes(DICT, spaces.Box(-1, 1, (2,), np.float64)) == 236
    assert transition_nbytes(spaces.Discrete(5), BOX_ACTION, compact=False) == 2 * 8 + 2 * 4 + scalars == 44
    for name, (observation_space, action_space) in SPACES.items():
        _, compact = make_buffers(observation_space, action_space)
        assert compact.transition_nbytes() == transition_nbytes(observation_space, action_space), name


def test_check_buffer_memory(monkeypatch):
    monkeypatch.setattr(compact_buffers, "available_memory", lambda: 8 * 2**30)
    # 10**15 bytes = 931,322.57 GiB
    with pytest.raises(MemoryError) as error:
        check_buffer_memory(10**6, 10**9, "the test buffer")
    message = str(error.value)
    for part in ["the test buffer", "1,000,000,000 bytes per transition", "931322.57 GiB", "8.00 GiB", "buffer_size"]:
        assert part in message, (part, message)
    assert "fewer trained blocks" in message and "smaller image" in message and "latent_dtype='float16'" in message
    check_buffer_memory(1000, 7 * 2**20, "the test buffer")  # 6.8 GiB: under 90% of 8 GiB
    with pytest.raises(MemoryError):
        check_buffer_memory(1000, 8 * 2**20, "the test buffer")  # 7.8 GiB: over
    monkeypatch.setattr(compact_buffers, "available_memory", lambda: None)
    check_buffer_memory(10**6, 10**9, "the test buffer")  # unknown: not checked


def test_buffers_check_their_memory(monkeypatch):
    monkeypatch.setattr(compact_buffers, "available_memory", lambda: 100 * 236)
    CompactMarginDictReplayBuffer(90, DICT, BOX_ACTION, n_envs=N_ENVS)  # 90 transitions of 236 bytes
    with pytest.raises(MemoryError, match="CompactMarginDictReplayBuffer needs 236 bytes per transition x 100 "):
        CompactMarginDictReplayBuffer(101, DICT, BOX_ACTION, n_envs=N_ENVS)  # 50 rows of 2 envs
    with pytest.raises(MemoryError, match="CompactMarginReplayBuffer"):
        CompactMarginReplayBuffer(10**4, IMAGE, BOX_ACTION)


@pytest.mark.skipif(not Path("/proc/meminfo").exists(), reason="reads /proc/meminfo (Linux)")
def test_available_memory_is_read_without_psutil(monkeypatch):
    monkeypatch.setattr(compact_buffers, "psutil", None)
    available = compact_buffers.available_memory()
    assert isinstance(available, int) and available > 2**20


@pytest.mark.parametrize("name", ["image-discrete", "dict-box"])
def test_pickle_round_trip(name):
    observation_space, action_space = SPACES[name]
    standard, compact = make_buffers(observation_space, action_space)
    steps = stream(observation_space, action_space, 50, seed=4)
    add([standard, compact], steps[:40])
    loaded = pickle.loads(pickle.dumps(compact))
    assert_same_samples(compact, loaded)
    add([standard, loaded], steps[40:])  # the pending next obs came along: the stream goes on
    assert_same_samples(standard, loaded)


def test_reset_empties_the_side_store():
    standard, compact = make_buffers(IMAGE, BOX_ACTION)
    add([compact], stream(IMAGE, BOX_ACTION, 20, seed=5))
    assert compact.side_store_keys
    compact.reset()
    assert compact.pos == 0 and not compact.full and not compact.side_store_keys
    steps = stream(IMAGE, BOX_ACTION, 10, seed=6)  # starts anywhere
    add([standard, compact], steps)
    assert_same_samples(standard, compact)
