"""Readers, writers and load-time validation of unrest.data.io."""

from __future__ import annotations

import json
import os
import re
import warnings
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import h5py
import minari
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from minari.data_collector import EpisodeBuffer
from minari.dataset.minari_storage import MinariStorage

from unrest.data import (
    ActionSpec,
    DataError,
    DatasetNotFoundError,
    Episode,
    EpisodeDataset,
    describe_dataset,
    load_dataset,
    save_dataset,
)
from unrest.data import d4rl as data_io

BOX2 = ActionSpec(kind="box", dim=2, low=(-1.0, -1.0), high=(1.0, 1.0))
DISCRETE4 = ActionSpec(kind="discrete", dim=1, n=4)


def make_dataset(
    seed: int = 0,
    n_episodes: int = 4,
    obs_dim: int = 3,
    spec: ActionSpec = BOX2,
    min_len: int = 2,
    max_len: int = 9,
    infos: bool = True,
) -> EpisodeDataset:
    """Random valid episodes; odd ones terminate, even ones are truncated."""
    rng = np.random.default_rng(seed)
    episodes = []
    for i in range(n_episodes):
        t = int(rng.integers(min_len, max_len + 1))
        if spec.is_discrete:
            actions = rng.integers(0, spec.n, t).astype(np.int64)
        else:
            actions = rng.uniform(spec.low, spec.high, (t, spec.dim)).astype(np.float32)
        terminations = np.zeros(t, dtype=bool)
        truncations = np.zeros(t, dtype=bool)
        (terminations if i % 2 else truncations)[-1] = True
        episodes.append(
            Episode(
                observations=rng.normal(size=(t + 1, obs_dim)).astype(np.float32),
                actions=actions,
                rewards=rng.normal(size=t).astype(np.float32),
                terminations=terminations,
                truncations=truncations,
                infos={"crash": rng.random(t) < 0.5, "speed": rng.random(t)} if infos else {},
            )
        )
    return EpisodeDataset(episodes=tuple(episodes), obs_dim=obs_dim, action_spec=spec, name="rnd")


def assert_same_episodes(a: EpisodeDataset, b: EpisodeDataset) -> None:
    assert a.obs_dim == b.obs_dim
    assert a.n_episodes == b.n_episodes
    for ea, eb in zip(a.episodes, b.episodes, strict=True):
        for key in ("observations", "actions", "rewards", "terminations", "truncations"):
            xa, xb = getattr(ea, key), getattr(eb, key)
            assert xa.dtype == xb.dtype, key
            np.testing.assert_array_equal(xa, xb, err_msg=key)
        assert ea.infos.keys() == eb.infos.keys()
        for key in ea.infos:
            np.testing.assert_array_equal(ea.infos[key], eb.infos[key], err_msg=key)


def d4rl_arrays(n_episodes: int = 4, length: int = 5, obs_dim: int = 3) -> dict[str, np.ndarray]:
    """Flat D4RL arrays of equal-length episodes, all ending in a timeout, no next_observations."""
    rng = np.random.default_rng(1)
    n = n_episodes * length
    timeouts = np.zeros(n, dtype=bool)
    timeouts[length - 1 :: length] = True
    return {
        "observations": rng.normal(size=(n, obs_dim)).astype(np.float32),
        "actions": rng.uniform(-1, 1, (n, 2)).astype(np.float32),
        "rewards": rng.normal(size=n).astype(np.float32),
        "terminals": np.zeros(n, dtype=bool),
        "timeouts": timeouts,
    }


def write_npz(path: Path, arrays: dict[str, Any], allow_pickle: bool = False) -> Path:
    with open(path, "wb") as f:
        np.savez(f, allow_pickle=allow_pickle, **arrays)
    return path


def error_of(call: Callable[[], object]) -> str:
    with pytest.raises(DataError) as info:
        call()
    return str(info.value)


# ------------------------------------------------------------------------------------------
# Round trips


@pytest.mark.parametrize("target", ["data.npz", "data.hdf5", "minari_dir"])
@pytest.mark.parametrize("spec", [BOX2, DISCRETE4], ids=["box", "discrete"])
def test_round_trip(tmp_path: Path, target: str, spec: ActionSpec) -> None:
    dataset = make_dataset(spec=spec)
    path = save_dataset(dataset, tmp_path / target)
    loaded = load_dataset(path)
    assert_same_episodes(dataset, loaded)
    assert loaded.action_spec == spec
    assert sorted(os.listdir(tmp_path)) == [target]  # no temporary left behind


