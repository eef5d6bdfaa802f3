"""Transition data sets for the model learning of chapter 3 (§3.5.1; SPEC §2 "Data", §5 item 6).

Two data sets of ``(s_t, a_t, s_{t+1})`` stored as whole episodes, so that the split and the
H-step windows of the long-term meta-objective (eq. 3.18) never cross an episode:

- ``lunar`` (§3.5.1.1): ``LunarLanderContinuous-v3`` (the dissertation's ``-v2`` is gone from
  Gymnasium), N = 70,394. The dissertation's data came from a human expert; here the operator
  is Gymnasium's heuristic lander with seeded human-like imperfections (SPEC §5 item 6, see
  :func:`generate_lunar`). :mod:`bumarl.dynamics.recorder` lets a person record their own.
- ``tag`` (§3.5.1.2): MPE2 ``simple_tag`` (3 predators, 1 prey, 2 obstacles), N = 30,000 per
  agent, actions from the scripted controllers of eq. 3.15 (predators) and eq. 3.16 (prey),
  each agent kept within 90 % of the screen; one data set per agent (16-dim observations for
  the predators, 14-dim for the prey, one-hot actions).

:func:`dataset` generates a data set once and caches it as a compressed ``.npz``;
:func:`split_by_episode` gives the 7:3-then-7:3 split of §3.5.1; :func:`windows` cuts the
consecutive-state windows.
"""

from __future__ import annotations

import os
import re
import zipfile
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from gymnasium.envs.box2d.lunar_lander import heuristic
from mpe2 import simple_tag_v3
from torch import Tensor

from bumarl.analysis.tables import atomic_open, write_problem
from bumarl.checks import check_positive_ints
from bumarl.config import MIN_TRANSITIONS

LUNAR_N = 70_394
"""Transitions in the lunar data set (§3.5.1.1)."""
TAG_N = 30_000
"""Transitions per agent in the tag data set (§3.5.1.2)."""
MIN_EPISODES = 3
"""Episodes that :func:`split_by_episode` needs: one each for training, validation and test."""

# Imperfections of the lunar operator (documented in generate_lunar). At 50 steps per second a
# step is 20 ms. The heuristic is a pure feedback controller that cannot anticipate as a person
# does, so delays near a human's ~200 ms make it crash most episodes; 1-4 steps keep roughly
# three landings in four successful (measured: mean return about 210).
LUNAR_DELAY_STEPS = (1, 4)
LUNAR_NOISE_STD = 0.1
LUNAR_LAPSE_PROB = 0.01
LUNAR_LAPSE_STEPS = (3, 10)

TAG_MAX_CYCLES = 25
"""Steps per tag episode: the dissertation gives none; this is the MPE default of [93]."""
TAG_BOUND = 0.9
"""The controllers keep each agent within 90 % of the screen ``[-1, 1]^2`` (§3.5.1.2)."""
MPE_DT = 0.1
"""MPE's integration step (``World.dt``), for the controllers' look-ahead."""
MPE_DAMPING = 0.25
"""MPE's velocity damping per step (``World.damping``), for the controllers' look-ahead."""
PREDATOR_ACCEL, PREY_ACCEL = 3.0, 4.0
"""``simple_tag``'s accelerations of a move (``agent.accel``; every agent's mass is 1)."""
TAG_LOOKAHEAD = 3
"""Steps ahead that the 90 % rule predicts (:func:`_bound_override`)."""

Episode = tuple[np.ndarray, np.ndarray, np.ndarray]
"""One episode's ``(obs [T, obs_dim], act [T, act_dim], next_obs [T, obs_dim])``."""

# Discrete MPE actions (mpe2 ``_set_action``): u_x -= 1, u_x += 1, u_y -= 1, u_y += 1.
NOOP, LEFT, RIGHT, DOWN, UP = range(5)
N_TAG_ACTIONS = 5


