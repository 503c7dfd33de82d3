"""A scripted expert for gymnasium's ``CartPole-v1`` (Discrete actions: 0 pushes the cart left,
1 right), the first env of imitation's tutorials."""

from __future__ import annotations

from typing import cast

import numpy as np
from gymnasium import spaces
from gymnasium.envs.classic_control.cartpole import CartPoleEnv

from sb3_decil.envs.experts import ScriptedExpert

CARTPOLE_ID = "CartPole-v1"
"""gymnasium's own CartPole, for which :class:`CartPoleExpert` is registered."""

CARTPOLE_GAINS = np.array([0.05, 0.1, 1.0, 0.5])
"""Weights of ``[cart position (m), cart velocity (m/s), pole angle (rad), pole angular
velocity (rad/s)]`` in :class:`CartPoleExpert`'s rule."""


class CartPoleExpert(ScriptedExpert):
    """A linear controller: push right (action 1) when ``CARTPOLE_GAINS @ obs > 0``, else left.

    It leans the cart under a falling pole (angle and angular velocity) and, more weakly, back
    towards the centre (position and velocity), which keeps the pole up for CartPole-v1's full
    500 steps. Deterministic; its spaces are CartPole's own.
    """

    def __init__(self) -> None:
        env = CartPoleEnv()
        # CartPole's spaces: a Box of 4 and Discrete(2) (gymnasium types them Space)
        super().__init__(
            cast(spaces.Box, env.observation_space), cast(spaces.Discrete, env.action_space)
        )

    def act(self, observations: np.ndarray) -> np.ndarray:
        return (observations @ CARTPOLE_GAINS > 0).astype(np.int64)