@pytest.mark.parametrize("target", ["data.npz", "data.hdf5"])
def test_the_env_id_round_trips_through_d4rl_files(tmp_path: Path, target: str) -> None:
    dataset = replace(make_dataset(), env_id="unrest/ToyDriving-v0")
    assert load_dataset(save_dataset(dataset, tmp_path / target)).env_id == "unrest/ToyDriving-v0"
    assert load_dataset(save_dataset(make_dataset(), tmp_path / "none.npz")).env_id == ""


@pytest.mark.parametrize(
    "env_id", [np.array([1.5, 2.0]), np.array([[65, 66]], np.uint8), np.array([255, 254], np.uint8)]
)
def test_a_bad_stored_env_id_is_one_error(tmp_path: Path, env_id: np.ndarray) -> None:
    arrays = data_io._d4rl_arrays(make_dataset())
    path = write_npz(tmp_path / "bad.npz", {**arrays, "env_id": env_id})
    assert "env_id" in error_of(lambda: load_dataset(path))


def test_minari_output_is_a_real_minari_dataset(tmp_path: Path, monkeypatch: Any) -> None:
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    dataset = make_dataset(spec=DISCRETE4)
    save_dataset(dataset, tmp_path / "unrest" / "toy-v0")
    opened = minari.load_dataset("unrest/toy-v0")
    assert opened.spec.dataset_id == "unrest/toy-v0"
    assert opened.total_episodes == dataset.n_episodes
    assert opened.total_steps == len(dataset)
    assert isinstance(opened.action_space, gym.spaces.Discrete)
    first = next(iter(opened.iterate_episodes()))
    np.testing.assert_array_equal(first.observations, dataset.episodes[0].observations)
    by_id = load_dataset("unrest/toy-v0")
    assert by_id.name == "unrest/toy-v0"
    assert_same_episodes(dataset, by_id)
    # The dataset directory, its data/ directory and its main file all load.
    for path in ("unrest/toy-v0", "unrest/toy-v0/data", "unrest/toy-v0/data/main_data.hdf5"):
        assert_same_episodes(dataset, load_dataset(tmp_path / path))


def test_minari_dataset_id_outside_the_root_gets_a_namespace_and_a_version(
    tmp_path: Path, monkeypatch: Any
) -> None:
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "root"))
    save_dataset(make_dataset(), tmp_path / "my data")
    assert load_dataset(tmp_path / "my data").name == "unrest/my_data-v0"  # a namespace


def test_reads_minari_collector_style_infos(tmp_path: Path) -> None:
    """Minari's collector stores T + 1 info rows (the reset's first): row 0 is dropped."""
    data_dir = tmp_path / "ds" / "data"
    data_dir.parent.mkdir()
    storage = MinariStorage.new(
        data_dir, observation_space=gym.spaces.Box(-1, 1, (2,)), action_space=gym.spaces.Discrete(3)
    )
    storage.update_metadata({"dataset_id": "ds-v0", "minari_version": minari.__version__})
    storage.update_episodes(
        [
            EpisodeBuffer(
                observations=np.zeros((4, 2)),
                actions=np.array([0, 1, 2]),
                rewards=np.ones(3),
                terminations=np.array([False, False, True]),
                truncations=np.zeros(3, dtype=bool),
                infos={
                    "success": np.array([False, False, False, True]),
                    "nested": {"a": np.ones(4)},
                },
            )
        ]
    )
    episode = load_dataset(tmp_path / "ds").episodes[0]
    np.testing.assert_array_equal(episode.infos["success"], [False, False, True])
    assert set(episode.infos) == {"success"}
    assert episode.rewards.dtype == np.float32 and episode.actions.dtype == np.int64


def test_d4rl_hdf5_written_with_h5py(tmp_path: Path) -> None:
    """Rewards [N, 1], float flags, no next_observations, a trailing partial episode."""
    arrays = d4rl_arrays(n_episodes=3, length=4)
    arrays["terminals"] = arrays["terminals"].astype(np.float32)
    arrays["terminals"][3] = 1.0
    arrays["timeouts"] = arrays["timeouts"].astype(np.float32)
    arrays["timeouts"][[3, 11]] = 0.0  # episode 0 terminates; the last is left open
    arrays["rewards"] = arrays["rewards"][:, None]
    path = tmp_path / "d4rl.hdf5"
    with h5py.File(path, "w") as f:
        for key, value in arrays.items():
            f.create_dataset(key, data=value)
        f.create_dataset("infos/goal", data=np.arange(12))
        f.create_dataset("metadata/algorithm", data="sac")  # ignored
    loaded = load_dataset(path)
    assert loaded.name == "d4rl" and loaded.n_episodes == 3 and len(loaded) == 12
    first, _, last = loaded.episodes
    assert first.terminations[-1] and not first.truncations[-1]
    assert last.truncations[-1] and not last.terminations[-1]
    # Without next_observations the final observation repeats the last one.
    np.testing.assert_array_equal(last.observations[-1], arrays["observations"][-1])
    np.testing.assert_array_equal(last.rewards, arrays["rewards"][8:, 0])
    np.testing.assert_array_equal(last.infos["goal"], [8, 9, 10, 11])
    assert loaded.action_spec.kind == "box"