@dataclass(frozen=True, eq=False)  # eq=False: a field-wise == of arrays has no truth value
class Transitions:
    """Rows ``(obs, act) -> next_obs`` with their episode id and step within the episode.

    Rows of one episode are stored in step order with consecutive steps, so that
    ``next_obs[i] == obs[i + 1]`` within an episode.
    """

    obs: np.ndarray
    """``[n, obs_dim]`` float32 state ``s_t``."""
    act: np.ndarray
    """``[n, act_dim]`` float32 action ``a_t`` (one-hot for discrete actions)."""
    next_obs: np.ndarray
    """``[n, obs_dim]`` float32 state ``s_{t+1}``."""
    episode: np.ndarray
    """``[n]`` int64 episode id."""
    step: np.ndarray
    """``[n]`` int64 step ``t`` within the episode."""

    def __post_init__(self) -> None:
        n = len(self.obs)
        if any(len(getattr(self, f.name)) != n for f in fields(self)):
            raise ValueError("all fields of Transitions need the same number of rows")

    def __len__(self) -> int:
        return len(self.obs)

    def select(self, mask_or_index: np.ndarray | slice) -> Transitions:
        """The rows picked by a boolean mask, an index array or a slice."""
        return Transitions(**{f.name: getattr(self, f.name)[mask_or_index] for f in fields(self)})

    def tensors(self, device: str | torch.device = "cpu") -> tuple[Tensor, Tensor, Tensor]:
        """``(obs, act, next_obs)`` as tensors on ``device`` (what the model trainer takes)."""
        obs, act, next_obs = (
            torch.as_tensor(x, device=device) for x in (self.obs, self.act, self.next_obs)
        )
        return obs, act, next_obs

    @classmethod
    def from_episodes(cls, episodes: Sequence[Episode]) -> Transitions:
        """Stack episodes in order, with ids ``0, 1, ...`` and steps ``0 .. T - 1``."""
        lengths = [len(obs) for obs, _, _ in episodes]
        return cls(
            obs=np.concatenate([e[0] for e in episodes]).astype(np.float32),
            act=np.concatenate([e[1] for e in episodes]).astype(np.float32),
            next_obs=np.concatenate([e[2] for e in episodes]).astype(np.float32),
            episode=np.repeat(np.arange(len(episodes), dtype=np.int64), lengths),
            step=np.concatenate([np.arange(t, dtype=np.int64) for t in lengths]),
        )


@dataclass(frozen=True)
class Split:
    """Train / validation / test partition by episode (§3.5.1)."""

    train: Transitions
    val: Transitions
    test: Transitions


# ----------------------------------------------------------------------------- lunar


def _lunar_episode(env: gym.Env, rng: np.random.Generator, reset_seed: int | None) -> Episode:
    """One episode of the imperfect heuristic operator (see :func:`generate_lunar`)."""
    assert env.spec is not None and env.spec.max_episode_steps is not None
    horizon = env.spec.max_episode_steps
    # The episode's randomness is drawn in one block at its start (as bumarl.rng does), so
    # the draws do not depend on how the episode unfolds.
    delay = int(rng.integers(LUNAR_DELAY_STEPS[0], LUNAR_DELAY_STEPS[1] + 1))
    noise = rng.normal(0.0, LUNAR_NOISE_STD, size=(horizon, 2))
    lapse_start = rng.random(horizon) < LUNAR_LAPSE_PROB
    lapse_len = rng.integers(LUNAR_LAPSE_STEPS[0], LUNAR_LAPSE_STEPS[1] + 1, size=horizon)
    lapse_hold = rng.random(horizon) < 0.5

    obs, _ = env.reset(seed=reset_seed)
    seen, acts = [obs], []
    action = np.zeros(2)
    lapse_left, hold = 0, False
    for t in range(horizon):
        if lapse_left == 0 and lapse_start[t]:
            lapse_left, hold = int(lapse_len[t]), bool(lapse_hold[t])
        if lapse_left > 0:
            lapse_left -= 1
            if not hold:
                action = np.zeros(2)  # main engine off (a_0 <= 0), side engines off (|a_1| < .5)
        else:
            delayed = seen[max(0, t - delay)]
            action = np.clip(heuristic(env, delayed) + noise[t], -1.0, 1.0)
        obs, _, terminated, truncated, _ = env.step(action.astype(np.float32))
        seen.append(obs)
        acts.append(action)
        if terminated or truncated:
            break
    states = np.asarray(seen, dtype=np.float32)
    return states[:-1], np.asarray(acts, dtype=np.float32), states[1:]


