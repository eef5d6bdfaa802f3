"""Keyboard recorder: a person flies the lunar lander and records a data set (SPEC §2, §5 item 6).

The dissertation's lunar data were collected by a human expert (§3.5.1.1); the shipped data
come from an imperfect heuristic operator instead (:func:`bumarl.dynamics.data.generate_lunar`).
This recorder lets a person collect their own, in the format of :func:`bumarl.dynamics.data.save`
(one data set, ``"lander"``), so that it can replace the generated one: saved as
``{cache}/data/lunar-seed{S}-n{K}.npz`` (:func:`bumarl.dynamics.data.dataset_path`), ``K`` its
number of transitions, it is what a run with ``--set data_seed=S --set n_transitions=K`` reads
(the row count is checked against the name).

Keys: up arrow = main engine (full throttle), left / right arrow = left / right side engine
(push the lander left / right and turn it), Escape or closing the window = stop.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pygame

from bumarl.dynamics.data import Episode, Transitions, save


def keys_to_action(up: bool, left: bool, right: bool) -> np.ndarray:
    """Pressed arrow keys -> ``LunarLanderContinuous`` action ``[main, lateral]``.

    ``main = 1`` (full throttle) with up, else ``-1`` (off). ``lateral = -1`` fires the left
    engine (the lander is pushed left), ``+1`` the right one; both keys or neither give ``0``
    (off: the side engines fire only for ``|lateral| > 0.5``).
    """
    return np.array([1.0 if up else -1.0, float(right) - float(left)], dtype=np.float32)


HEADLESS_DRIVERS = ("offscreen", "dummy")
"""SDL video drivers that draw nowhere: SDL falls back to them when it finds no display, and
then no window opens and no key can be pressed, while the lander falls on its own."""


class NoDisplayError(RuntimeError):
    """There is no display on which a person could fly the lander."""


def check_display_driver(driver: str) -> None:
    """Raise :class:`NoDisplayError` if ``driver`` (``pygame.display.get_driver()``) shows
    no window."""
    if driver in HEADLESS_DRIVERS:
        if os.environ.get("SDL_VIDEODRIVER") == driver:
            why = f"SDL_VIDEODRIVER={driver!r} shows no window"
        else:
            why = (
                f"SDL found none and chose its {driver!r} video driver, which shows no window "
                "(is DISPLAY that of a running X server?)"
            )
        raise NoDisplayError(f"bumarl record needs a display to fly the lander: {why}")


def open_display() -> None:
    """Start pygame's display, raising :class:`NoDisplayError` (display closed again) where it
    has none to show a window on: before anything is flown, not after a flight nobody saw."""
    try:
        pygame.display.init()
    except pygame.error as e:
        raise NoDisplayError(f"bumarl record needs a display to fly the lander: {e}") from None
    try:
        check_display_driver(pygame.display.get_driver())
    except NoDisplayError:
        pygame.display.quit()
        raise


def _fly_episode(env: Any, seed: int | None) -> tuple[list[np.ndarray], list[np.ndarray], bool]:
    """One episode flown with the keyboard: its states, its actions, and whether the person
    asked to stop (Escape, closing the window, Ctrl-C), which ends it where it is."""
    states: list[np.ndarray] = []
    acts: list[np.ndarray] = []
    try:
        obs, _ = env.reset(seed=seed)  # opens the window (pygame.init)
        states.append(obs)
        while True:
            for event in pygame.event.get():
                if event.type == pygame.QUIT or (
                    event.type == pygame.KEYDOWN and event.key == pygame.K_ESCAPE
                ):
                    return states, acts, True
            keys = pygame.key.get_pressed()
            action = keys_to_action(keys[pygame.K_UP], keys[pygame.K_LEFT], keys[pygame.K_RIGHT])
            obs, _, terminated, truncated, _ = env.step(action)  # renders at the env's 50 FPS
            states.append(obs)
            acts.append(action)
            if terminated or truncated:
                return states, acts, False
    except KeyboardInterrupt:
        # Between the two appends, states is one ahead: the rows stay paired.
        return states[: len(acts) + 1], acts, True


def record_lunar(out_path: Path, episodes: int, seed: int) -> Transitions:
    """Fly ``episodes`` episodes with the keyboard and save them to ``out_path``.

    The environment is seeded with ``seed`` on its first reset. Stopping early (Escape,
    closing the window, or Ctrl-C in the terminal) keeps what was flown so far, the unfinished
    episode included (its rows are valid transitions). Returns the recorded transitions.
    Raises :class:`NoDisplayError` first if there is no display (:func:`open_display`).
    """
    open_display()
    env = gym.make("LunarLanderContinuous-v3", render_mode="human")
    recorded: list[Episode] = []
    try:
        for k in range(episodes):
            states, acts, stopped = _fly_episode(env, seed if k == 0 else None)
            if acts:
                s = np.asarray(states, dtype=np.float32)
                recorded.append((s[:-1], np.asarray(acts), s[1:]))
            if stopped:
                break
    finally:
        env.close()
    if not recorded:
        raise RuntimeError("nothing was recorded")
    data = Transitions.from_episodes(recorded)
    save(Path(out_path), {"lander": data})
    return data