def test_next_observations_give_the_final_observation(tmp_path: Path) -> None:
    arrays = d4rl_arrays(n_episodes=2, length=3)
    arrays["next_observations"] = arrays["observations"] + 100.0
    episodes = load_dataset(write_npz(tmp_path / "a.npz", arrays)).episodes
    np.testing.assert_array_equal(episodes[1].observations[-1], arrays["next_observations"][-1])
    np.testing.assert_array_equal(episodes[1].states, arrays["observations"][3:])


def test_action_spec_inference(tmp_path: Path) -> None:
    arrays = d4rl_arrays()
    box = load_dataset(write_npz(tmp_path / "box.npz", arrays)).action_spec
    low, high = arrays["actions"].min(axis=0), arrays["actions"].max(axis=0)
    assert box.kind == "box" and box.dim == 2
    assert all(np.asarray(box.low) < low) and all(np.asarray(box.high) > high)
    assert all(np.asarray(box.low) > low - 0.01) and all(np.asarray(box.high) < high + 0.01)
    arrays["actions"] = np.arange(20) % 3
    assert load_dataset(write_npz(tmp_path / "d.npz", arrays)).action_spec == ActionSpec(
        kind="discrete", dim=1, n=3
    )
    # 1-D float actions are a 1-dim Box; a given spec wins over inference.
    arrays["actions"] = np.linspace(-1, 1, 20)
    assert load_dataset(write_npz(tmp_path / "f.npz", arrays)).action_spec.dim == 1
    spec = ActionSpec(kind="box", dim=1, low=(-2.0,), high=(2.0,))
    assert load_dataset(tmp_path / "f.npz", action_spec=spec).action_spec == spec
    spec = ActionSpec(kind="discrete", dim=1, n=5)
    arrays["actions"] = (np.arange(20) % 5).astype(np.float64)  # whole floats are fine
    loaded = load_dataset(write_npz(tmp_path / "g.npz", arrays), action_spec=spec)
    assert loaded.episodes[0].actions.dtype == np.int64


def test_one_step_episodes_are_skipped_with_a_warning(tmp_path: Path) -> None:
    arrays = d4rl_arrays(n_episodes=3, length=4)
    arrays["timeouts"][[0, 8]] = True  # episodes 0 (row 0) and 3 (row 8) have a single step
    with pytest.warns(UserWarning, match=r"skipped 2 of 5 episodes .*episodes 0, 3\)"):
        loaded = load_dataset(write_npz(tmp_path / "a.npz", arrays))
    assert [len(ep) for ep in loaded.episodes] == [3, 4, 3]

    short = make_dataset(min_len=1, max_len=1, n_episodes=2)
    save_dataset(short, tmp_path / "m")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert "no episode left" in error_of(lambda: load_dataset(tmp_path / "m"))


def test_describe_dataset() -> None:
    dataset = make_dataset(n_episodes=4)
    info = describe_dataset(dataset)
    lengths = [len(ep) for ep in dataset.episodes]
    assert info["n_episodes"] == 4 and info["n_transitions"] == sum(lengths)
    assert info["obs_dim"] == 3 and info["action_spec"] == BOX2.to_json()
    assert info["episode_length"] == {
        "min": min(lengths),
        "mean": np.mean(lengths),
        "max": max(lengths),
    }
    assert info["return"]["max"] == pytest.approx(max(ep.total_reward for ep in dataset.episodes))
    assert info["share_terminated"] == 0.5 and info["share_truncated"] == 0.5
    json.dumps(info)


# ------------------------------------------------------------------------------------------
# Bad D4RL arrays: each gives a DataError naming the key and episode, and nothing is written.


def _set(
    key: str, value: Callable[[dict[str, np.ndarray]], Any]
) -> Callable[[dict[str, Any]], None]:
    def corrupt(arrays: dict[str, Any]) -> None:
        arrays[key] = value(arrays)

    return corrupt


def _poke(key: str, index: tuple[int, ...], value: float) -> Callable[[dict[str, Any]], None]:
    def corrupt(arrays: dict[str, Any]) -> None:
        array = arrays[key].astype(np.float64)
        array[index] = value
        arrays[key] = array

    return corrupt


_BOUNDS = {"action_low": -np.ones(2), "action_high": np.ones(2)}  # no inferred-bounds warning