def generate_lunar(n_transitions: int = LUNAR_N, seed: int = 0) -> Transitions:
    """Lunar-lander transitions from the heuristic lander with human-like imperfections.

    The operator is ``gymnasium.envs.box2d.lunar_lander.heuristic`` (continuous branch: main
    throttle and side-engine command in ``[-1, 1]``) on ``LunarLanderContinuous-v3``, made
    imperfect in three seeded ways (SPEC §5 item 6):

    - reaction delay: per episode ``d ~ U{1, ..., 4}`` steps (20-80 ms); the operator acts on
      the observation of ``d`` steps ago (on the first one while fewer have passed);
    - action noise: ``N(0, 0.1^2)`` added to both commands, then clipped to ``[-1, 1]``;
    - lapses: with probability 0.01 per step a lapse of ``U{3, ..., 10}`` steps starts, during
      which the operator either does nothing (``a = 0``: all engines off) or holds its last
      action (each with probability 1/2; a hold at the episode's start holds zeros). Lapses do
      not overlap, but one may start right after another ends.

    Each episode draws, at its start and in this order, the delay, the noise ``[1000, 2]``, and
    the lapse starts, lengths and kinds ``[1000]`` each. The heuristic runs as Gymnasium
    computes it (float32 under NumPy 2), so the data depend on the Gymnasium and NumPy versions
    through it.

    The recorded action is the executed one. Whole episodes are collected (terminated on
    landing at rest or crash, truncated at 1000 steps) until ``n_transitions`` is reached;
    the last episode is cut to give exactly ``n_transitions`` rows. Observations are 8-dim,
    actions 2-dim. Deterministic given ``seed``: the environment is seeded on its first reset
    and the operator's randomness comes from ``numpy.random.default_rng(seed)``.
    """
    check_positive_ints(n_transitions=n_transitions)
    env = gym.make("LunarLanderContinuous-v3")
    rng = np.random.default_rng(seed)
    episodes: list[Episode] = []
    total = 0
    while total < n_transitions:
        episode = _lunar_episode(env, rng, reset_seed=seed if not episodes else None)
        episodes.append(episode)
        total += len(episode[0])
    env.close()
    return Transitions.from_episodes(episodes).select(slice(0, n_transitions))


# ----------------------------------------------------------------------------- tag


def _bound_override(actions: np.ndarray, obs: np.ndarray, accel: float) -> np.ndarray:
    """Replace actions that would carry agents beyond ``TAG_BOUND`` by a move back inside
    (§3.5.1.2: "collected to keep each agent within 90 % of the vertical and horizontal limits
    of the screen").

    MPE moves an agent by the velocity it had before the step's action (``p' = p + dt v``, then
    ``v' = (1 - damping) v + dt accel u``), so the next position is already fixed and an action
    shows first in the one after. The rule therefore predicts each coordinate over the next
    ``TAG_LOOKAHEAD`` steps if the agent takes its intended action now and then brakes (full
    acceleration against its motion); where one of them lies beyond the bound, the agent brakes
    now, along the axis furthest out, by the move towards the centre on that axis (by the sign
    of the next position; x where both axes are equally far out). Speed caps and collisions
    are ignored, which mostly errs on the side of braking; the prediction brakes both axes at
    once, which can err the other way.

    Measured on 2,500 transitions per agent (seed 3): the prey's next position lies beyond
    90 % of the screen in 7.0 % of its steps and beyond the screen in 2.1 %, the predators'
    beyond 90 % in 4.7-6.4 %. A rule that tests only the next position, which no action can
    change, left the prey beyond 90 % in 21.8 % and beyond the screen in 4.1 %. What remains
    comes mostly from collisions and from episode starts outside 90 % (``simple_tag`` places
    agents anywhere on the screen).
    """
    pos, vel = obs[:, 2:4], obs[:, 0:2]
    move = np.zeros_like(vel)
    move[actions == LEFT, 0], move[actions == RIGHT, 0] = -1.0, 1.0
    move[actions == DOWN, 1], move[actions == UP, 1] = -1.0, 1.0
    ahead = pos + MPE_DT * vel  # the next position, which no action changes
    p = ahead
    furthest = np.abs(p)
    v = (1.0 - MPE_DAMPING) * vel + MPE_DT * accel * move
    for _ in range(TAG_LOOKAHEAD - 1):
        p = p + MPE_DT * v
        furthest = np.maximum(furthest, np.abs(p))
        v = (1.0 - MPE_DAMPING) * v - MPE_DT * accel * np.sign(v)
    out = furthest > TAG_BOUND
    axis = np.argmax(np.where(out, furthest, -np.inf), axis=1)
    inward = np.where(
        axis == 0,
        np.where(ahead[:, 0] > 0, LEFT, RIGHT),
        np.where(ahead[:, 1] > 0, DOWN, UP),
    )
    return np.where(out.any(axis=1), inward, actions)


