"""Independent reference of the chapter-3 data sets, compared with what ``bumarl data`` makes.

``bumarl data`` calls :func:`bumarl.dynamics.data.dataset`; the tests call it directly, with the
cache folder chosen by the documented ``$BUMARL_CACHE``, and read the cache file it writes
(``{cache}/data/{stem}-seed{S}-n{K}.npz``, the tag data's stem ``tag-v2``, as the README says).
Compared with references written here from SPEC §2, the dissertation (eq. 3.15-3.16, §3.5.1)
and the documented conventions (the docstrings of ``generate_tag``, ``_bound_override``,
``predator_action``, ``prey_action``, ``generate_lunar`` and ``split_by_episode``), not from
the code:

- tag: a rollout of MPE2 ``simple_tag_v3`` (25 steps, seeded on its first reset) with the
  predators of eq. 3.15 and the prey of eq. 3.16 (``i_min^h`` and ``i_min^v`` per axis), each
  agent's action overridden by the documented 90 % rule (three-step look-ahead by the
  agent's momentum, then a move back towards the centre along the axis furthest out); MPE2's
  discrete actions 0 no-op, 1 left, 2 right, 3 down, 4 up. Every row of every agent (obs,
  one-hot action, next obs, episode, step) must agree exactly, for two seeds. Also the file
  format (shapes, dtypes, chained episodes) and the observation layout (the predators see the
  prey's velocity and relative position; positions move by the pre-action velocity).
- lunar: the documented operator (Gymnasium's heuristic lander, continuous branch, on
  ``LunarLanderContinuous-v3``; per episode a delay ``d ~ U{1..4}``, noise ``N(0, 0.1^2)``
  then a clip to ``[-1, 1]``, lapses of ``U{3..10}`` steps with probability 0.01 per step, doing
  nothing or holding the last action; the documented order of the random draws). Its first two
  episodes must agree exactly; and, without the draws' order, the stored rows alone must show
  one delay per episode, the noise's mean and spread, the lapse rate and the lapse lengths.
- split: episodes shuffled with ``default_rng(seed)``, cut by count with Python's ``round``
  into 7:3 then 7:3 of the rest, clamped so that validation and test keep one episode each;
  whole episodes, rows in order, the agents of tag split alike; and the ``windows`` of length
  H (``T - H + 1`` per episode, none crossing an episode) matched to the rows they come from.

Mistakes put into bumarl one at a time that the comparison was shown to catch: the 90 % rule
left out, a look-ahead of one step (the next position only), the move back chosen by the sign
of the velocity instead of the position, the prey taking both offsets from the horizontally
nearest predator, a noise std of 0.12, delays from 0, a lapse probability of 0.03, holds in 30 %
of lapses instead of 50 % (the exact rerun only), the split's counts by floor instead of round,
without the clamp of the training count, or shuffled with another seed, and windows that cross
episodes. Not caught: the tie rule of eq. 3.15 (exactly equal offsets do not occur in the data).

Sizes are small (600 tag transitions per agent, 3,000 lunar ones: enough for the lunar
operator's statistics); the full-size data sets are not generated.
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from bumarl.dynamics.data import (
    Transitions,
    dataset,
    dataset_path,
    generate_tag,
    split_by_episode,
    windows,
)

FIELDS = ("obs", "act", "next_obs", "episode", "step")
TAG_LAYOUT = {"adversary_0": 16, "adversary_1": 16, "adversary_2": 16, "agent_0": 14}
N_TAG, N_LUNAR = 600, 3000

# ----------------------------------------------------------------------------- reference: tag
# MPE2 constants: World.dt, World.damping, simple_tag's agent.accel (mass 1).

NOOP, LEFT, RIGHT, DOWN, UP = range(5)
BOUND = 0.9
DT, DAMP = 0.1, 0.25
LOOKAHEAD = 3
ACCEL = {"pred": 3.0, "prey": 4.0}


def eq315(o: np.ndarray) -> int:
    """Predator i: d_{i,4} = prey position relative to i = o[12:14]."""
    dh, dv = float(o[12]), float(o[13])
    if abs(dh) >= abs(dv):
        return LEFT if dh <= 0 else RIGHT
    return DOWN if dv <= 0 else UP


def eq316(o: np.ndarray) -> int:
    """Prey: d_{4,i} = predator i relative to prey = o[8:14]; h from i_min^h, v from i_min^v."""
    rel = np.asarray(o[8:14], dtype=np.float64).reshape(3, 2)
    ih = int(np.argmin(np.abs(rel[:, 0])))
    iv = int(np.argmin(np.abs(rel[:, 1])))
    dh, dv = rel[ih, 0], rel[iv, 1]
    if abs(dh) <= abs(dv):
        return LEFT if dh > 0 else RIGHT
    return DOWN if dv > 0 else UP


def _unit(a: int) -> tuple[int, int]:
    return {NOOP: (0, 0), LEFT: (-1, 0), RIGHT: (1, 0), DOWN: (0, -1), UP: (0, 1)}[a]


def bound90(a: int, o: np.ndarray, accel: float) -> int:
    """The 90 % rule as documented: next position p1 = p + dt v (fixed); then the intended
    action now, then full braking against the motion per axis; look at positions
    p1..p_LOOKAHEAD; if any coordinate lies beyond 0.9, move along the axis furthest out (x on
    a tie) towards the centre (by the sign of p1 on that axis)."""
    v = np.array(o[0:2], dtype=np.float64)
    p = np.array(o[2:4], dtype=np.float64)
    p = p + DT * v
    p1 = p.copy()
    far = np.abs(p)
    v = (1 - DAMP) * v + DT * accel * np.array(_unit(a), dtype=np.float64)
    for _ in range(LOOKAHEAD - 1):
        p = p + DT * v
        far = np.maximum(far, np.abs(p))
        v = (1 - DAMP) * v - DT * accel * np.sign(v)
    out = far > BOUND
    if not out.any():
        return a
    ax = 0 if (out[0] and (not out[1] or far[0] >= far[1])) else 1
    s = p1[ax]
    if ax == 0:
        return LEFT if s > 0 else RIGHT
    return DOWN if s > 0 else UP


def rollout_tag(n: int, seed: int) -> dict[str, dict[str, np.ndarray]]:
    from mpe2 import simple_tag_v3

    env = simple_tag_v3.parallel_env(max_cycles=25, continuous_actions=False)
    names = list(env.possible_agents)
    data: dict[str, dict[str, list]] = {a: {f: [] for f in FIELDS} for a in names}
    ep, total, first = 0, 0, True
    while total < n:
        obs, _ = env.reset(seed=seed) if first else env.reset()
        first = False
        t = 0
        while env.agents:
            acts = {}
            for a in names:
                if a.startswith("adversary"):
                    u, acc = eq315(obs[a]), ACCEL["pred"]
                else:
                    u, acc = eq316(obs[a]), ACCEL["prey"]
                acts[a] = bound90(u, obs[a], acc)
            nxt, *_ = env.step(acts)
            for a in names:
                d = data[a]
                d["obs"].append(obs[a])
                d["act"].append(np.eye(5)[acts[a]])
                d["next_obs"].append(nxt[a])
                d["episode"].append(ep)
                d["step"].append(t)
            obs = nxt
            t += 1
        total += t
        ep += 1
    env.close()
    return {a: {k: np.asarray(v)[:n] for k, v in d.items()} for a, d in data.items()}


# ----------------------------------------------------------------------------- reference: lunar


_CONTINUOUS = SimpleNamespace(unwrapped=SimpleNamespace(continuous=True))
"""What the heuristic asks of its environment: the continuous branch."""


def heuristic_cont(s: np.ndarray) -> np.ndarray:
    """The documented operator: gymnasium.envs.box2d.lunar_lander.heuristic, continuous."""
    from gymnasium.envs.box2d.lunar_lander import heuristic

    return heuristic(_CONTINUOUS, s)


def rollout_lunar(n_episodes: int, seed: int):
    """The first episodes of the documented operator: ``(obs, act, next_obs, delay)`` each."""
    import gymnasium as gym

    env = gym.make("LunarLanderContinuous-v3")
    horizon = env.spec.max_episode_steps
    rng = np.random.default_rng(seed)
    eps = []
    for e in range(n_episodes):
        d = int(rng.integers(1, 5))
        noise = rng.normal(0.0, 0.1, size=(horizon, 2))
        start = rng.random(horizon) < 0.01
        length = rng.integers(3, 11, size=horizon)
        hold = rng.random(horizon) < 0.5
        o, _ = env.reset(seed=seed if e == 0 else None)
        seen, acts, left, holding, a = [o], [], 0, False, np.zeros(2)
        for t in range(horizon):
            if left == 0 and start[t]:
                left, holding = int(length[t]), bool(hold[t])
            if left > 0:
                left -= 1
                if not holding:
                    a = np.zeros(2)
            else:
                a = np.clip(heuristic_cont(seen[max(0, t - d)]) + noise[t], -1, 1)
            o, _, term, trunc, _ = env.step(a.astype(np.float32))
            seen.append(o)
            acts.append(a)
            if term or trunc:
                break
        s = np.asarray(seen, np.float32)
        eps.append((s[:-1], np.asarray(acts, np.float32), s[1:], d))
    env.close()
    return eps


# ----------------------------------------------------------------------------- reference: split


def my_split(episode: np.ndarray, seed: int):
    """SPEC §2 / split_by_episode's docstring: shuffle the episode ids with default_rng(seed),
    cut by count (Python's round) 7:3, then the rest 7:3, clamped so that validation and test
    keep one episode each."""
    ids = np.random.default_rng(seed).permutation(np.unique(episode))
    n = len(ids)
    n_tr = min(round(0.7 * n), n - 2)
    n_va = min(max(round(0.7 * (n - n_tr)), 1), n - n_tr - 1)
    return ids[:n_tr], ids[n_tr : n_tr + n_va], ids[n_tr + n_va :]


# ----------------------------------------------------------------------------- bumarl's data


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """A fresh cache folder, chosen through $BUMARL_CACHE as ``bumarl data`` users do."""
    path = tmp_path_factory.mktemp("bumarl_cache")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("BUMARL_CACHE", str(path))
        yield path


def _generate(name: str, n: int, seed: int, cache: Path) -> dict[str, dict[str, np.ndarray]]:
    """``bumarl data NAME --n N --seed SEED``: the cache file it writes, read with numpy."""
    made = dataset(name, seed=seed, n_transitions=n)
    path = dataset_path(name, seed=seed, n_transitions=n, cache=cache)
    assert path.is_file(), sorted(p.name for p in (cache / "data").iterdir())
    out: dict[str, dict[str, np.ndarray]] = {}
    with np.load(path, allow_pickle=False) as z:
        for k in z.files:
            a, f = k.rsplit("/", 1)
            out.setdefault(a, {})[f] = z[k]
    assert set(out) == set(made)
    for a, t in made.items():
        assert set(out[a]) == set(FIELDS)
        for f in FIELDS:
            np.testing.assert_array_equal(out[a][f], getattr(t, f), err_msg=f"{a}/{f}")
    return out


@pytest.fixture(scope="module")
def tag0(cache):
    return _generate("tag", N_TAG, 0, cache)


@pytest.fixture(scope="module")
def lunar0(cache):
    return _generate("lunar", N_LUNAR, 0, cache)


def _check_format(d, n, obs_dim, act_dim):
    assert set(d) == set(FIELDS)
    for f in ("obs", "act", "next_obs"):
        assert d[f].dtype == np.float32 and d[f].ndim == 2 and len(d[f]) == n
    assert d["obs"].shape == d["next_obs"].shape == (n, obs_dim)
    assert d["act"].shape == (n, act_dim)
    for f in ("episode", "step"):
        assert d[f].dtype == np.int64 and d[f].shape == (n,)
    ep, st = d["episode"], d["step"]
    # ids 0, 1, ... in order, each episode contiguous with steps 0..T-1
    assert ep[0] == 0 and np.all(np.diff(ep) >= 0) and np.all(np.diff(ep) <= 1)
    for e in np.unique(ep):
        assert np.array_equal(st[ep == e], np.arange((ep == e).sum()))
    same = ep[1:] == ep[:-1]
    assert np.array_equal(d["next_obs"][:-1][same], d["obs"][1:][same])  # exact chaining
    assert np.isfinite(d["obs"]).all() and np.isfinite(d["act"]).all()


# ----------------------------------------------------------------------------- tag


@pytest.mark.parametrize("seed", [0, 3])
def test_tag_matches_reference(seed, tag0):
    if seed == 0:
        got = tag0  # through dataset and its cache file
    else:  # the generator itself
        got = {a: {f: getattr(t, f) for f in FIELDS} for a, t in generate_tag(N_TAG, seed).items()}
    ref = rollout_tag(N_TAG, seed)
    assert set(got) == set(ref) == set(TAG_LAYOUT)
    for a in ref:
        for f in FIELDS:
            x, y = got[a][f], ref[a][f].astype(got[a][f].dtype)
            assert x.shape == y.shape, f"{a}/{f}: {x.shape} != {y.shape}"
            rows = np.flatnonzero(~(x == y).reshape(len(x), -1).all(1))
            assert rows.size == 0, f"{a}/{f}: first differing row {rows[0]} of {rows.size}"


def test_tag_format(tag0):
    for a, dim in TAG_LAYOUT.items():
        d = tag0[a]
        _check_format(d, N_TAG, dim, 5)
        assert np.array_equal(d["act"].sum(1), np.ones(N_TAG))  # one-hot
        assert set(np.unique(d["act"])) <= {0.0, 1.0}
        assert d["step"].max() == 24  # 25-step episodes (MPE default)
        assert np.array_equal(d["episode"], tag0["agent_0"]["episode"])  # shared ids
        # MPE2 moves by the pre-action velocity: p' = p + dt v
        np.testing.assert_allclose(
            d["next_obs"][:, 2:4], d["obs"][:, 2:4] + 0.1 * d["obs"][:, :2], atol=1e-6
        )
    prey = tag0["agent_0"]["obs"]
    for i in range(3):
        adv = tag0[f"adversary_{i}"]["obs"]
        np.testing.assert_array_equal(adv[:, 14:16], prey[:, 0:2])  # prey velocity slot
        np.testing.assert_allclose(adv[:, 12:14], prey[:, 2:4] - adv[:, 2:4], atol=1e-6)
        np.testing.assert_allclose(
            prey[:, 8 + 2 * i : 10 + 2 * i], adv[:, 2:4] - prey[:, 2:4], atol=1e-6
        )


def test_tag_bound_rule_report(tag0):
    """§3.5.1.2: "collected to keep each agent within 90% of the ... screen". Measured only
    (the rule is a look-ahead heuristic): few steps past the first five end beyond the
    screen; the fractions beyond 0.9 / 1.0 are printed."""
    for a in TAG_LAYOUT:
        p = np.abs(tag0[a]["next_obs"][:, 2:4]).max(1)
        late = tag0[a]["step"] >= 5  # away from the uniform [-1, 1]^2 start
        print(
            a,
            f">0.9: {np.mean(p > 0.9):.3f} (steps>=5: {np.mean(p[late] > 0.9):.3f}); "
            f">1.0: {np.mean(p > 1.0):.3f}",
        )
        assert np.mean(p[late] > 1.0) < 0.1


# ----------------------------------------------------------------------------- lunar


def test_lunar_format(lunar0):
    assert set(lunar0) == {"lander"}
    d = lunar0["lander"]
    _check_format(d, N_LUNAR, 8, 2)
    assert np.all(np.abs(d["act"]) <= 1.0)
    assert d["step"].max() < 1000


def test_lunar_rerun_first_episodes(lunar0):
    d = lunar0["lander"]
    for e, (o, a, o2, _) in enumerate(rollout_lunar(2, seed=0)):
        m = d["episode"] == e
        np.testing.assert_array_equal(d["obs"][m], o)
        np.testing.assert_array_equal(d["act"][m], a)
        np.testing.assert_array_equal(d["next_obs"][m], o2)


def test_lunar_operator_offline(lunar0):
    """From the stored rows alone (no order of the random draws needed): per episode one delay
    d in 1..4 explains the actions as clip(heuristic(s_{max(0, t-d)}) + N(0, 0.1^2)); the other
    rows are lapses (a = 0 exactly, or the previous action held exactly)."""
    d = lunar0["lander"]
    resid, lapse_rows, delays, runs = [], 0, [], []
    for e in np.unique(d["episode"]):
        m = d["episode"] == e
        obs, act = d["obs"][m], d["act"][m].astype(np.float64)
        n_steps = len(obs)
        hs = {
            k: np.array([heuristic_cont(obs[max(0, t - k)]) for t in range(n_steps)])
            for k in range(1, 5)
        }
        score = {k: np.median(np.abs(act - h)) for k, h in hs.items()}
        k = min(score, key=score.get)
        delays.append(k)
        zero = (act == 0).all(1)
        held = np.r_[False, (act[1:] == act[:-1]).all(1)]
        lapse = zero | held
        ok = ~lapse & (np.abs(hs[k]) < 0.7).all(1)  # away from the clip, not in a lapse
        resid.append((act - hs[k])[ok])
        lapse_rows += lapse.sum()
        # lengths of the runs of a == 0
        z = np.r_[0, zero.astype(int), 0]
        runs += list(np.flatnonzero(np.diff(z) == -1) - np.flatnonzero(np.diff(z) == 1))
    r = np.concatenate(resid)
    n = len(d["act"])
    print(
        f"noise std {r.std(0).round(4)} mean {r.mean(0).round(4)} (doc N(0, 0.1^2)); "
        f"delays {np.bincount(delays, minlength=5)[1:]} (doc U{{1..4}}); lapse rows "
        f"{lapse_rows / n:.3f}; zero-run lengths {np.bincount(runs)}"
    )
    assert np.all(np.abs(r.std(0) - 0.1) < 0.01) and np.all(np.abs(r.mean(0)) < 0.015)
    assert set(delays) <= {1, 2, 3, 4} and len(set(delays)) >= 3
    assert 0.02 < lapse_rows / n < 0.12  # ~0.01 * 6.5 / (1 + 0.01 * 6.5) = 0.06 expected
    assert min(runs) >= 3  # a "do nothing" lapse lasts 3..10 steps (lapses can chain)


# ----------------------------------------------------------------------------- split


def _split_checks(data, seed):
    t = Transitions(**data)
    sp = split_by_episode(t, seed=seed)
    again = split_by_episode(t, seed=seed)
    mine = my_split(t.episode, seed)
    parts = (sp.train, sp.val, sp.test)
    for p, q, ids in zip(parts, (again.train, again.val, again.test), mine, strict=True):
        assert len(p) > 0  # documented: one episode each at least (MIN_EPISODES = 3)
        assert np.array_equal(np.unique(p.episode), np.sort(ids))  # same as my split
        assert np.array_equal(p.episode, q.episode) and np.array_equal(p.obs, q.obs)  # stable
        # whole episodes, rows kept in order
        for e in ids:
            assert np.array_equal(p.obs[p.episode == e], t.obs[t.episode == e])
    all_ids = np.concatenate([np.unique(p.episode) for p in parts])
    assert len(all_ids) == len(np.unique(all_ids)) == len(np.unique(t.episode))  # disjoint, cover
    assert sum(len(p) for p in parts) == len(t)
    for h in (1, 10):
        for p in parts:
            ow, aw = windows(p, h)
            # count: T - H + 1 per episode
            lens = np.bincount(p.episode)[np.unique(p.episode)]
            assert len(ow) == np.maximum(lens - h + 1, 0).sum()
            # every window lies in one episode of this part: match each to rows of p
            starts = [
                i
                for i in range(len(p) - h + 1)
                if p.episode[i] == p.episode[i + h - 1] and p.step[i + h - 1] - p.step[i] == h - 1
            ]
            idx = np.asarray(starts, dtype=np.int64).reshape(-1, 1) + np.arange(h)
            np.testing.assert_array_equal(ow[:, :h], p.obs[idx])
            np.testing.assert_array_equal(ow[:, h], p.next_obs[idx[:, -1]])
            np.testing.assert_array_equal(aw, p.act[idx])
    return sp


def test_split_tag(tag0):
    for seed in (0, 7):
        splits = {a: _split_checks(tag0[a], seed) for a in TAG_LAYOUT}
        first = splits["adversary_0"]
        for a, sp in splits.items():  # bumarl splits the agents alike: the same rows per part
            for name in ("train", "val", "test"):
                p, q = getattr(sp, name), getattr(first, name)
                assert np.array_equal(p.episode, q.episode), (a, seed, name)
                assert np.array_equal(p.step, q.step), (a, seed, name)


def test_split_lunar(lunar0):
    for seed in (0, 5):
        _split_checks(lunar0["lander"], seed)


@pytest.mark.parametrize("n_ep", list(range(3, 41)))
def test_split_counts(n_ep):
    """Synthetic episodes of unequal length: my rounding rule vs bumarl's for 3..40 episodes."""
    rng = np.random.default_rng(n_ep)
    lens = rng.integers(1, 12, size=n_ep)
    ep = np.repeat(np.arange(n_ep), lens)
    st = np.concatenate([np.arange(k) for k in lens])
    obs = rng.normal(size=(len(ep), 3)).astype(np.float32)
    nxt = np.roll(obs, -1, 0)
    data = dict(
        obs=obs,
        act=np.zeros((len(ep), 1), np.float32),
        next_obs=nxt,
        episode=ep.astype(np.int64),
        step=st.astype(np.int64),
    )
    _split_checks(data, n_ep % 3)
