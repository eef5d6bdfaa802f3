"""Data sets of chapter 3 (SPEC §2 "Data"): generation, split by episode, windows, cache."""

from __future__ import annotations

import io
import zipfile
from dataclasses import fields
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.envs.box2d.lunar_lander import heuristic

from bumarl.dynamics import data as D
from bumarl.dynamics.data import (
    DOWN,
    LAYOUTS,
    LEFT,
    RIGHT,
    TAG_BOUND,
    UP,
    DataFileError,
    Transitions,
    dataset,
    generate_lunar,
    generate_tag,
    load,
    predator_action,
    prey_action,
    save,
    split_by_episode,
    windows,
)
from bumarl.dynamics.recorder import keys_to_action

N_LUNAR, N_TAG = 1500, 500


@pytest.fixture(scope="module")
def lunar() -> Transitions:
    return generate_lunar(N_LUNAR, seed=0)


@pytest.fixture(scope="module")
def tag() -> dict[str, Transitions]:
    return generate_tag(N_TAG, seed=0)


def _toy(lengths: list[int], obs_dim: int = 3, act_dim: int = 2) -> Transitions:
    """Episodes whose states count up (obs row t of episode e = e * 1000 + t)."""
    episodes = []
    for e, t in enumerate(lengths):
        s = (e * 1000 + np.arange(t + 1, dtype=np.float32))[:, None].repeat(obs_dim, axis=1)
        a = (e * 1000 + np.arange(t, dtype=np.float32))[:, None].repeat(act_dim, axis=1)
        episodes.append((s[:-1], a, s[1:]))
    return Transitions.from_episodes(episodes)


def _assert_equal(a: Transitions, b: Transitions) -> None:
    for f in fields(Transitions):
        np.testing.assert_array_equal(getattr(a, f.name), getattr(b, f.name), err_msg=f.name)


def _assert_consecutive(t: Transitions) -> None:
    same = t.episode[1:] == t.episode[:-1]
    np.testing.assert_array_equal(t.step[1:][same], t.step[:-1][same] + 1)
    np.testing.assert_array_equal(t.next_obs[:-1][same], t.obs[1:][same])
    np.testing.assert_array_equal(t.step[1:][~same], 0)  # episodes start at step 0


# ----------------------------------------------------------------------------- lunar


def test_lunar_shapes_and_dtypes(lunar: Transitions) -> None:
    assert len(lunar) == N_LUNAR  # the last episode is cut to hit n exactly
    assert lunar.obs.shape == lunar.next_obs.shape == (N_LUNAR, 8)
    assert lunar.act.shape == (N_LUNAR, 2)
    assert lunar.obs.dtype == lunar.act.dtype == lunar.next_obs.dtype == np.float32
    assert lunar.episode.dtype == lunar.step.dtype == np.int64
    assert np.all(np.abs(lunar.act) <= 1.0)
    assert len(np.unique(lunar.episode)) > 3  # whole episodes, several of them


def test_lunar_episodes_are_consecutive(lunar: Transitions) -> None:
    _assert_consecutive(lunar)


def test_lunar_is_deterministic_given_the_seed(lunar: Transitions) -> None:
    _assert_equal(generate_lunar(N_LUNAR, seed=0), lunar)
    other = generate_lunar(N_LUNAR, seed=1)
    assert not np.array_equal(other.obs, lunar.obs)


def test_lunar_operator_lands_and_is_imperfect(lunar: Transitions) -> None:
    ends = np.flatnonzero(np.diff(lunar.episode))
    assert np.mean(lunar.next_obs[ends, 6:8].min(axis=1) == 1.0) > 0.5  # mostly both legs down
    env = gym.make("LunarLanderContinuous-v3")
    perfect = np.array([heuristic(env, s) for s in lunar.obs])
    assert np.mean(np.abs(perfect - lunar.act).max(axis=1) > 1e-3) > 0.9  # delay and noise
    assert np.any(np.all(lunar.act == 0.0, axis=1))  # no-op lapses
    assert np.any(np.all(lunar.act[1:] == lunar.act[:-1], axis=1))  # held-action lapses


# ----------------------------------------------------------------------------- tag