def predator_action(obs: np.ndarray) -> np.ndarray:
    """Eq. 3.15: predators ``[B, 16]`` observations -> ``[B]`` actions towards the prey.

    ``d_{i,4}`` is the prey's position relative to predator i (``obs[12:14]``, the last of the
    other agents). The predator moves along the axis where the prey is further away, then the
    90 % bound of :func:`_bound_override` applies.
    """
    dh, dv = obs[:, 12], obs[:, 13]
    horizontal = np.abs(dh) >= np.abs(dv)
    actions = np.where(horizontal, np.where(dh <= 0, LEFT, RIGHT), np.where(dv <= 0, DOWN, UP))
    return _bound_override(actions, obs, PREDATOR_ACCEL)


def prey_action(obs: np.ndarray) -> np.ndarray:
    """Eq. 3.16: prey ``[B, 14]`` observations -> ``[B]`` actions away from the predators.

    ``d_{4,i}`` are the predators' positions relative to the prey (``obs[8:14]``). The
    horizontal offset is taken from the horizontally nearest predator ``i_min^h`` and the
    vertical one from the vertically nearest ``i_min^v`` (the definitions below eq. 3.16; of
    equally near predators the lower-numbered one). The prey flees along the axis of the
    smaller offset, then the 90 % bound applies. Its 14-dim observation holds the obstacles'
    relative positions (``obs[4:8]``), although §3.5.1.2 says the prey does not know them: the
    dissertation's own dimension, 14, counts them, and MPE2's observation has them.
    """
    rel = obs[:, 8:14].reshape(-1, 3, 2)
    rows = np.arange(len(obs))
    dh = rel[rows, np.argmin(np.abs(rel[:, :, 0]), axis=1), 0]
    dv = rel[rows, np.argmin(np.abs(rel[:, :, 1]), axis=1), 1]
    horizontal = np.abs(dh) <= np.abs(dv)
    actions = np.where(horizontal, np.where(dh > 0, LEFT, RIGHT), np.where(dv > 0, DOWN, UP))
    return _bound_override(actions, obs, PREY_ACCEL)


def generate_tag(n_transitions: int = TAG_N, seed: int = 0) -> dict[str, Transitions]:
    """Predator-prey transitions of MPE2 ``simple_tag``, one data set per agent (§3.5.1.2).

    Predators ``adversary_0..2`` act by eq. 3.15 and the prey ``agent_0`` by eq. 3.16, each on
    its own observation, overridden to brake where its motion would carry it beyond 90 % of the
    screen ``[-1, 1]^2`` (:func:`_bound_override`; ``simple_tag`` penalises the prey beyond
    90 % of it and places every agent anywhere on it at an episode's start). The equations
    are deterministic; the data vary through the random initial placement of every episode.
    Episodes last ``TAG_MAX_CYCLES = 25`` steps (unstated in the dissertation; the MPE
    default). Each agent's data set holds its own observation (16-dim predators, 14-dim prey),
    its one-hot action (no-op, left, right, down, up) and its next observation, with episode ids
    shared across agents. Whole episodes are collected until ``n_transitions`` rows per agent
    (the last one cut). Deterministic given ``seed`` (the environment is seeded on its first
    reset). The environment is ``simple_tag_v3`` with its defaults otherwise
    (``dynamic_rescaling``, no curriculum); N = 30,000 is read as per agent.
    """
    check_positive_ints(n_transitions=n_transitions)
    env = simple_tag_v3.parallel_env(max_cycles=TAG_MAX_CYCLES, continuous_actions=False)
    names = list(env.possible_agents)
    predators = [a for a in names if a.startswith("adversary")]
    (prey,) = (a for a in names if a not in predators)
    eye = np.eye(N_TAG_ACTIONS, dtype=np.float32)
    episodes: dict[str, list[Episode]] = {a: [] for a in names}
    total = 0
    while total < n_transitions:
        obs, _ = env.reset(seed=seed if total == 0 else None)
        rows: dict[str, list[tuple[np.ndarray, int, np.ndarray]]] = {a: [] for a in names}
        while env.agents:
            chase = predator_action(np.stack([obs[a] for a in predators]))
            actions = dict(zip(predators, chase.tolist(), strict=True))
            actions[prey] = int(prey_action(obs[prey][None])[0])
            next_obs, _, _, _, _ = env.step(actions)
            for a in names:
                rows[a].append((obs[a], actions[a], next_obs[a]))
            obs = next_obs
        for a in names:
            o, u, o2 = zip(*rows[a], strict=True)
            episodes[a].append((np.stack(o), eye[list(u)], np.stack(o2)))
        total += len(rows[names[0]])
    env.close()
    return {
        a: Transitions.from_episodes(eps).select(slice(0, n_transitions))
        for a, eps in episodes.items()
    }


