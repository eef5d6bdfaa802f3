"""The ball game against an independent float64 NumPy reference (SPEC §4), step by step.

The reference plays one game at a time.

Written from SPEC §4 plus the *module docstring* / documented config fields of
bumarl/envs/ball.py (no function bodies read). Conventions (source in brackets):

C1  step order: clip actions to +-max_speed, move all agents by a*dt, then loop agents 0..3
    carrying the ball state, then clip agents/ball pos/ball vel  [docstring steps 1-3]
C2  collision test on the *unclipped* moved agent positions [docstring step 3]:
    d = pb - p_i, l = |d|; vertical face iff |dy|*hw <= |dx|*hh -> l_ab = r + hw*l/|dx|,
    else l_ab = r + hh*l/|dy|; hit iff l <= l_ab  [docstring "Collision test"]
C3  response: vb' = ((1+e) ma va + (mb - e ma) vb)/(ma+mb) per axis, va = clipped action;
    then push-out pb += (l_ab - l) * d/l; no approach test [docstring "Collision response"]
C4  advance flag True: pb += vb*dt once per agent, in the colliding branch too, after the
    push-out; False: once per step after the loop [docstring "Ball advance"]
    (SPEC says "once per non-colliding agent": see MODE 'spec_noncolliding' below)
C5  walls inside the loop, after the advance: |x|>FIELD_X -> x mirrored, vx *= -0.72;
    |y|>FIELD_Y -> y mirrored, vy *= -0.8  [docstring "Walls"]
    GUESS (undocumented): with advance flag False, walls are applied again after the
    once-per-step advance (WALLS_AFTER_FINAL_ADVANCE); x test before y test.
C6  agent clip: x in [lo+w/2, hi-w/2], y in [-1+h/2, 1-h/2]; ball pos to field; ball vel
    +-ball_speed_max [docstring step 3]
C7  reward [+bx/2, +bx/2, -bx/2, -bx/2] on the post-step (clipped) ball_x [SPEC]
C8  terminated = |bx| > end_x (post-clip); truncated = t >= max_steps
    GUESS (undocumented): when both happen on the same step only `terminated` is True
    (truncated = t >= max_steps and not terminated); bumarl does this. Flag
    trunc_with_term=True gives the other reading (both True).
C9  start: agents at strip centres (-1.5,-0.5,.5,1.5), y 0; ball (0, y0) at rest [SPEC, docstring]
C10 done game frozen, reward 0 [BallGame docstring]
GUESS (undocumented): l == 0 (ball centre on agent centre) -> treated as vertical face,
    push-out direction +x (the original's atan2(0,0)=0). Avoided in the random tests.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bumarl.envs.ball import BallConfig, BallGame, ball_v0

DT = 0.02
FIELD = np.array([2.0, 1.0])
X_RANGES = np.array([(-2.0, -1.0), (-1.0, 0.0), (0.0, 1.0), (1.0, 2.0)])
SIZES = np.array([(0.1, 0.5), (0.1, 0.5), (0.1, 0.1), (0.1, 0.1)])
START_X = X_RANGES.mean(axis=1)
SIGN = np.array([1.0, 1.0, -1.0, -1.0])


class RefBall:
    def __init__(
        self,
        advance_per_agent=True,
        mode="docstring",
        walls_after_final=True,
        max_steps=100,
        end_x=1.8,
        trunc_with_term=False,
        max_speed=5.0,
        ball_speed_max=1.5,
        e=0.8,
        e_wall_x=0.72,
        r=0.06,
        ma=1.0,
        mb=0.01,
        dt=DT,
    ):
        self.adv = advance_per_agent
        self.trunc_with_term = trunc_with_term
        self.mode = mode  # 'docstring' | 'spec_noncolliding'
        self.walls_after_final = walls_after_final
        self.max_steps, self.end_x, self.max_speed = max_steps, end_x, max_speed
        self.vmax, self.e, self.ewx, self.r = ball_speed_max, e, e_wall_x, r
        self.ma, self.mb, self.dt = ma, mb, dt

    def reset(self, ball_y):
        self.pos = np.stack([START_X, np.zeros(4)], axis=1).astype(np.float64)
        self.pb = np.array([0.0, float(ball_y)])
        self.vb = np.zeros(2)
        self.t = 0
        self.terminated = self.truncated = False
        self.hits = []
        self.walls = []
        return self.obs()

    def set_state(self, pos, pb, vb, t=0):
        self.pos = np.array(pos, dtype=np.float64).reshape(4, 2).copy()
        self.pb = np.array(pb, dtype=np.float64).copy()
        self.vb = np.array(vb, dtype=np.float64).copy()
        self.t = int(t)
        self.terminated = self.truncated = False
        self.hits, self.walls = [], []

    @property
    def done(self):
        return self.terminated or self.truncated

    def obs(self):
        o = np.zeros((4, 6))
        for i in range(4):
            o[i, 0:2] = self.pos[i]
            o[i, 2:4] = self.pb
            o[i, 4:6] = self.vb
        return o

    def _walls(self, pb, vb):
        if abs(pb[0]) > FIELD[0]:
            self.walls.append("x")
            s = np.sign(pb[0])
            pb[0] = 2.0 * s * FIELD[0] - pb[0]
            vb[0] = -vb[0] * self.ewx
        if abs(pb[1]) > FIELD[1]:
            self.walls.append("y")
            s = np.sign(pb[1])
            pb[1] = 2.0 * s * FIELD[1] - pb[1]
            vb[1] = -vb[1] * self.e

    def step(self, actions):
        actions = np.asarray(actions, dtype=np.float64).reshape(4, 2)
        if self.done:
            return self.obs(), np.zeros(4), True
        a = np.clip(actions, -self.max_speed, self.max_speed)
        pos = self.pos + a * self.dt
        pb, vb = self.pb.copy(), self.vb.copy()
        hits = []
        self.walls = []
        for i in range(4):
            hw, hh = SIZES[i] / 2.0
            d = pb - pos[i]
            l = float(np.hypot(d[0], d[1]))  # noqa: E741 (the original's and SPEC's name)
            if l == 0.0:
                l_ab, u = self.r + hw, np.array([1.0, 0.0])
            else:
                cos, sin = abs(d[0]) / l, abs(d[1]) / l
                l_ab = self.r + (hw / cos if abs(d[1]) * hw <= abs(d[0]) * hh else hh / sin)
                u = d / l
            hit = l <= l_ab
            hits.append(hit)
            if hit:
                vb = ((1 + self.e) * self.ma * a[i] + (self.mb - self.e * self.ma) * vb) / (
                    self.ma + self.mb
                )
                pb = pb + (l_ab - l) * u
                if self.adv and self.mode == "docstring":
                    pb = pb + vb * self.dt
            elif self.adv:
                pb = pb + vb * self.dt
            self._walls(pb, vb)
        if not self.adv:
            pb = pb + vb * self.dt
            if self.walls_after_final:
                self._walls(pb, vb)
        for i in range(4):
            w, h = SIZES[i]
            pos[i, 0] = np.clip(pos[i, 0], X_RANGES[i, 0] + w / 2, X_RANGES[i, 1] - w / 2)
            pos[i, 1] = np.clip(pos[i, 1], -FIELD[1] + h / 2, FIELD[1] - h / 2)
        pb = np.clip(pb, -FIELD, FIELD)
        vb = np.clip(vb, -self.vmax, self.vmax)
        self.pos, self.pb, self.vb = pos, pb, vb
        self.t += 1
        self.hits = hits
        rew = SIGN * pb[0] / 2.0
        self.terminated = bool(abs(pb[0]) > self.end_x)
        self.truncated = bool(self.t >= self.max_steps) and (
            self.trunc_with_term or not self.terminated
        )
        return self.obs(), rew, self.done


# -- comparison drivers ---
ONE_STEP_TOL = 1e-12  # ref re-synced to the core's state every step
FREE_TOL = 1e-8  # free-running trajectories (rounding grows through collisions)


def chase_actions(rng, obs, kind):
    """obs [4, 6] -> actions [4, 2]; mixes ball chasing (collisions), huge and wall pushes."""
    pos, pb = obs[:, 0:2], obs[0, 2:4]
    if kind == 0:  # chase the ball hard, beyond +-5
        a = 40.0 * (pb - pos) + rng.normal(0, 3, (4, 2))
    elif kind == 1:  # uniform beyond the clip
        a = rng.uniform(-12, 12, (4, 2))
    elif kind == 2:  # pushed against the strip limits
        a = np.sign(rng.normal(size=(4, 2))) * rng.uniform(5, 50, (4, 2))
    elif kind == 3:  # left team pushes +x, right team -x, aimed at the ball in y
        a = np.stack(
            [
                np.array([30.0, -30.0])[[0, 0, 1, 1]] * rng.uniform(0.2, 1, 4),
                40 * (pb[1] - pos[:, 1]),
            ],
            axis=1,
        )
    else:  # nearly passive (episodes reach truncation)
        a = rng.normal(0, 0.3, (4, 2))
    return a


class Stats:
    def __init__(self):
        self.hits = np.zeros(4, int)
        self.term = self.trunc = self.strip_clip = 0
        self.multi_hit = self.wall_x = self.wall_y = self.frozen_checked = 0


def _maxerr(a, b):
    return float(np.max(np.abs(np.asarray(a, float) - np.asarray(b, float))))


def run_core_vs_ref(
    advance,
    seeds,
    episodes,
    resync,
    walls_after_final=True,
    mode="docstring",
    setups=None,
    passive_every=3,
):
    """One batch of len(seeds) float64 games for `episodes` episodes, each game vs its own ref.

    Returns (None, stats) on agreement, else (message of the first differing step, stats)."""
    B = len(seeds)
    g = BallGame(B, BallConfig(advance_ball_per_agent=advance), dtype=torch.float64)
    refs = [
        RefBall(advance_per_agent=advance, mode=mode, walls_after_final=walls_after_final)
        for _ in range(B)
    ]
    rng = np.random.default_rng(seeds[0] + 1000 * advance)
    st = Stats()
    tol = ONE_STEP_TOL if resync else FREE_TOL
    for ep in range(episodes):
        obs = g.reset(seeds=[s * 100 + ep for s in seeds]).numpy()
        for b in range(B):
            y0 = obs[b, 0, 3]
            assert -1.0 <= y0 <= 1.0
            assert _maxerr(obs[b], refs[b].reset(y0)) == 0.0, "reset observation differs"
        first = None
        if setups is not None and ep < len(setups):
            first = np.zeros((B, 4, 2))
            for b in range(B):
                pos, pb, vb, t0, a0 = setups[ep][b % len(setups[ep])]
                first[b] = a0
                g.agent_pos[b] = torch.tensor(pos, dtype=torch.float64)
                g.ball_pos[b] = torch.tensor(pb, dtype=torch.float64)
                g.ball_vel[b] = torch.tensor(vb, dtype=torch.float64)
                g.t[b] = t0
                refs[b].set_state(pos, pb, vb, t0)
            obs = g._obs().numpy()
        kinds = [4 if (ep + b) % passive_every == 0 else int(rng.integers(4)) for b in range(B)]
        for t in range(110):
            acts = np.stack(
                [
                    chase_actions(
                        rng, obs[b], kinds[b] if kinds[b] == 4 else (kinds[b] + t // 7) % 4
                    )
                    for b in range(B)
                ]
            )
            if t == 0 and first is not None:
                acts = first
            if resync:
                for b in range(B):
                    if not refs[b].done:
                        refs[b].set_state(
                            g.agent_pos[b].numpy(),
                            g.ball_pos[b].numpy(),
                            g.ball_vel[b].numpy(),
                            int(g.t[b]),
                        )
            before = [(r.pos.copy(), r.pb.copy(), r.vb.copy(), r.t) for r in refs]
            obs_c, rew_c, done_c = (x.numpy() for x in g.step(acts))
            for b in range(B):
                r = refs[b]
                was_done = r.done
                ro, rr, rd = r.step(acts[b])
                eo, er = _maxerr(obs_c[b], ro), _maxerr(rew_c[b], rr)
                msgs = []
                if eo > tol:
                    msgs.append(
                        f"obs max|diff|={eo:.3e}\n core={obs_c[b].tolist()}\n ref ={ro.tolist()}"
                    )
                if er > tol:
                    msgs.append(
                        f"reward max|diff|={er:.3e} core={rew_c[b].tolist()} ref={rr.tolist()}"
                    )
                for nm, c, x in (
                    ("done", bool(done_c[b]), rd),
                    ("terminated", bool(g.terminated[b]), r.terminated),
                    ("truncated", bool(g.truncated[b]), r.truncated),
                ):
                    if c != x:
                        msgs.append(f"{nm}: core={c} ref={x}")
                if msgs:
                    p, pb, vb, tt = before[b]
                    return (
                        f"DIFF advance={advance} resync={resync} game={b} reset-seed="
                        f"{seeds[b] * 100 + ep} episode={ep} step-in-episode={t} (t before={tt})\n"
                        f" state before: agent_pos={p.tolist()}\n ball_pos={pb.tolist()}"
                        f" ball_vel={vb.tolist()}\n actions={acts[b].tolist()}\n"
                        f" ref hits={[bool(h) for h in r.hits]} ref walls={r.walls}\n"
                        + "\n".join(msgs)
                    ), st
                if was_done:
                    st.frozen_checked += 1
                    continue
                st.hits += np.array(r.hits, int)
                st.multi_hit += sum(r.hits) > 1
                st.wall_x += r.walls.count("x")
                st.wall_y += r.walls.count("y")
                free = before[b][0] + np.clip(acts[b], -5, 5) * 0.02
                st.strip_clip += bool(np.any(np.abs(free - r.pos) > 1e-12))
                st.term += r.terminated and not r.truncated
                st.trunc += r.truncated and not r.terminated
            obs = obs_c
            if done_c.all():
                break
        assert all(r.done for r in refs), "episode did not end within 110 steps"
    return None, st


C = [[-1.5, 0.0], [-0.5, 0.0], [0.5, 0.0], [1.5, 0.0]]


def _a(**kw):
    a = np.zeros((4, 2))
    for k, v in kw.items():
        a[int(k[1])] = v
    return a


def setups():
    """Hand-made states (pos, ball_pos, ball_vel, t, first actions): ball against paddles and
    squares, near the y-walls and x-walls, and one ending by termination and truncation at once."""
    return [
        [  # ball resting against agent 1's right face; agent 3 knocks the ball into the x-wall
            (C, [-0.5 + 0.05 + 0.06 - 0.01, 0.1], [0.0, 0.0], 0, _a(a1=[3.0, 0.0])),
            (
                [[-1.5, 0], [-0.5, 0], [0.5, 0], [1.68, 0.0]],
                [1.79, 0.0],
                [1.5, 0.0],
                0,
                _a(a3=[9.0, 0.0]),
            ),
        ],
        [  # ball flying into the top wall; ball at a paddle corner
            (C, [0.3, 0.97], [0.5, 1.5], 0, _a(a2=[-2.0, 20.0])),
            (C, [-0.5 + 0.05 + 0.03, 0.25 + 0.03], [-1.0, -1.0], 0, _a(a1=[4.0, 4.0])),
        ],
        [  # agent 0 smashes the ball into the left x-wall (4 advances after the hit); and
            # termination and truncation on the same step (t 99 -> 100)
            (
                [[-1.66, -0.7], [-0.5, 0], [0.5, 0], [1.5, 0]],
                [-1.75, -0.7],
                [-1.5, -1.5],
                0,
                _a(a0=[-7.0, -1.0]),
            ),
            (C, [1.79, 0.5], [1.5, 0.0], 99, _a()),
        ],
        [  # ball embedded in agent 2 (deep overlap); ball on agent 3's top face with t=98
            (C, [0.52, 0.01], [0.0, 0.0], 0, _a(a2=[1.0, 1.0])),
            (C, [1.5, 0.05 + 0.06 - 0.001], [0.0, -1.0], 98, _a(a3=[0.0, 6.0])),
        ],
        [  # ball in a bottom corner region pushed by agent 1 down-left into both walls
            (
                [[-1.5, 0], [-0.92, -0.75], [0.5, 0], [1.5, 0]],
                [-0.97, -0.97],
                [-1.5, -1.5],
                0,
                _a(a1=[-5.0, -5.0]),
            ),
            (
                [[-1.5, 0], [-0.5, 0], [0.5, 0], [1.5, 0.9]],
                [1.5, 0.99],
                [0.0, 1.5],
                0,
                _a(a3=[0.0, 30.0]),
            ),
        ],
    ]


def run_facade(advance, seeds, episodes):
    """ball_v0 (float32 inside) vs a float32 BallGame(1) (bitwise) and vs the ref (one step from
    the facade's own state, tolerance 1e-5 for float32). Returns None on agreement, else the
    message of the first difference."""
    rng = np.random.default_rng(7)
    env = ball_v0(advance_ball_per_agent=advance)
    core = BallGame(1, BallConfig(advance_ball_per_agent=advance))
    ref = RefBall(advance_per_agent=advance)
    for s in seeds:
        for ep in range(episodes):
            obs, _ = env.reset(seed=s * 10 + ep)
            oc = core.reset(seeds=[s * 10 + ep]).numpy()[0]
            o = np.stack([obs[f"agent_{i}"] for i in range(4)])
            if not np.array_equal(o, oc):
                return f"facade reset obs != core reset obs (seed {s * 10 + ep}):\n{o}\n{oc}"
            passive = ep % 3 == 2
            for t in range(110):
                a = chase_actions(rng, o.astype(np.float64), 4 if passive else (t // 5) % 4)
                ref.set_state(o[:, 0:2], o[0, 2:4], o[0, 4:6], t=t)
                ro, rr, _ = ref.step(a)
                obs, rew, term, trunc, _ = env.step(
                    {f"agent_{i}": a[i].astype(np.float32) for i in range(4)}
                )
                oc2, rc, _ = core.step(torch.tensor(a[None], dtype=torch.float32))
                o2 = np.stack([obs[f"agent_{i}"] for i in range(4)])
                r2 = np.array([rew[f"agent_{i}"] for i in range(4)])
                tm = [term[f"agent_{i}"] for i in range(4)]
                tr = [trunc[f"agent_{i}"] for i in range(4)]
                if not (
                    np.array_equal(o2, oc2.numpy()[0]) and np.allclose(r2, rc.numpy()[0], 0, 1e-7)
                ):
                    return (
                        f"facade vs core(float32) seed={s} ep={ep} t={t}\n{o2}\n{oc2.numpy()[0]}"
                        f"\n{r2} {rc.numpy()[0]}"
                    )
                e = max(_maxerr(o2, ro), _maxerr(r2, rr))
                if e > 1e-5:
                    return (
                        f"facade vs ref one-step seed={s} ep={ep} t={t} err={e:.3e}\n"
                        f" state={o.tolist()}\n a={a.tolist()}\n facade={o2.tolist()}\n"
                        f" ref={ro.tolist()}\n rew facade={r2} ref={rr}"
                    )
                if tm != [ref.terminated] * 4 or tr != [ref.truncated] * 4:
                    return (
                        f"facade term/trunc {tm} {tr} vs ref {ref.terminated} {ref.truncated} t={t}"
                    )
                o = o2
                if ref.done:
                    if env.agents:
                        return f"agents not removed at episode end: {env.agents}"
                    break
            else:
                return "facade episode did not end"
    # termination and truncation on the same step, through the facade
    env.reset(seed=5)
    env.game.ball_pos[0] = torch.tensor([1.79, 0.5])
    env.game.ball_vel[0] = torch.tensor([1.5, 0.0])
    env.game.t[0] = 99
    _, rew, term, trunc, _ = env.step({f"agent_{i}": np.zeros(2, np.float32) for i in range(4)})
    ref.set_state(np.array([[-1.5, 0], [-0.5, 0], [0.5, 0], [1.5, 0]]), [1.79, 0.5], [1.5, 0.0], 99)
    ref.step(np.zeros((4, 2)))
    if (
        list(term.values()) != [ref.terminated] * 4
        or list(trunc.values()) != [ref.truncated] * 4
        or env.agents
    ):
        return f"facade term+trunc step: term={term} trunc={trunc} agents={env.agents}"
    return None


# -- tests ---
@pytest.mark.parametrize("advance", [True, False])
def test_core_matches_reference_random(advance):
    msg, st = run_core_vs_ref(advance, seeds=[0, 1, 2, 3, 4, 5], episodes=4, resync=False)
    assert msg is None, msg
    assert st.hits.min() > 0 and st.multi_hit > 0 and st.wall_y > 0  # collisions did happen
    assert st.term > 0 and st.trunc > 0 and st.frozen_checked > 0 and st.strip_clip > 0


@pytest.mark.parametrize("advance", [True, False])
def test_core_matches_reference_one_step(advance):
    msg, _ = run_core_vs_ref(advance, seeds=[6, 7, 8], episodes=3, resync=True)
    assert msg is None, msg


@pytest.mark.parametrize("advance", [True, False])
def test_core_matches_reference_setups(advance):
    msg, st = run_core_vs_ref(advance, seeds=[11, 12], episodes=5, resync=False, setups=setups())
    assert msg is None, msg
    assert st.wall_x > 0 and st.wall_y > 0


@pytest.mark.parametrize("advance", [True, False])
def test_facade_matches_core_and_reference(advance):
    msg = run_facade(advance, seeds=[1, 2], episodes=3)
    assert msg is None, msg


def test_reference_discriminates():
    """The comparison is sensitive to the two conventions SPEC leaves open."""
    msg, _ = run_core_vs_ref(
        True, seeds=[0, 1, 2, 3, 4], episodes=2, resync=True, mode="spec_noncolliding"
    )
    assert msg is not None
    msg, _ = run_core_vs_ref(
        False, seeds=[0, 1, 2, 3, 4], episodes=2, resync=True, walls_after_final=False
    )
    assert msg is not None


def test_ball_start_height_uniform():
    g = BallGame(4000, dtype=torch.float64)
    y = g.reset(seeds=list(range(4000)))[:, 0, 3].numpy()
    assert np.all(np.abs(y) <= 1.0)
    assert abs(y.mean()) < 0.05 and abs(y.var() - 1 / 3) < 0.03
    assert y.min() < -0.99 and y.max() > 0.99