BAD_D4RL: dict[str, tuple[Callable[[dict[str, Any]], None], list[str]]] = {
    "missing rewards": (lambda a: a.pop("rewards"), ["missing key", "rewards"]),
    "missing observations": (lambda a: a.pop("observations"), ["observations"]),
    "dones, not terminals": (
        lambda a: a.update(dones=a.pop("terminals")),
        ["missing key(s) terminals", "ignored ['dones']", "--keys FILE_KEY=terminals"],
    ),
    "short rewards": (_set("rewards", lambda a: a["rewards"][:-1]), ["rewards", "20 rows"]),
    "long actions": (_set("actions", lambda a: np.concatenate([a["actions"]] * 2)), ["actions"]),
    "short timeouts": (_set("timeouts", lambda a: a["timeouts"][:5]), ["timeouts"]),
    "nan obs": (_poke("observations", (7, 1), np.nan), ["observations", "episode 1, step 2"]),
    "inf action": (_poke("actions", (13, 0), np.inf), ["actions", "episode 2, step 3"]),
    "nan reward": (_poke("rewards", (19,), np.nan), ["rewards", "episode 3, step 4"]),
    "huge reward": (_poke("rewards", (0,), 1e300), ["rewards", "episode 0, step 0"]),
    "nan next obs": (
        _set(
            "next_observations",
            lambda a: np.where(np.arange(20)[:, None] == 6, np.nan, np.zeros((20, 3))),
        ),
        ["next_observations", "episode 1, step 1"],
    ),
    "1-D obs": (
        _set("observations", lambda a: a["observations"][:, 0]),
        ["observations", "[N, obs_dim]"],
    ),
    "3-D obs": (_set("observations", lambda a: a["observations"][:, :, None]), ["observations"]),
    "3-D actions": (_set("actions", lambda a: a["actions"][:, :, None]), ["actions"]),
    "string obs": (
        _set("observations", lambda a: np.full((20, 3), "x")),
        ["observations", "dtype"],
    ),
    "bytes actions": (_set("actions", lambda a: np.full(20, b"a")), ["actions", "dtype"]),
    "complex rewards": (_set("rewards", lambda a: a["rewards"] * 1j), ["rewards", "dtype"]),
    "flag not 0/1": (_set("terminals", lambda a: np.full(20, 2)), ["terminals", "0/1"]),
    "empty": (lambda a: a.update({k: v[:0] for k, v in a.items()}), ["observations", "no episode"]),
    "bad info": (_set("infos/x", lambda a: np.zeros(3)), ["infos/x"]),
    "half a Box": (_set("action_low", lambda a: np.zeros(2)), ["action_high", "missing"]),
    "spec too narrow": (
        lambda a: a.update(action_low=np.full(2, -0.1), action_high=np.full(2, 0.1)),
        ["actions", "episode 0, step 0", "Box bounds"],
    ),
    "discrete negative": (
        _set("actions", lambda a: np.arange(20) - 1),
        ["actions", "episode 0, step 0", "0..18"],
    ),
    "discrete over n": (
        lambda a: a.update(actions=np.arange(20) % 3, action_n=np.array(2)),
        ["actions", "episode 0, step 2", "0..1"],
    ),
    "discrete of 10^12 choices": (
        lambda a: a.update(actions=np.arange(20) * 10**11),
        ["Discrete(1,900,000,000,001)", "1,000,000 choices", "--action-low"],
    ),
    "rewards whose sum overflows": (
        lambda a: a.update(rewards=np.full(20, 3e38, np.float32), **_BOUNDS),
        ["rewards", "episode 0", "overflow", "rescale"],
    ),
    "reward of 1e30": (
        lambda a: (_poke("rewards", (6,), 1e30)(a), a.update(_BOUNDS)),
        ["rewards", "episode 1", "rescale"],
    ),
    "infinite action bounds": (
        lambda a: a.update(action_low=np.array([-np.inf, -1.0]), action_high=np.ones(2)),
        ["action spec", "finite"],
    ),
    "discrete beyond int64": (
        lambda a: a.update(actions=np.full(20, 1e20), action_n=np.array(2)),
        ["actions", "episode 0, step 0", "0..1"],
    ),
    "not whole": (
        lambda a: a.update(actions=np.linspace(0, 1, 20), action_n=np.array(2)),
        ["actions", "episode 0, step 1", "whole"],
    ),
}


# A --keys mapping (file key -> D4RL key) that cannot apply, and what its error names.
BAD_KEYS: dict[str, tuple[dict[str, str], list[str]]] = {
    "absent file key": ({"done": "terminals"}, ["--keys maps done", "lacks"]),
    "unknown D4RL key": ({"rewards": "reward"}, ["--keys rewards=reward", "not a D4RL key"]),
}