# ----------------------------------------------------------------------------- storage


GENERATOR_VERSIONS = {"lunar": 1, "tag": 2}
"""The version of each data set's generator, which names its cache files (:func:`file_stem`):
a generator whose data changed writes files of another name, so that no version reads the
data of another as its own, and each keeps its own files. tag 2: the 90 % rule looks ahead by
the agents' momentum (:func:`_bound_override`)."""


def file_stem(name: str) -> str:
    """The start of data set ``name``'s cache file names: ``name`` at version 1 (the names of
    every earlier version, and of recordings put in the cache), ``name-vK`` at version K."""
    version = GENERATOR_VERSIONS[name]
    return name if version == 1 else f"{name}-v{version}"


def save(path: Path, data: dict[str, Transitions]) -> None:
    """Write ``data`` as a compressed ``.npz`` (keys ``"{name}/{field}"``), atomically.

    Through :func:`~bumarl.analysis.tables.atomic_open`: a reader never sees a half-written
    cache file.
    """
    arrays = {f"{name}/{f.name}": getattr(t, f.name) for name, t in data.items() for f in fields(t)}
    with atomic_open(path, "wb") as fh:
        np.savez_compressed(fh, **arrays)


class DataFileError(ValueError):
    """A data file that is missing, unreadable or not what it should be; the message names the
    file and what was expected."""


FIELD_DIMS = {f.name: 1 if f.name in ("episode", "step") else 2 for f in fields(Transitions)}
"""The arrays :func:`save` writes per data set (the fields of :class:`Transitions`), with their
number of dimensions."""

LAYOUTS: dict[str, dict[str, tuple[int, int]]] = {
    "lunar": {"lander": (8, 2)},
    "tag": {
        **{f"adversary_{i}": (16, N_TAG_ACTIONS) for i in range(3)},
        "agent_0": (14, N_TAG_ACTIONS),
    },
}
"""``(obs_dim, act_dim)`` of every agent's data set, per data set name."""

_EXPECTED = (
    "a compressed .npz written by bumarl (arrays '<agent>/" + "', '<agent>/".join(FIELD_DIMS) + "')"
)


def load(path: Path, *, layout: dict[str, tuple[int, int]] | None = None) -> dict[str, Transitions]:
    """Read a file written by :func:`save` (or :mod:`bumarl.dynamics.recorder`), checked.

    Raises :class:`DataFileError`, naming the file, when it is missing or cannot be read (not a
    ``.npz`` archive, truncated, holding pickled objects), when an agent lacks one of the arrays
    of :data:`FIELD_DIMS`, they differ in rows or shape or hold NaN or inf, or, with
    ``layout`` (see :data:`LAYOUTS`), when the agents or their ``(obs_dim, act_dim)`` differ.
    """
    path = Path(path)
    if not path.is_file():
        raise DataFileError(
            f"data file {path} " + ("is not a file" if path.exists() else "does not exist")
        )
    try:
        # Opened first: is_zipfile reads an unreadable file (no permission) as not a zip.
        with open(path, "rb") as f:
            is_zip = zipfile.is_zipfile(f)
    except OSError as e:
        raise DataFileError(f"cannot open data file {path}: {e.strerror or e}") from None
    if not is_zip:  # np.load would read a .npy or a pickle as something else
        raise DataFileError(
            f"data file {path} is not a readable .npz archive (truncated, or not a zip file); "
            f"expected {_EXPECTED}"
        )
    try:
        with np.load(path, allow_pickle=False) as npz:
            entries = {key: npz[key] for key in npz.files}
    except MemoryError:
        # What a damaged .npy header that declares a huge shape leads to.
        raise DataFileError(
            f"data file {path} declares an array too large to read (a damaged header?); "
            f"expected {_EXPECTED}"
        ) from None
    except (
        OSError,
        ValueError,
        EOFError,
        zipfile.BadZipFile,
        zlib.error,
        # zipfile's words for a damaged entry's flags: "encrypted", and an unknown compression
        # (NotImplementedError, a RuntimeError)
        RuntimeError,
    ) as e:
        raise DataFileError(
            f"cannot read data file {path} ({type(e).__name__}: {e}); expected {_EXPECTED}"
        ) from None
    grouped: dict[str, dict[str, np.ndarray]] = {}
    for key, array in entries.items():
        if not isinstance(array, np.ndarray):  # np.load gives an entry that is no .npy as bytes
            raise DataFileError(
                f"data file {path}: '{key}' is not a .npy array; expected {_EXPECTED}"
            )
        name, _, field = key.rpartition("/")
        grouped.setdefault(name, {})[field] = array
    if not grouped:
        raise DataFileError(f"data file {path} holds no arrays; expected {_EXPECTED}")
    for name, arrays in grouped.items():
        if not name:
            raise DataFileError(
                f"data file {path} holds the arrays {sorted(arrays)} without an agent's name; "
                f"expected {_EXPECTED}"
            )
        _check_arrays(f"data file {path}, agent {name!r}", arrays)
    if layout is not None:
        if set(grouped) != set(layout):
            raise DataFileError(
                f"data file {path} holds the agents {sorted(grouped)}; expected {sorted(layout)}"
            )
        for name, dims in layout.items():
            got = (grouped[name]["obs"].shape[1], grouped[name]["act"].shape[1])
            if got != dims:
                raise DataFileError(
                    f"data file {path}: agent {name!r} has (obs_dim, act_dim) = {got}; "
                    f"expected {dims}"
                )
    return {name: Transitions(**arrays) for name, arrays in grouped.items()}


