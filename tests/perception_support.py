"""Shared by the perception tests: a tiny, untrained backbone on the env's own camera."""

from __future__ import annotations

import gymnasium as gym
import torch

import vlapro_envs  # noqa: F401
from vlapro_envs.policies.perception import Perception, PerceptionConfig
from vlapro_envs.rendering import camera_geometry

ENV = "VLAPro/pick-place-v0"


def tiny_backbone(size: int = 64, crop=(8, 8, 48, 48), seed: int = 0) -> Perception:
    """An untrained camera-readout backbone (object, goal, gripper) on ``corner2`` at ``size`` px, cropped."""
    env = gym.make(ENV)
    env.reset(seed=0)
    mw = env.unwrapped.unwrapped_metaworld
    geometry = camera_geometry(mw.model, mw.data, "corner2", size, crop)
    env.close()
    torch.manual_seed(seed)
    return Perception(PerceptionConfig(width=8, hidden=16, targets=("obj", "goal", "grip"), camera=geometry.to_dict()))
