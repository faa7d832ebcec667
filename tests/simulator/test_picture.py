"""Pictures through the API: PNGs for task- and joint-space policies, and a GIF."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
from PIL import Image

from gmmbo.simulator.picture import animate_rollout, draw_rollout, marginal_ellipses
from gmmbo.simulator.policy import policy_arrays
from gmmbo.simulator.task import ReachingTask, TaskConfig


def test_png_of_a_joint_space_policy_with_profiles(tmp_path: Path):
    config = TaskConfig()
    task = ReachingTask(
        dataclasses.replace(
            config, rollout=dataclasses.replace(config.rollout, policy_space="joint")
        )
    )
    policy = task.sample_policy(np.random.default_rng(1))
    result = task.rollout(policy)
    others = [task.rollout(policy, seed=s, stochastic=True) for s in range(2)]
    path = tmp_path / "joint.png"
    fig = draw_rollout(result, policy, task.config.rollout, path, others=others, profiles=True)
    assert len(fig.axes) == 3
    with Image.open(path) as image:
        assert image.format == "PNG" and image.width > image.height
    # the ellipses sit at the hand positions of the components' joint-angle means
    mixture = policy_arrays(policy)
    centres = np.array([mean for mean, _ in marginal_ellipses(mixture, task.config.rollout)])
    assert np.linalg.norm(centres, axis=1).max() <= 1.0 + 1e-9


def test_gif_of_a_short_rollout(tmp_path: Path):
    config = TaskConfig()
    short = ReachingTask(
        dataclasses.replace(config, rollout=dataclasses.replace(config.rollout, horizon=0.2))
    )
    policy = short.example_policy()
    result = short.rollout(policy)
    path = tmp_path / "short.gif"
    animate_rollout(result, policy, short.config.rollout, path, fps=25)
    with Image.open(path) as image:
        assert image.format == "GIF"
        # 0.2 s at 25 fps, both ends included (n_frames is GIF's: PIL's stubs say ImageFile)
        assert image.n_frames == 6  # type: ignore[attr-defined]