def test_tag_shapes_one_hot_and_shared_episodes(tag: dict[str, Transitions]) -> None:
    assert list(tag) == ["adversary_0", "adversary_1", "adversary_2", "agent_0"]
    for name, t in tag.items():
        dim = 14 if name == "agent_0" else 16
        assert len(t) == N_TAG
        assert t.obs.shape == t.next_obs.shape == (N_TAG, dim)
        assert t.obs.dtype == t.act.dtype == np.float32
        assert t.act.shape == (N_TAG, 5)
        assert set(np.unique(t.act)) == {0.0, 1.0}
        np.testing.assert_array_equal(t.act.sum(axis=1), 1.0)
        assert t.act[:, 0].sum() == 0  # the controllers never choose no-op
        np.testing.assert_array_equal(t.episode, tag["agent_0"].episode)
        assert t.step.max() == D.TAG_MAX_CYCLES - 1
        _assert_consecutive(t)


def test_tag_actions_follow_the_controllers(tag: dict[str, Transitions]) -> None:
    np.testing.assert_array_equal(
        tag["adversary_1"].act.argmax(axis=1), predator_action(tag["adversary_1"].obs)
    )
    np.testing.assert_array_equal(
        tag["agent_0"].act.argmax(axis=1), prey_action(tag["agent_0"].obs)
    )


def test_tag_prey_stays_inside_the_screen_mostly(tag: dict[str, Transitions]) -> None:
    # Collisions with obstacles and predators can push it out for a few steps.
    inside = np.abs(tag["agent_0"].obs[:, 2:4]).max(axis=1) <= 1.0
    assert inside.mean() > 0.9


def test_tag_agents_stay_within_90_percent_of_the_screen_mostly(
    tag: dict[str, Transitions],
) -> None:
    """§3.5.1.2's rule. Measured on these 500 steps: the prey's next position is beyond 90 % in
    6.4 % of them, the predators' in 3.0-8.0 %; a rule that tests only the next position (which
    no action changes) left the prey there in 23.2 %."""
    for name, t in tag.items():
        beyond = (np.abs(t.next_obs[:, 2:4]) > TAG_BOUND).any(axis=1)
        assert beyond.mean() < 0.12, name


def test_tag_is_deterministic_given_the_seed(tag: dict[str, Transitions]) -> None:
    again = generate_tag(N_TAG, seed=0)
    for name in tag:
        _assert_equal(again[name], tag[name])
    assert not np.array_equal(generate_tag(N_TAG, seed=1)["agent_0"].obs, tag["agent_0"].obs)


def test_predator_controller_eq_3_15() -> None:
    cases = {  # prey offset d_{i,4} -> action
        (-0.5, 0.2): LEFT,
        (0.5, -0.2): RIGHT,
        (0.1, -0.3): DOWN,
        (-0.1, 0.3): UP,
        (0.0, 0.0): LEFT,  # ties: |dh| >= |dv| and dh <= 0
    }
    obs = np.zeros((len(cases), 16), dtype=np.float32)
    obs[:, 12:14] = list(cases)
    np.testing.assert_array_equal(predator_action(obs), list(cases.values()))


def test_prey_controller_eq_3_16_uses_the_nearest_per_axis() -> None:
    def prey_obs(rel: list[tuple[float, float]]) -> np.ndarray:
        obs = np.zeros(14, dtype=np.float32)
        obs[8:14] = np.ravel(rel)
        return obs

    cases = [
        # i_min^h = predator 0 (dh = 0.1 > 0), i_min^v = predator 1 (dv = -0.3): flee left
        ([(0.1, 0.9), (0.8, -0.3), (0.9, 0.8)], LEFT),
        ([(-0.1, 0.9), (0.8, -0.3), (0.9, 0.8)], RIGHT),
        # i_min^h = predator 2 (dh = 0.6), i_min^v = predator 0 (dv = 0.2 > 0): flee down
        ([(0.9, 0.2), (-0.8, 0.7), (0.6, -0.5)], DOWN),
        ([(0.9, -0.2), (-0.8, 0.7), (0.6, -0.5)], UP),
    ]
    obs = np.stack([prey_obs(rel) for rel, _ in cases])
    np.testing.assert_array_equal(prey_action(obs), [a for _, a in cases])