@pytest.mark.parametrize("suffix", [".npz", ".hdf5"])
def test_keys_map_a_file_of_other_names(tmp_path: Path, suffix: str) -> None:
    arrays = d4rl_arrays()
    arrays["dones"] = arrays.pop("terminals")
    arrays["obs"] = arrays.pop("observations")
    path = tmp_path / f"other{suffix}"
    if suffix == ".npz":
        write_npz(path, arrays)
    else:
        with h5py.File(path, "w") as f:
            for key, value in arrays.items():
                f.create_dataset(key, data=value)
    loaded = load_dataset(path, keys={"dones": "terminals", "obs": "observations"})
    assert loaded.n_episodes == 4 and len(loaded) == 20


@pytest.mark.parametrize("case", sorted(BAD_KEYS))
def test_bad_keys(tmp_path: Path, case: str) -> None:
    keys, expected = BAD_KEYS[case]
    path = tmp_path / "d.npz"
    write_npz(path, d4rl_arrays())
    message = error_of(lambda: load_dataset(path, keys=keys))
    for fragment in expected:
        assert fragment in message, message


@pytest.mark.parametrize("suffix", [".npz", ".hdf5"])
@pytest.mark.parametrize("case", sorted(BAD_D4RL))
def test_bad_d4rl_arrays(tmp_path: Path, case: str, suffix: str) -> None:
    corrupt, expected = BAD_D4RL[case]
    arrays: dict[str, Any] = d4rl_arrays()
    corrupt(arrays)
    path = tmp_path / f"bad{suffix}"
    if suffix == ".npz":
        write_npz(path, arrays)
    else:
        if any(v.dtype.kind == "U" for v in arrays.values()):
            arrays = {k: v.astype("S") if v.dtype.kind == "U" else v for k, v in arrays.items()}
        with h5py.File(path, "w") as f:
            for key, value in arrays.items():
                f.create_dataset(key, data=value)
    out = tmp_path / "out"
    out.mkdir()

    def load_then_save() -> None:
        save_dataset(load_dataset(path), out / "copy.npz")

    message = error_of(load_then_save)
    assert str(path) in message
    for part in expected:
        assert part in message, (part, message)
    assert os.listdir(out) == []


def test_object_array_is_refused_without_unpickling(tmp_path: Path) -> None:
    arrays: dict[str, Any] = d4rl_arrays()
    arrays["actions"] = np.array([object()] * 20, dtype=object)
    path = write_npz(tmp_path / "pickled.npz", arrays, allow_pickle=True)
    message = error_of(lambda: load_dataset(path))
    assert "actions" in message and str(path) in message


def test_unreadable_files(tmp_path: Path) -> None:
    good = save_dataset(make_dataset(), tmp_path / "good.npz")
    h5 = save_dataset(make_dataset(), tmp_path / "good.h5")
    for source in (good, h5):
        blob = source.read_bytes()
        for name, content in (
            ("empty", b""),
            ("half", blob[: len(blob) // 2]),
            ("junk", b"x" * 99),
        ):
            path = tmp_path / f"{name}{source.suffix}"
            path.write_bytes(content)
            assert str(path) in error_of(lambda path=path: load_dataset(path))
    (tmp_path / "a.csv").write_text("1,2")
    assert "unknown dataset format" in error_of(lambda: load_dataset(tmp_path / "a.csv"))
    single = tmp_path / "single.npz"
    with open(single, "wb") as f:
        np.save(f, np.zeros(3))
    assert "not an .npz" in error_of(lambda: load_dataset(single))


def test_missing_path_is_a_file_not_found_data_error(tmp_path: Path, monkeypatch: Any) -> None:
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "root"))
    for missing in (tmp_path / "nothing.npz", "unrest/absent-v0"):
        with pytest.raises(FileNotFoundError) as info:
            load_dataset(missing)
        assert isinstance(info.value, DatasetNotFoundError) and isinstance(info.value, DataError)
        assert str(missing) in str(info.value)


# ------------------------------------------------------------------------------------------
# Bad Minari datasets


def write_raw_minari(
    root: Path,
    episodes: list[dict[str, Any]],
    observation_space: gym.Space[Any] | None = None,
    action_space: gym.Space[Any] | None = None,
) -> Path:
    """A Minari dataset written through the storage API with no checks at all."""
    root.mkdir()
    storage = MinariStorage.new(
        root / "data",
        observation_space=observation_space or gym.spaces.Box(-np.inf, np.inf, (3,)),
        action_space=action_space or gym.spaces.Box(-1, 1, (2,)),
    )
    storage.update_metadata({"dataset_id": "raw-v0", "minari_version": minari.__version__})
    storage.update_episodes([EpisodeBuffer(**episode) for episode in episodes])
    return root


