"""Interventions: someone watching the agent takes over at any step, and their steps are demonstrations.

The paper's human "can intervene at any time the agent is executing their policy, and add this
new trajectories to the expert memory buffer". An :class:`Intervener` sees every observation and
the action the agent is about to take; it returns ``None`` to let the agent act, or its own action
to take over for that step. The trainer executes the returned action and puts that transition in
the expert buffer.

- :class:`ScriptedIntervener`: takes over while a condition on the observation holds, acting as
  a given expert would (for tests and for experiments without a person), e.g. when the lander
  tilts past a threshold, with the LunarLander heuristic: :meth:`ScriptedIntervener.lander_tilt`.
- :class:`KeyboardIntervener`: a person watches the agent in a pygame window and flies it
  while they hold Shift (the task's keys of ``opfor col demos --human``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Protocol, runtime_checkable

import gymnasium as gym
import numpy as np

from opfor.col.demonstrators import KeyboardWindow, lander_heuristic


@runtime_checkable
class Intervener(Protocol):
    """Watches the agent; ``act`` returns an action to take over with, or ``None`` to let it act."""

    def reset(self, obs: np.ndarray) -> None:
        """A new episode starts at ``obs``."""
        ...

    def act(self, obs: np.ndarray, agent_action: np.ndarray) -> np.ndarray | None:
        """The intervener's action for ``obs``, or ``None`` when the agent's ``agent_action`` stands."""
        ...


class ScriptedIntervener:
    """Takes over while ``when(obs)`` holds (and for ``hold`` more steps), acting as ``expert(obs)``.

    ``steps_taken_over`` counts the steps it took over since it was made (all episodes).
    """

    def __init__(
        self,
        when: Callable[[np.ndarray], bool],
        expert: Callable[[np.ndarray], np.ndarray],
        hold: int = 0,
    ):
        if hold < 0:
            raise ValueError(f"hold must be >= 0 steps, got {hold}")
        self.when = when
        self.expert = expert
        self.hold = hold
        self._left = 0
        self.steps_taken_over = 0

    @classmethod
    def lander_tilt(cls, threshold: float = 0.4, hold: int = 10) -> ScriptedIntervener:
        """On LunarLander: the heuristic takes over when the lander tilts past ``threshold`` radians."""
        return cls(lambda obs: abs(float(obs[4])) > threshold, lander_heuristic, hold)

    def reset(self, obs: np.ndarray) -> None:
        """Nothing carries over from the last episode."""
        self._left = 0

    def act(self, obs: np.ndarray, agent_action: np.ndarray) -> np.ndarray | None:
        """The expert's action while the condition holds or the hold lasts; else None."""
        if self.when(obs):
            self._left = self.hold
        elif self._left > 0:
            self._left -= 1
        else:
            return None
        self.steps_taken_over += 1
        return np.asarray(self.expert(obs), np.float32)


class KeyboardIntervener:
    """A person watches the agent fly in a pygame window and takes over while they hold Shift.

    ``env`` is the env the agent acts in, made with ``render_mode="rgb_array"``; every step the
    window shows it at the task's speed (``fps``; 0: as fast as the machine goes). While a
    take-over key is held the task's keys (:data:`~opfor.col.demonstrators.KEY_MAPS`) fly it.
    Closing the window or Esc raises :class:`~opfor.col.demonstrators.SessionClosed` (a
    ``KeyboardInterrupt``: the trainer stops as on Ctrl-C).
    """

    def __init__(
        self,
        env: gym.Env,
        fps: float | None = None,
        takeover_keys: Sequence[str] = ("left shift", "right shift"),
    ):
        self.window = KeyboardWindow(env, fps, "opfor col: hold Shift to take over")
        self.takeover = {self.window.pg.key.key_code(k) for k in takeover_keys}
        self.steps_taken_over = 0

    def reset(self, obs: np.ndarray) -> None:
        """A new episode: nothing to carry over."""

    def act(self, obs: np.ndarray, agent_action: np.ndarray) -> np.ndarray | None:
        """Show the agent; the person's action while a take-over key is held, else None."""
        taking = bool(self.window.poll() & self.takeover)
        self.window.show(
            "you have the controls" if taking else f"agent flying; hold Shift ({self.window.keys.help})"
        )
        if not taking:
            return None
        self.steps_taken_over += 1
        return self.window.action()

    def close(self) -> None:
        """Close the window."""
        self.window.close()


INTERVENERS = ("keyboard", "lander-tilt")


def make_intervener(spec: str, env: gym.Env, *, fps: float | None = None) -> Intervener:
    """The intervener a user names: ``keyboard`` (the env made with ``render_mode="rgb_array"``),
    or ``lander-tilt`` / ``lander-tilt:THRESHOLD`` (the heuristic, past THRESHOLD radians, 0.4)."""
    from opfor.col.demonstrators import is_continuous_lander
    from opfor.errors import OpforError, did_you_mean

    name, _, arg = spec.partition(":")
    if name == "keyboard" and not arg:
        return KeyboardIntervener(env, fps)
    if name == "lander-tilt":
        if not is_continuous_lander(env):
            raise OpforError("the lander-tilt intervener flies LunarLander; this task is not it")
        try:
            threshold = float(arg) if arg else 0.4
        except ValueError:
            threshold = -1.0
        if not threshold > 0:
            raise OpforError(f"lander-tilt:THRESHOLD takes a tilt in radians above 0, got '{arg}'")
        return ScriptedIntervener.lander_tilt(threshold)
    raise OpforError(
        f"unknown intervener '{spec}'{did_you_mean(name, INTERVENERS)}; use keyboard, lander-tilt "
        "or lander-tilt:THRESHOLD"
    )