def _check_arrays(where: str, arrays: dict[str, np.ndarray]) -> None:
    """One agent's arrays: every field, of its number of dimensions and kind, rows alike, and
    finite states and actions (a NaN would otherwise surface deep inside training)."""
    if set(arrays) != set(FIELD_DIMS):
        raise DataFileError(f"{where} holds the arrays {sorted(arrays)}; expected {_EXPECTED}")
    for field, ndim in FIELD_DIMS.items():
        a = arrays[field]
        kinds, kind_name = ("iu", "integer") if ndim == 1 else ("f", "float")
        if a.ndim != ndim or a.dtype.kind not in kinds:
            raise DataFileError(
                f"{where}: '{field}' has shape {a.shape} and dtype {a.dtype}; expected a "
                f"{ndim}-dimensional {kind_name} array"
            )
        if ndim == 2 and not np.isfinite(a).all():
            raise DataFileError(f"{where}: '{field}' holds NaN or inf; expected finite values")
    if arrays["next_obs"].shape != arrays["obs"].shape:
        raise DataFileError(
            f"{where}: 'next_obs' has shape {arrays['next_obs'].shape}; expected that of 'obs', "
            f"{arrays['obs'].shape}"
        )
    rows = {field: len(a) for field, a in arrays.items()}
    if len(set(rows.values())) != 1:
        raise DataFileError(f"{where}: the arrays differ in rows {rows}; expected one count")
    _check_chained(where, arrays)


CHAIN_RTOL, CHAIN_ATOL = 1e-5, 1e-6
"""How closely ``next_obs[i]`` must equal ``obs[i + 1]`` where row ``i + 1`` is the next step of
row ``i``'s episode (the generators and the recorder store the same float32 numbers twice)."""


def _linked(episode: np.ndarray, step: np.ndarray) -> np.ndarray:
    """``[n - 1]``: whether row ``i + 1`` is the next step of row ``i``'s episode (in int64, so
    that a narrow integer type cannot wrap a restart round into a link)."""
    episode, step = episode.astype(np.int64), step.astype(np.int64)
    return (episode[1:] == episode[:-1]) & (step[1:] == step[:-1] + 1)


def _check_chained(where: str, arrays: dict[str, np.ndarray]) -> None:
    """Rows that are consecutive steps of one episode must continue each other's state: the
    long-term objective (eq. 3.18, :func:`windows`) rolls a model through such rows and scores
    it on their states, so a file whose rows do not chain would score a rollout against states
    of another trajectory, silently."""
    episode, step = arrays["episode"], arrays["step"]
    obs, next_obs = arrays["obs"], arrays["next_obs"]
    linked = _linked(episode, step)
    close = np.isclose(next_obs[:-1], obs[1:], rtol=CHAIN_RTOL, atol=CHAIN_ATOL).all(axis=1)
    broken = np.flatnonzero(linked & ~close)
    if broken.size:
        i = int(broken[0])
        gap = float(np.abs(next_obs[i] - obs[i + 1]).max())
        raise DataFileError(
            f"{where}: row {i + 1} is step {int(step[i + 1])} of episode {int(episode[i + 1])}, "
            f"the step after row {i}, but its 'obs' differs from row {i}'s 'next_obs' by up to "
            f"{gap:.3g} ({broken.size} such rows); expected next_obs[i] == obs[i + 1] within an "
            "episode"
        )


def cache_dir() -> Path:
    """``$BUMARL_CACHE``, else ``~/.cache/bumarl``."""
    return Path(os.environ.get("BUMARL_CACHE") or Path.home() / ".cache" / "bumarl")


