"""Gymnasium environments of the GAMPS experiments, registered on import.

- ``gamps/TwoAreasGridworld-v0`` (SPEC §2), dynamics in :mod:`envs.gridworld`;
- ``gamps/Minigolf-v0`` (SPEC §3), dynamics in :mod:`envs.minigolf`.
"""

from __future__ import annotations

import gymnasium as gym

GRIDWORLD_ID = "gamps/TwoAreasGridworld-v0"
MINIGOLF_ID = "gamps/Minigolf-v0"


def _register() -> None:
    from envs import gridworld

    if GRIDWORLD_ID not in gym.registry:
        gym.register(
            id=GRIDWORLD_ID,
            entry_point="envs.gridworld:TwoAreasGridworldEnv",
            max_episode_steps=gridworld.HORIZON,
        )
    if MINIGOLF_ID not in gym.registry:
        gym.register(id=MINIGOLF_ID, entry_point="envs.minigolf:MinigolfEnv", max_episode_steps=20)


_register()
