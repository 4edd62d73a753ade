"""Interventions: someone watching the agent takes over at any step, and their steps are demonstrations.

The paper's human "can intervene at any time the agent is executing their policy, and add this
new trajectories to the expert memory buffer". An :class:`Intervener` sees every observation and
the action the agent is about to take; it returns ``None`` to let the agent act, or its own action
to take over for that step. The trainer executes the returned action and puts that transition in
the expert buffer.

- :class:`ScriptedIntervener`: takes over while a condition on the observation holds, acting as
  a given expert would (for tests and for experiments without a person), e.g. when the lander
  tilts past a threshold, with the LunarLander heuristic: :meth:`ScriptedIntervener.lander_tilt`.
- :class:`~opfor.col.keyboard.KeyboardIntervener`: a person watches the agent in a pygame window
  and flies it while they hold the take-over key.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol, runtime_checkable

import numpy as np

from opfor.col.demonstrators import lander_heuristic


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