def raw_episode(t: int = 4, obs_dim: int = 3, **overrides: Any) -> dict[str, Any]:
    episode: dict[str, Any] = {
        "observations": np.zeros((t + 1, obs_dim), dtype=np.float32),
        "actions": np.zeros((t, 2), dtype=np.float32),
        "rewards": np.ones(t),
        "terminations": np.arange(t) == t - 1,
        "truncations": np.zeros(t, dtype=bool),
    }
    episode.update(overrides)
    return episode


def _nan_at(shape: tuple[int, ...], index: tuple[int, ...]) -> np.ndarray:
    array = np.zeros(shape)
    array[index] = np.nan
    return array


BAD_MINARI: dict[str, tuple[list[dict[str, Any]], dict[str, Any], list[str]]] = {
    "obs dim changes": (
        [raw_episode(), raw_episode(), raw_episode(obs_dim=4)],
        {},
        ["observations", "episode 2", "obs dim 4"],
    ),
    "nan obs": (
        [raw_episode(), raw_episode(observations=_nan_at((5, 3), (2, 1)))],
        {},
        ["observations", "episode 1, step 2"],
    ),
    "nan final obs": (
        [raw_episode(observations=_nan_at((5, 3), (4, 0)))],
        {},
        ["observations", "episode 0, step 4", "after the last action"],
    ),
    "inf reward": (
        [raw_episode(), raw_episode(rewards=np.array([0, np.inf, 0, 0]))],
        {},
        ["rewards", "episode 1, step 1"],
    ),
    "action outside box": (
        [raw_episode(), raw_episode(actions=np.array([[0, 0], [0, 0], [0, 1.5], [0, 0]]))],
        {},
        ["actions", "episode 1, step 2", "dims [1]"],
    ),
    "action outside discrete": (
        [raw_episode(actions=np.array([0, 1, 2, 3]))],
        {"action_space": gym.spaces.Discrete(3)},
        ["actions", "episode 0, step 3", "0..2"],
    ),
    "too few observations": (
        [raw_episode(observations=np.zeros((4, 3)))],
        {},
        ["observations", "episode 0", "T + 1"],
    ),
    "flag mid-episode": (
        [raw_episode(), raw_episode(truncations=np.array([False, True, False, False]))],
        {},
        ["truncations", "episode 1, step 1"],
    ),
    "action shape": ([raw_episode(actions=np.zeros((3, 2)))], {}, ["actions", "episode 0"]),
    "dict observations": (
        [raw_episode(observations={"a": np.zeros((5, 3))})],
        {"observation_space": gym.spaces.Dict({"a": gym.spaces.Box(-1, 1, (3,))})},
        ["observation space is a Dict"],
    ),
    "multi-discrete actions": (
        [raw_episode(actions=np.zeros((4, 2), dtype=np.int64))],
        {"action_space": gym.spaces.MultiDiscrete([2, 2])},
        ["ds: action space MultiDiscrete", "only Box and Discrete"],
    ),
    "image observations": (
        [raw_episode(observations=np.zeros((5, 2, 2)))],
        {"observation_space": gym.spaces.Box(-1, 1, (2, 2))},
        ["observation space", "flat Box"],
    ),
}


@pytest.mark.parametrize("case", sorted(BAD_MINARI))
def test_bad_minari(tmp_path: Path, case: str) -> None:
    episodes, spaces, expected = BAD_MINARI[case]
    path = write_raw_minari(tmp_path / "ds", episodes, **spaces)
    out = tmp_path / "out"
    out.mkdir()
    message = error_of(lambda: save_dataset(load_dataset(path), out / "copy"))
    for part in expected:
        assert part in message, (part, message)
    assert os.listdir(out) == []


def test_broken_minari_layout(tmp_path: Path) -> None:
    (tmp_path / "plain").mkdir()
    assert "not a Minari dataset" in error_of(lambda: load_dataset(tmp_path / "plain"))

    path = save_dataset(make_dataset(), tmp_path / "ds")
    metadata = path / "data" / "metadata.json"
    good = metadata.read_text()
    for broken, expected in (
        ("{not json", "not valid JSON"),
        ("[1, 2]", "JSON object"),
        (
            json.dumps({k: v for k, v in json.loads(good).items() if k != "dataset_id"}),
            "dataset_id",
        ),
        (
            json.dumps({k: v for k, v in json.loads(good).items() if k != "action_space"}),
            "action_space",
        ),
        (json.dumps({**json.loads(good), "minari_version": "0.1.0"}), "Minari cannot open"),
        (json.dumps({**json.loads(good), "action_space": "{}"}), "Minari cannot open"),
    ):
        metadata.write_text(broken)
        message = error_of(lambda: load_dataset(path))
        assert "metadata.json" in message and expected in message, message
    metadata.unlink()
    assert "metadata.json: missing" in error_of(lambda: load_dataset(path))

    path = save_dataset(make_dataset(n_episodes=3), tmp_path / "ds2")
    main = path / "data" / "main_data.hdf5"
    main.write_bytes(main.read_bytes()[:2000])
    assert str(path) in error_of(lambda: load_dataset(path))
    main.unlink()
    assert "main_data.hdf5: missing" in error_of(lambda: load_dataset(path))

    path = save_dataset(make_dataset(n_episodes=3), tmp_path / "ds3")
    raw = json.loads((path / "data" / "metadata.json").read_text())
    (path / "data" / "metadata.json").write_text(json.dumps({**raw, "total_episodes": 5}))
    assert "total_episodes is 5, but the data holds 3" in error_of(lambda: load_dataset(path))