_GENERATORS: dict[str, tuple[Callable[[int, int], dict[str, Transitions]], int]] = {
    "lunar": (lambda n, seed: {"lander": generate_lunar(n, seed)}, LUNAR_N),
    "tag": (generate_tag, TAG_N),
}


def dataset_path(
    name: str, *, seed: int = 0, n_transitions: int | None = None, cache: Path | None = None
) -> Path:
    """Where :func:`dataset` caches ``name``: ``{cache}/data/{stem}-seed{seed}-n{n}.npz``, the
    stem :func:`file_stem` (``lunar``, ``tag-v2``)."""
    _, n = _generator(name, n_transitions)
    return (
        (cache_dir() if cache is None else Path(cache))
        / "data"
        / f"{file_stem(name)}-seed{seed}-n{n}.npz"
    )


def _generator(
    name: str, n_transitions: int | None
) -> tuple[Callable[[int, int], dict[str, Transitions]], int]:
    """The generator of data set ``name`` and the size to generate (default: the paper's)."""
    if name not in _GENERATORS:
        raise ValueError(f"unknown dataset {name!r}; allowed: {', '.join(sorted(_GENERATORS))}")
    generate, default_n = _GENERATORS[name]
    if n_transitions is not None:
        check_positive_ints(n_transitions=n_transitions)
        if n_transitions < MIN_TRANSITIONS:
            raise ValueError(
                f"n_transitions must be >= {MIN_TRANSITIONS} (a data set to split), got "
                f"{n_transitions}"
            )
    return generate, default_n if n_transitions is None else n_transitions


def cached_sizes(name: str, *, seed: int = 0, cache: Path | None = None) -> dict[int, Path]:
    """The sizes of ``name`` at ``seed`` already in the cache, each with its file."""
    folder = dataset_path(name, seed=seed, n_transitions=None, cache=cache).parent
    stem = file_stem(name)
    pattern = re.compile(rf"{re.escape(stem)}-seed{seed}-n(\d+)\.npz")
    return {
        int(m.group(1)): path
        for path in folder.glob(f"{stem}-seed{seed}-n*.npz")
        if (m := pattern.fullmatch(path.name))
    }


def dataset(
    name: str,
    *,
    seed: int = 0,
    n_transitions: int | None = None,
    cache: Path | None = None,
    regenerate: bool = False,
) -> dict[str, Transitions]:
    """The data set ``name`` (``"lunar"`` -> ``{"lander": ...}``, ``"tag"`` -> one per agent).

    Generated once and cached as :func:`dataset_path` says (``cache``
    defaults to :func:`cache_dir`, ``n`` to the dissertation's size); ``regenerate`` rebuilds
    the file. Raises :class:`DataFileError` for a cached file that is broken and
    :class:`CacheError` for a cache that cannot hold the file, before generating anything.
    """
    generate, n = _generator(name, n_transitions)
    path = dataset_path(name, seed=seed, n_transitions=n, cache=cache)
    if path.is_dir():  # neither loaded nor rebuilt: it is no file of ours
        raise CacheError(
            f"data file {path} is a folder; remove it or choose another cache folder "
            f"({_cache_source(cache)})"
        )
    if path.exists() and not regenerate:
        return load_cached(name, path, n)
    _check_writable(path, cache)  # before the minutes that generating may take
    data = generate(n, seed)
    save(path, data)
    return data


class CacheError(DataFileError):
    """The cache cannot hold a data file: a file where a folder of its path should be, a
    folder where the file should be, or a folder that cannot be written."""


def _cache_source(cache: Path | None) -> str:
    """Where the cache folder was chosen, for an error that asks for another one."""
    if cache is not None:
        return f"--cache {cache}"
    if os.environ.get("BUMARL_CACHE"):
        return f"$BUMARL_CACHE={os.environ['BUMARL_CACHE']}"
    return f"the default {cache_dir()}; set $BUMARL_CACHE to choose another"


def _check_writable(path: Path, cache: Path | None) -> None:
    """Raise :class:`CacheError` if ``path`` cannot be written (:func:`write_problem`, which
    makes its folder)."""
    problem = write_problem(path.parent, create=True)
    if problem is not None:
        raise CacheError(
            f"cannot write data file {path}: {problem}; choose another cache folder "
            f"({_cache_source(cache)})"
        )