def test_controllers_return_inside_90_percent_of_the_screen() -> None:
    # (position, velocity) -> action; the bound is tested over the next three steps
    cases = {
        ((0.95, 0.0), (0.0, 0.0)): LEFT,
        ((-0.95, 0.5), (0.0, 0.0)): RIGHT,
        ((0.2, 0.93), (0.0, 0.0)): DOWN,
        ((0.0, -0.91), (0.0, 0.0)): UP,
        ((0.92, -0.97), (0.0, 0.0)): UP,  # both out: the coordinate further out first
        ((0.0, 0.85), (0.0, 1.0)): DOWN,  # inside, but heading out fast
        # The next position (0.85) is inside; the momentum would carry it out in the one after
        # (a rule testing only the next position chases or flees instead).
        ((0.0, 0.75), (0.0, 1.0)): DOWN,
        ((-0.75, 0.0), (-1.0, 0.0)): RIGHT,
        ((0.0, 0.95), (0.0, -1.0)): RIGHT,  # outside, but returning: chase the prey
    }
    obs = np.zeros((len(cases), 16), dtype=np.float32)
    obs[:, 12] = 0.5  # the prey is to the right
    obs[:, 2:4] = [p for p, _ in cases]
    obs[:, 0:2] = [v for _, v in cases]
    np.testing.assert_array_equal(predator_action(obs), list(cases.values()))
    prey = np.zeros((len(cases), 14), dtype=np.float32)
    prey[:, 8:14] = [0.1, 0.5] * 3  # all predators close on the right
    prey[:, :4] = obs[:, :4]
    expected = list(cases.values())
    expected[-1] = LEFT  # the prey flees instead
    np.testing.assert_array_equal(prey_action(prey), expected)


# ----------------------------------------------------------------------------- split, windows


def test_split_by_episode_is_disjoint_complete_and_seeded() -> None:
    rng = np.random.default_rng(0)
    data = _toy(rng.integers(5, 15, size=100).tolist())
    split = split_by_episode(data, seed=3)
    parts = [split.train, split.val, split.test]
    ids = [set(p.episode.tolist()) for p in parts]
    assert [len(i) for i in ids] == [70, 21, 9]  # 7:3, then 7:3 of the remaining 30
    assert ids[0].isdisjoint(ids[1]) and ids[0].isdisjoint(ids[2]) and ids[1].isdisjoint(ids[2])
    assert sum(len(p) for p in parts) == len(data)
    for p in parts:
        _assert_consecutive(p)  # whole episodes in their original order
    again = split_by_episode(data, seed=3)
    assert set(again.test.episode.tolist()) == ids[2]
    assert set(split_by_episode(data, seed=4).test.episode.tolist()) != ids[2]


def test_split_row_proportions_on_lunar(lunar: Transitions) -> None:
    split = split_by_episode(lunar, seed=0)
    assert len(split.train) + len(split.val) + len(split.test) == len(lunar)
    assert len(split.test) > 0 and len(split.val) > 0
    assert 0.4 < len(split.train) / len(lunar) < 0.95


def test_windows_match_a_reference_loop_and_never_cross_episodes() -> None:
    data = _toy([3, 1, 6, 4])
    length = 3
    obs_w, act_w = windows(data, length)
    assert obs_w.shape == (1 + 0 + 4 + 2, length + 1, 3) and act_w.shape == (7, length, 2)
    expected_obs, expected_act = [], []
    for e in np.unique(data.episode):
        ep = data.select(data.episode == e)
        states = np.concatenate([ep.obs, ep.next_obs[-1:]])
        for t in range(len(ep) - length + 1):
            expected_obs.append(states[t : t + length + 1])
            expected_act.append(ep.act[t : t + length])
    np.testing.assert_array_equal(obs_w, np.stack(expected_obs))
    np.testing.assert_array_equal(act_w, np.stack(expected_act))
    # states count up within an episode and jump by ~1000 between them
    np.testing.assert_array_equal(np.diff(obs_w[:, :, 0], axis=1), 1.0)