# ------------------------------------------------------------------------------------------
# Bad in-memory datasets are not written


def _replace_episode(dataset: EpisodeDataset, index: int, **fields: Any) -> EpisodeDataset:
    episodes = list(dataset.episodes)
    old = episodes[index]
    values = {
        k: getattr(old, k)
        for k in ("observations", "actions", "rewards", "terminations", "truncations", "infos")
    }
    episodes[index] = Episode(**{**values, **fields})
    return EpisodeDataset(tuple(episodes), dataset.obs_dim, dataset.action_spec, dataset.name)


@pytest.mark.parametrize("target", ["x.npz", "x.h5", "x_dir"])
def test_save_refuses_bad_datasets(tmp_path: Path, target: str) -> None:
    base = make_dataset(n_episodes=3, min_len=4, max_len=4)
    obs = base.episodes[1].observations.copy()
    obs[2, 0] = np.nan
    actions = base.episodes[2].actions.copy()
    actions[3, 1] = 1.5
    flags = np.array([True, False, False, True])
    cases = [
        (_replace_episode(base, 1, observations=obs), ["observations", "episode 1, step 2"]),
        (_replace_episode(base, 2, actions=actions), ["actions", "episode 2, step 3"]),
        (_replace_episode(base, 0, rewards=np.zeros(3, np.float32)), ["observations", "episode 0"]),
        (_replace_episode(base, 1, terminations=flags), ["terminations", "episode 1, step 0"]),
        (_replace_episode(base, 2, infos={"x": np.zeros(2)}), ["infos/x", "episode 2"]),
        (_replace_episode(base, 0, actions=np.zeros(4, np.int64)), ["actions", "episode 0"]),
    ]
    out = tmp_path / "out"
    out.mkdir()
    for dataset, expected in cases:
        message = error_of(lambda dataset=dataset: save_dataset(dataset, out / target))
        for part in expected:
            assert part in message, (part, message)
        assert os.listdir(out) == []


# ------------------------------------------------------------------------------------------
# Atomic writes


def test_failed_npz_write_keeps_the_old_file(tmp_path: Path, monkeypatch: Any) -> None:
    target = save_dataset(make_dataset(seed=1), tmp_path / "d.npz")
    before = target.read_bytes()

    def half_write(file: Any, *args: Any, **kwargs: Any) -> None:
        file.write(b"PK\x03\x04 half an archive")
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez", half_write)
    with pytest.raises(OSError, match="disk full"):
        save_dataset(make_dataset(seed=2), target)
    assert target.read_bytes() == before
    assert os.listdir(tmp_path) == ["d.npz"]
    with pytest.raises(OSError, match="disk full"):
        save_dataset(make_dataset(seed=2), tmp_path / "new.npz")
    assert os.listdir(tmp_path) == ["d.npz"]


def test_failed_minari_write_keeps_the_old_dataset(tmp_path: Path, monkeypatch: Any) -> None:
    old = make_dataset(seed=1)
    target = save_dataset(old, tmp_path / "ds")
    from minari.dataset._storages.hdf5_storage import HDF5Storage

    real_update = HDF5Storage.update_episodes

    def fail_after_one_episode(storage: Any, episodes: Any) -> None:
        real_update(storage, list(episodes)[:1])
        raise RuntimeError("killed midway")

    monkeypatch.setattr(HDF5Storage, "update_episodes", fail_after_one_episode)
    for path in (target, tmp_path / "fresh"):
        with pytest.raises(RuntimeError, match="killed midway"):
            save_dataset(make_dataset(seed=2), path)
        assert sorted(os.listdir(tmp_path)) == ["ds"]
    monkeypatch.undo()
    assert_same_episodes(old, load_dataset(target))
    # A successful write replaces the old dataset.
    new = make_dataset(seed=3)
    save_dataset(new, target)
    assert_same_episodes(new, load_dataset(target))
    assert sorted(os.listdir(tmp_path)) == ["ds"]