def check_cached(
    name: str, *, seed: int = 0, n_transitions: int | None = None, cache: Path | None = None
) -> None:
    """Raise :class:`DataFileError` if the cache file that :func:`dataset` would read is there
    but broken (what a script can check before it trains, as the benchmarks do); a missing
    file is fine."""
    _, n = _generator(name, n_transitions)
    path = dataset_path(name, seed=seed, n_transitions=n, cache=cache)
    if path.exists():
        load_cached(name, path, n)


def _rebuild(name: str) -> str:
    """How to replace a broken cache file of data set ``name`` (the end of an error message)."""
    return f"bumarl data {name} --regenerate (with the same --n and --seed), or delete the file"


def load_cached(name: str, path: Path, n_transitions: int) -> dict[str, Transitions]:
    """:func:`load` of the cache file of data set ``name`` with ``n_transitions`` rows per agent,
    checked against its layout and row count; an error says how to mend the file."""
    try:
        data = load(path, layout=LAYOUTS[name])
    except DataFileError as e:
        raise DataFileError(f"{e}. Rebuild it: {_rebuild(name)}") from None
    rows = {len(t) for t in data.values()}
    if rows != {n_transitions}:
        # Likely a recording (bumarl record) put in the cache: its own size, not to be rebuilt.
        k = min(rows)
        mend = (
            f"if that is its size, rename it to {file_stem(name)}-seed<S>-n{k}.npz and pass "
            f"--set n_transitions={k} (bumarl data: --n {k})"
            if k >= MIN_TRANSITIONS
            else f"too few to use (at least {MIN_TRANSITIONS}); rebuild it: {_rebuild(name)}"
        )
        raise DataFileError(
            f"data file {path} holds {sorted(rows)} transitions per agent, not the "
            f"{n_transitions} its name says; {mend}"
        )
    return data


# ----------------------------------------------------------------------------- split, windows


def split_by_episode(data: Transitions, seed: int = 0) -> Split:
    """Split by episode: 70 % train, then the remaining 30 % split 7:3 into val and test.

    §3.5.1 divides the data so that ``N_trn : (N_val + N_tst) = 7 : 3`` and
    ``N_val : N_tst = 7 : 3``, i.e. 70 % / 21 % / 9 %. SPEC §2 applies this to episodes, not
    rows, so that no window crosses the split: the episodes are shuffled with
    ``numpy.random.default_rng(seed)`` and cut by count (rounded), so the row proportions are
    only approximately 70 / 21 / 9 where episode lengths differ; the counts are Python's
    ``round`` (half to even) of ``0.7 n`` and ``0.7 (n - n_train)``, clamped so that validation
    and test keep at least one episode each (with few episodes). Rows keep their order. The
    split depends only on the episode ids and ``seed``, so the agents of ``tag`` (which share
    episode ids) are split alike.
    """
    ids = np.unique(data.episode)
    if len(ids) < MIN_EPISODES:
        raise ValueError(f"need at least {MIN_EPISODES} episodes to split, got {len(ids)}")
    ids = np.random.default_rng(seed).permutation(ids)
    n_train = min(round(0.7 * len(ids)), len(ids) - 2)
    n_val = min(max(round(0.7 * (len(ids) - n_train)), 1), len(ids) - n_train - 1)
    parts = np.split(ids, [n_train, n_train + n_val])
    return Split(*(data.select(np.isin(data.episode, part)) for part in parts))


def windows(data: Transitions, length: int) -> tuple[np.ndarray, np.ndarray]:
    """All windows of ``length + 1`` consecutive states within one episode.

    Returns ``obs_windows [K, length + 1, obs_dim]`` (``s_t .. s_{t+length}``) and
    ``act_windows [K, length, act_dim]`` (``a_t .. a_{t+length-1}``), one window per start row
    ``i`` whose rows ``i .. i + length - 1`` are consecutive steps of one episode; the last
    state is row ``i + length - 1``'s ``next_obs``, so an episode of T rows gives
    ``T - length + 1`` windows. These are the validation windows of eq. 3.18.
    """
    if length < 1:
        raise ValueError(f"window length must be >= 1, got {length}")
    n = len(data)
    # linked[i]: row i + 1 continues row i's episode; a window needs length - 1 links in a row.
    linked = _linked(data.episode, data.step)
    links = np.concatenate([[0], np.cumsum(linked)])
    starts = np.arange(max(n - length + 1, 0))
    starts = starts[links[starts + length - 1] - links[starts] == length - 1]
    rows = starts[:, None] + np.arange(length)
    obs = np.concatenate([data.obs[rows], data.next_obs[rows[:, -1:]]], axis=1)
    return obs, data.act[rows]