def test_windows_skip_gaps_and_handle_short_data() -> None:
    data = _toy([6])
    gapped = data.select(np.array([0, 1, 2, 4, 5]))  # step 3 missing
    obs_w, _ = windows(gapped, 2)
    np.testing.assert_array_equal(obs_w[:, :, 0], [[0, 1, 2], [1, 2, 3], [4, 5, 6]])
    assert windows(data, 7)[0].shape == (0, 8, 3)
    with pytest.raises(ValueError):
        windows(data, 0)


def test_windows_on_a_split_stay_inside_it(lunar: Transitions) -> None:
    split = split_by_episode(lunar, seed=0)
    obs_w, act_w = windows(split.val, 10)
    assert len(obs_w) == sum(
        max(n - 9, 0) for n in np.unique(split.val.episode, return_counts=True)[1]
    )
    val_rows = {row.tobytes() for row in split.val.obs}
    assert all(w.tobytes() in val_rows for w in obs_w[:, 0])
    assert act_w.shape == (len(obs_w), 10, 2)


# ----------------------------------------------------------------------------- storage


def test_save_load_round_trip_is_atomic(tmp_path: Path, tag: dict[str, Transitions]) -> None:
    path = tmp_path / "tag.npz"
    save(path, tag)
    assert [p.name for p in tmp_path.iterdir()] == ["tag.npz"]  # no temporary file left
    loaded = load(path)
    assert list(loaded) == list(tag)
    for name in tag:
        _assert_equal(loaded[name], tag[name])
        assert loaded[name].obs.dtype == np.float32 and loaded[name].episode.dtype == np.int64


def test_failed_save_keeps_the_old_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "toy.npz"
    save(path, {"x": _toy([2])})

    def broken(*args: object, **kwargs: object) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez_compressed", broken)
    with pytest.raises(OSError, match="disk full"):
        save(path, {"x": _toy([5])})
    assert [p.name for p in tmp_path.iterdir()] == ["toy.npz"]
    assert len(load(path)["x"]) == 2