def test_save_refuses_to_replace_a_foreign_directory(tmp_path: Path) -> None:
    (tmp_path / "src").mkdir()
    (tmp_path / "src" / "keep.py").write_text("x = 1")
    assert "refusing" in error_of(lambda: save_dataset(make_dataset(), tmp_path / "src"))
    assert os.listdir(tmp_path / "src") == ["keep.py"]
    (tmp_path / "empty").mkdir()
    save_dataset(make_dataset(), tmp_path / "empty")
    assert load_dataset(tmp_path / "empty").n_episodes == 4


# ------------------------------------------------------------------------------------------
# Properties

SPECS = st.sampled_from([BOX2, DISCRETE4, ActionSpec(kind="box", dim=1, low=(-3.0,), high=(0.5,))])


@settings(
    max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    seed=st.integers(0, 2**16),
    n_episodes=st.integers(1, 5),
    obs_dim=st.integers(1, 4),
    spec=SPECS,
    infos=st.booleans(),
)
def test_random_datasets_round_trip_through_npz(
    tmp_path: Path, seed: int, n_episodes: int, obs_dim: int, spec: ActionSpec, infos: bool
) -> None:
    dataset = make_dataset(seed, n_episodes, obs_dim, spec, max_len=6, infos=infos)
    path = save_dataset(dataset, tmp_path / "p.npz")
    loaded = load_dataset(path)
    assert_same_episodes(dataset, loaded)
    assert loaded.action_spec == spec


@pytest.fixture(scope="module")
def valid_files(tmp_path_factory: Any) -> dict[str, bytes]:
    root = tmp_path_factory.mktemp("valid")
    return {
        suffix: save_dataset(make_dataset(n_episodes=3), root / f"v{suffix}").read_bytes()
        for suffix in (".npz", ".hdf5")
    }


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    suffix=st.sampled_from([".npz", ".hdf5"]),
    cut=st.floats(0, 1, exclude_max=True),
    flips=st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.integers(1, 255)), max_size=6),
)
def test_corrupt_files_give_data_error_or_load(
    tmp_path: Path,
    valid_files: dict[str, bytes],
    suffix: str,
    cut: float,
    flips: list[tuple[float, int]],
) -> None:
    blob = bytearray(valid_files[suffix])
    for where, mask in flips:
        blob[int(where * len(blob))] ^= mask
    if not flips:
        blob = blob[: int(cut * len(blob))]
    path = tmp_path / f"c{suffix}"
    path.write_bytes(bytes(blob))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            load_dataset(path)
    except DataError as e:
        assert str(path) in str(e)


def first_bad_by_loop(dataset: EpisodeDataset) -> tuple[str, int, int]:
    """The (key, episode, step) of the first NaN, the slow obvious way."""
    for key in ("observations", "rewards", "actions"):  # the order the loader checks keys in
        for e, ep in enumerate(dataset.episodes):
            values = ep.states if key == "observations" else getattr(ep, key)
            for t in range(len(ep)):
                if not np.all(np.isfinite(values[t])):
                    return key, e, t
    raise AssertionError("no NaN planted")


@settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    seed=st.integers(0, 2**16),
    holes=st.lists(
        st.tuples(
            st.sampled_from(["observations", "actions", "rewards"]),
            st.floats(0, 1, exclude_max=True),
        ),
        min_size=1,
        max_size=4,
    ),
)
def test_vectorised_checks_report_the_first_bad_step(
    tmp_path: Path, seed: int, holes: list[tuple[str, float]]
) -> None:
    dataset = make_dataset(seed, n_episodes=5, infos=False)
    arrays = data_io._d4rl_arrays(dataset)
    for key, where in holes:
        flat = arrays[key].reshape(-1)  # a view: plants the NaN in the array itself
        flat[int(where * flat.size)] = np.nan
    rows = np.cumsum([0] + [len(ep) for ep in dataset.episodes])
    planted = EpisodeDataset(
        tuple(
            Episode(
                observations=np.concatenate([arrays["observations"][s:e], ep.observations[-1:]]),
                actions=arrays["actions"][s:e],
                rewards=arrays["rewards"][s:e],
                terminations=ep.terminations,
                truncations=ep.truncations,
            )
            for ep, s, e in zip(dataset.episodes, rows[:-1], rows[1:], strict=True)
        ),
        dataset.obs_dim,
        dataset.action_spec,
    )
    key, episode, step = first_bad_by_loop(planted)
    path = write_npz(tmp_path / "holes.npz", arrays)
    message = error_of(lambda: load_dataset(path))
    found = re.search(r": (\w+): episode (\d+), step (\d+)", message)
    assert found is not None, message
    assert (found[1], int(found[2]), int(found[3])) == (key, episode, step)
    assert error_of(lambda: save_dataset(planted, tmp_path / "never.npz")).endswith(
        message.split(": ", 1)[1]
    )
    assert not (tmp_path / "never.npz").exists()