def test_dataset_generates_once_then_loads(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    first = dataset("lunar", seed=2, n_transitions=300, cache=tmp_path)
    assert list(first) == ["lander"]
    assert (tmp_path / "data" / "lunar-seed2-n300.npz").is_file()

    def fail(*args: object, **kwargs: object) -> None:
        raise AssertionError("regenerated although cached")

    monkeypatch.setattr(D, "generate_lunar", fail)
    _assert_equal(
        dataset("lunar", seed=2, n_transitions=300, cache=tmp_path)["lander"], first["lander"]
    )
    with pytest.raises(AssertionError, match="regenerated"):
        dataset("lunar", seed=2, n_transitions=300, cache=tmp_path, regenerate=True)


def test_cached_sizes_lists_what_dataset_wrote(tmp_path: Path) -> None:
    assert D.cached_sizes("lunar", seed=2, cache=tmp_path) == {}
    dataset("lunar", seed=2, n_transitions=300, cache=tmp_path)
    path = D.dataset_path("lunar", seed=2, n_transitions=300, cache=tmp_path)
    assert D.cached_sizes("lunar", seed=2, cache=tmp_path) == {300: path}
    assert D.cached_sizes("lunar", seed=3, cache=tmp_path) == {}
    obs, act, next_obs = D.load(path)["lander"].tensors()
    assert obs.shape == next_obs.shape and act.shape[0] == obs.shape[0]


def test_dataset_uses_the_cache_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("BUMARL_CACHE", str(tmp_path))
    assert D.cache_dir() == tmp_path
    data = dataset("tag", n_transitions=50)
    assert set(data) == {"adversary_0", "adversary_1", "adversary_2", "agent_0"}
    assert (tmp_path / "data" / "tag-v2-seed0-n50.npz").is_file()
    monkeypatch.delenv("BUMARL_CACHE")
    assert D.cache_dir() == Path.home() / ".cache" / "bumarl"


def test_dataset_rejects_unknown_names(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"'cartpole'.*lunar, tag"):
        dataset("cartpole", cache=tmp_path)


def _arrays(t: Transitions, name: str = "lander") -> dict[str, np.ndarray]:
    return {f"{name}/{f.name}": getattr(t, f.name) for f in fields(t)}


def _write(path: Path, **arrays: np.ndarray) -> Path:
    np.savez_compressed(path, **arrays)
    return path


def _broken_files(tmp_path: Path) -> dict[str, tuple[Path, str]]:
    """Broken data files, each with (a part of) the message it must raise."""
    good = _arrays(_toy([4, 3], obs_dim=8))
    full = _write(tmp_path / "full.npz", **good)
    cut = tmp_path / "cut.npz"
    cut.write_bytes(full.read_bytes()[: full.stat().st_size // 2])
    corrupt = tmp_path / "corrupt.npz"  # intact zip directory, damaged compressed data
    raw = bytearray(full.read_bytes())
    raw[100:400] = bytes(300)
    corrupt.write_bytes(bytes(raw))
    noise = tmp_path / "noise.npz"
    noise.write_bytes(np.random.default_rng(0).bytes(4096))
    pickled = tmp_path / "pickled.npz"
    np.savez(pickled, **{**good, "lander/obs": np.array([{"a": 1}], dtype=object)})
    npy = tmp_path / "array.npz"
    with npy.open("wb") as fh:
        np.save(fh, good["lander/obs"])
    text = tmp_path / "text.npz"
    text.write_text("obs,act\n1,2\n")
    nan = good["lander/next_obs"].copy()
    nan[3, 1] = np.nan
    unchained = good["lander/next_obs"].copy()
    unchained[1, 2] += 0.5  # row 1 of the first episode no longer leads to row 2
    entries = {}
    for key, value in good.items():
        buffer = io.BytesIO()
        np.save(buffer, value)
        entries[f"{key}.npy"] = buffer.getvalue()
    bytes_entry = tmp_path / "bytes.npz"  # np.load gives an entry that is no .npy as bytes
    with zipfile.ZipFile(bytes_entry, "w") as z:
        for name, data in entries.items():
            z.writestr(name, b"garbage" if name == "lander/obs.npy" else data)
    huge = tmp_path / "huge.npz"  # a header that declares 3.2 PB: no allocation can succeed
    with zipfile.ZipFile(huge, "w") as z:
        for name, data in entries.items():
            z.writestr(name, data.replace(b"(7, 8)", b"(100000000000000, 8)"))
    flagged = {}
    for case, offset, value in (("encrypted", 8, b"\x01\x00"), ("method", 10, b"c\x00")):
        # the first entry's general-purpose flags (encrypted) or compression method (99),
        # in the central directory, where zipfile reads them
        raw = bytearray(full.read_bytes())
        i = raw.find(b"PK\x01\x02") + offset
        raw[i : i + 2] = value
        flagged[case] = tmp_path / f"{case}.npz"
        flagged[case].write_bytes(bytes(raw))
    return {
        "bytes entry": (bytes_entry, "'lander/obs' is not a .npy array"),
        "huge header": (huge, "declares an array too large to read"),
        "encrypted": (flagged["encrypted"], "cannot read data file"),
        "compression method": (flagged["method"], "cannot read data file"),
        "missing": (tmp_path / "absent.npz", "does not exist"),
        "folder": (tmp_path, "is not a file"),
        "npy": (npy, "is not a readable .npz archive"),
        "text": (text, "is not a readable .npz archive"),
        "corrupt": (corrupt, "cannot read data file"),
        "nan": (
            _write(tmp_path / "nan.npz", **{**good, "lander/next_obs": nan}),
            "'next_obs' holds NaN or inf; expected finite values",
        ),
        "truncated": (cut, "is not a readable .npz archive (truncated, or not a zip file)"),
        "not a zip": (noise, "is not a readable .npz archive"),
        "pickled": (pickled, "cannot read data file"),
        "empty": (_write(tmp_path / "empty.npz"), "holds no arrays"),
        "no field": (
            _write(tmp_path / "nofield.npz", **{k: v for k, v in good.items() if "step" not in k}),
            "holds the arrays ['act', 'episode', 'next_obs', 'obs']",
        ),
        "no agent": (
            _write(tmp_path / "noagent.npz", obs=good["lander/obs"]),
            "holds the arrays ['obs'] without an agent's name",
        ),
        "rows": (
            _write(tmp_path / "rows.npz", **{**good, "lander/step": good["lander/step"][:-1]}),
            "differ in rows",
        ),
        "ndim": (
            _write(tmp_path / "ndim.npz", **{**good, "lander/act": good["lander/act"][:, 0]}),
            "'act' has shape (7,)",
        ),
        "dtype": (
            _write(
                tmp_path / "dtype.npz", **{**good, "lander/episode": good["lander/episode"] + 0.5}
            ),
            "'episode' has shape (7,) and dtype float64; expected a 1-dimensional integer",
        ),
        "next_obs": (
            _write(tmp_path / "next.npz", **{**good, "lander/next_obs": good["lander/obs"][:, :3]}),
            "'next_obs' has shape (7, 3); expected that of 'obs', (7, 8)",
        ),
        "unchained": (
            _write(tmp_path / "unchained.npz", **{**good, "lander/next_obs": unchained}),
            "row 2 is step 2 of episode 0, the step after row 1, but its 'obs' differs from "
            "row 1's 'next_obs' by up to 0.5 (1 such rows)",
        ),
    }


@pytest.mark.parametrize(
    "case",
    [
        "missing",
        "folder",
        "npy",
        "text",
        "corrupt",
        "nan",
        "truncated",
        "not a zip",
        "pickled",
        "empty",
        "no field",
        "no agent",
        "rows",
        "ndim",
        "dtype",
        "next_obs",
        "unchained",
        "bytes entry",
        "huge header",
        "encrypted",
        "compression method",
    ],
)
def test_load_names_the_file_and_what_was_expected(tmp_path: Path, case: str) -> None:
    path, message = _broken_files(tmp_path)[case]
    with pytest.raises(DataFileError, match="data file") as err:
        load(path)
    assert str(path) in str(err.value) and message in str(err.value)
    assert isinstance(err.value, ValueError)


def test_a_file_that_may_not_be_read_is_named_as_such_not_as_damaged(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """zipfile.is_zipfile reads a file it may not open as no zip; the message then said the
    file was damaged and to rebuild it. (Opening is refused by a stand-in: root reads any
    file whatever its mode.)"""
    path = _write(tmp_path / "locked.npz", **_arrays(_toy([4, 3], obs_dim=8)))

    def refuse(file: object, *args: object, **kwargs: object) -> None:
        raise PermissionError(13, "Permission denied", str(file))

    monkeypatch.setattr(D, "open", refuse, raising=False)
    with pytest.raises(DataFileError, match=r"cannot open data file .*locked\.npz: Permission"):
        load(path)


@pytest.mark.parametrize("n", [0, -5, 1.5, True])
def test_a_size_below_one_transition_is_refused_before_anything_is_made(tmp_path, n) -> None:
    with pytest.raises(ValueError, match=rf"n_transitions must be an int >= 1, got {n!r}"):
        dataset("lunar", n_transitions=n, cache=tmp_path / "cache")
    for generate in (generate_lunar, generate_tag):
        with pytest.raises(ValueError, match="n_transitions must be an int >= 1"):
            generate(n)
    assert not (tmp_path / "cache").exists()


def test_a_data_set_of_fewer_than_two_transitions_is_refused(tmp_path: Path) -> None:
    """The minimum of n_transitions and bumarl data --n, also where the library is called."""
    with pytest.raises(ValueError, match=r"n_transitions must be >= 2 \(a data set to split\)"):
        dataset("lunar", n_transitions=1, cache=tmp_path)
    assert list(tmp_path.iterdir()) == []


def test_rows_that_are_not_consecutive_steps_need_not_chain(tmp_path: Path) -> None:
    """Only a row that is the next step of its episode must continue the row before: a gap in
    the steps, an episode's end and a step count restarting (in a narrow integer type too)
    break the chain, as they do for the long-term objective's windows."""
    good = _arrays(_toy([4, 3], obs_dim=8))
    step, next_obs = good["lander/step"].copy(), good["lander/next_obs"].copy()
    step[2:4] += 1  # episode 0 skips its step 2 ...
    next_obs[1] += 9.0  # ... so row 1 need not lead to row 2
    # episode 0 counted in uint8 from 254, so it restarts after 255: no link across the restart
    wrapped = np.where(good["lander/episode"] == 0, [254, 255, 0, 1, 0, 0, 0], step).astype(
        np.uint8
    )
    for name, steps in (("gap", step), ("wrapped", wrapped)):
        path = _write(
            tmp_path / f"{name}.npz", **{**good, "lander/step": steps, "lander/next_obs": next_obs}
        )
        np.testing.assert_array_equal(load(path)["lander"].next_obs, next_obs)
    with pytest.raises(DataFileError, match="row 3 is step 4 of episode 0, the step after row 2"):
        bad = next_obs.copy()
        bad[2] += 1.0  # rows 2 and 3 are still steps 3 and 4
        load(_write(tmp_path / "bad.npz", **{**good, "lander/step": step, "lander/next_obs": bad}))


def test_load_checks_agents_and_widths_against_a_layout(tmp_path: Path) -> None:
    path = _write(tmp_path / "x.npz", **_arrays(_toy([4, 3], obs_dim=8)))
    assert len(load(path, layout=LAYOUTS["lunar"])["lander"]) == 7
    with pytest.raises(DataFileError, match=r"holds the agents \['lander'\]; expected \['adv"):
        load(path, layout=LAYOUTS["tag"])
    narrow = _write(tmp_path / "narrow.npz", **_arrays(_toy([4, 3], obs_dim=3)))
    with pytest.raises(DataFileError, match=r"\(obs_dim, act_dim\) = \(3, 2\); expected \(8, 2\)"):
        load(narrow, layout=LAYOUTS["lunar"])


def test_layouts_match_what_the_generators_write(
    lunar: Transitions, tag: dict[str, Transitions]
) -> None:
    got = {"lunar": {"lander": lunar}, "tag": tag}
    for name, layout in LAYOUTS.items():
        assert {a: (t.obs.shape[1], t.act.shape[1]) for a, t in got[name].items()} == layout


def test_dataset_reports_a_broken_cache_file_and_regenerate_rebuilds_it(tmp_path: Path) -> None:
    path = D.dataset_path("lunar", seed=0, n_transitions=300, cache=tmp_path)
    path.parent.mkdir(parents=True)
    _write(path, **_arrays(_toy([4, 3], obs_dim=3)))  # a file of the wrong width
    before = path.read_bytes()
    for call in (
        lambda: dataset("lunar", n_transitions=300, cache=tmp_path),
        lambda: D.check_cached("lunar", n_transitions=300, cache=tmp_path),
    ):
        with pytest.raises(DataFileError, match="bumarl data lunar --regenerate") as err:
            call()
        assert str(path) in str(err.value)
    assert path.read_bytes() == before  # nothing overwritten
    D.check_cached("lunar", n_transitions=301, cache=tmp_path)  # no file: nothing to check
    assert (
        len(dataset("lunar", n_transitions=300, cache=tmp_path, regenerate=True)["lander"]) == 300
    )
    D.check_cached("lunar", n_transitions=300, cache=tmp_path)


def test_each_generator_version_names_its_own_cache_files(tmp_path: Path) -> None:
    """tag's data changed with its generator's version 2 (the 90 % rule's look-ahead): its
    files are named tag-v2-..., so a file of an earlier version, under the old name, is neither
    read nor overwritten; lunar's (version 1) keep their names, recordings' too."""
    assert D.GENERATOR_VERSIONS == {"lunar": 1, "tag": 2}
    path = D.dataset_path("tag", seed=0, n_transitions=60, cache=tmp_path)
    assert path.name == "tag-v2-seed0-n60.npz"
    assert D.dataset_path("lunar", seed=3, n_transitions=40).name == "lunar-seed3-n40.npz"
    earlier = path.with_name("tag-seed0-n60.npz")
    earlier.parent.mkdir(parents=True)
    earlier.write_bytes(b"the data of an earlier version")
    fresh = dataset("tag", n_transitions=60, cache=tmp_path)
    assert earlier.read_bytes() == b"the data of an earlier version"
    _assert_equal(load(path)["agent_0"], fresh["agent_0"])
    assert D.cached_sizes("tag", cache=tmp_path) == {60: path}


def test_a_cache_file_too_small_to_use_is_not_to_be_renamed(tmp_path: Path) -> None:
    """A file of one transition cannot be used under any name (a data set needs at least 2,
    as n_transitions and bumarl data --n do): the message says to rebuild or delete it."""
    path = D.dataset_path("lunar", seed=0, n_transitions=60, cache=tmp_path)
    path.parent.mkdir(parents=True)
    save(path, {"lander": _toy([1], obs_dim=8)})
    with pytest.raises(DataFileError, match=r"holds \[1\] transitions per agent") as err:
        dataset("lunar", n_transitions=60, cache=tmp_path)
    message = str(err.value)
    assert "too few to use (at least 2)" in message and "--regenerate" in message
    assert "rename" not in message


def test_a_recording_in_the_cache_is_read_under_its_own_size(tmp_path: Path) -> None:
    """What bumarl record writes (save of one "lander" set) replaces the generated data when it
    is named by its size; under another size the message says to rename it, not to rebuild it."""
    recording = {"lander": _toy([60, 65], obs_dim=8)}  # 125 rows, lunar's widths
    wrong = D.dataset_path("lunar", seed=0, n_transitions=None, cache=tmp_path)  # -n70394
    wrong.parent.mkdir(parents=True)
    save(wrong, recording)
    before = wrong.read_bytes()
    with pytest.raises(DataFileError, match=r"holds \[125\] transitions per agent") as err:
        dataset("lunar", cache=tmp_path)
    message = str(err.value)
    assert "rename it to lunar-seed<S>-n125.npz and pass --set n_transitions=125" in message
    assert "--regenerate" not in message and "delete" not in message
    assert wrong.read_bytes() == before
    right = D.dataset_path("lunar", seed=0, n_transitions=125, cache=tmp_path)
    wrong.rename(right)
    _assert_equal(
        dataset("lunar", n_transitions=125, cache=tmp_path)["lander"], recording["lander"]
    )


# ----------------------------------------------------------------------------- recorder


def test_keys_to_action() -> None:
    cases = {
        (False, False, False): [-1.0, 0.0],
        (True, False, False): [1.0, 0.0],
        (False, True, False): [-1.0, -1.0],
        (False, False, True): [-1.0, 1.0],
        (True, True, True): [1.0, 0.0],
    }
    for keys, expected in cases.items():
        action = keys_to_action(*keys)
        assert action.dtype == np.float32
        np.testing.assert_array_equal(action, expected)


def test_left_key_pushes_the_lander_left() -> None:
    def vx_after(action: np.ndarray) -> float:
        env = gym.make("LunarLanderContinuous-v3")
        env.reset(seed=0)
        for _ in range(10):
            obs, *_ = env.step(action)
        return float(obs[2])

    idle = vx_after(keys_to_action(False, False, False))
    assert (
        vx_after(keys_to_action(False, True, False))
        < idle
        < vx_after(keys_to_action(False, False, True))
    )


@pytest.mark.parametrize("stop", ["ctrl-c", "escape"])
def test_a_flight_stopped_early_keeps_what_was_flown(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, stop: str
) -> None:
    """Ctrl-C in the terminal had lost the whole session: nothing reached the file."""
    import pygame

    from bumarl.dynamics import recorder

    make = gym.make
    monkeypatch.setattr(recorder, "open_display", lambda: None)
    monkeypatch.setattr(recorder.gym, "make", lambda name, render_mode=None: make(name))
    polls = [0]

    def events() -> list:
        polls[0] += 1
        if polls[0] <= 30:
            return []
        if stop == "ctrl-c":
            raise KeyboardInterrupt
        return [pygame.event.Event(pygame.KEYDOWN, key=pygame.K_ESCAPE)]

    monkeypatch.setattr(recorder.pygame.event, "get", events)
    keys = dict.fromkeys((pygame.K_UP, pygame.K_LEFT, pygame.K_RIGHT), False)
    monkeypatch.setattr(recorder.pygame.key, "get_pressed", lambda: keys)
    out = tmp_path / "flight.npz"
    data = recorder.record_lunar(out, episodes=5, seed=0)
    # The unfinished episode's 30 steps, saved (a stop takes no further step). A Ctrl-C between
    # a step's two appends (the trim in _fly_episode) cannot be placed by a stand-in.
    assert len(data) == 30 and len(load(out)["lander"]) == 30
