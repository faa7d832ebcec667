"""Pictures of rollouts in the style of the paper's Fig. 3 (left), and an optional GIF.

The plane with the arm's workspace, each component's (x, y) marginal as a 2-sigma ellipse
(one colour per component, with its mean box from the space when given), hand trajectories
of other rollouts in gray, the deterministic one in black, the arm at a few poses and the
reference point ``x_hat``. Drawn on matplotlib's Agg canvas without pyplot, so no screen and
no global backend state are needed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.artist import Artist
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Ellipse, Rectangle

from gmmbo.client.schema import SpaceSpec
from gmmbo.simulator.gmr import condition
from gmmbo.simulator.kinematics import FloatArray, forward_kinematics, jacobian, joint_positions
from gmmbo.simulator.policy import MixtureArrays, PolicyLike, policy_arrays
from gmmbo.simulator.rollout import RolloutConfig, RolloutResult

_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown")


def component_colour(k: int) -> str:
    """The colour of component ``k`` (0-based) in every picture."""
    return _COLOURS[k % len(_COLOURS)]


def marginal_ellipses(
    mixture: MixtureArrays, config: RolloutConfig
) -> list[tuple[FloatArray, FloatArray]]:
    """Each component's hand-space mean (``2``) and covariance (``2 x 2``).

    For a task-space policy, the (x, y) marginal; for a joint-space policy, the forward
    kinematics of the mean with the covariance pushed through the Jacobian (linearised).
    """
    out = []
    for k in range(mixture.n_components):
        mean, cov = mixture.means[k, 1:3], mixture.covariances[k, 1:3, 1:3]
        if config.policy_space == "joint":
            lengths = config.arm.lengths
            jac = jacobian(mean, lengths)
            mean = forward_kinematics(mean, lengths, config.arm.base)
            cov = jac @ cov @ jac.T
        out.append((np.asarray(mean, dtype=np.float64), np.asarray(cov, dtype=np.float64)))
    return out


def _ellipse(mean: FloatArray, cov: FloatArray, n_std: float, **style: object) -> Ellipse:
    eigenvalues, eigenvectors = np.linalg.eigh(cov)
    eigenvalues = np.maximum(eigenvalues, 0.0)
    angle = math.degrees(math.atan2(eigenvectors[1, 1], eigenvectors[0, 1]))
    width, height = 2 * n_std * np.sqrt(eigenvalues[::-1])
    return Ellipse(
        (float(mean[0]), float(mean[1])), float(width), float(height), angle=angle, **style
    )  # type: ignore[arg-type]


def _draw_arm(
    ax: Axes, q: FloatArray, config: RolloutConfig, alpha: float, label: str | None = None
) -> None:
    points = joint_positions(q, config.arm.lengths, config.arm.base)
    ax.plot(
        points[:, 0],
        points[:, 1],
        "-",
        color="0.25",
        lw=5,
        alpha=alpha,
        solid_capstyle="round",
        zorder=4,
        label=label,
    )
    ax.plot(points[:2, 0], points[:2, 1], "o", color="0.1", ms=5, alpha=alpha, zorder=5)


def draw_scene(
    ax: Axes,
    result: RolloutResult | None,
    policy: PolicyLike,
    config: RolloutConfig,
    *,
    others: Sequence[RolloutResult] = (),
    space: SpaceSpec | None = None,
    n_poses: int = 5,
    upto: int | None = None,
) -> None:
    """Draw the scene on ``ax`` (see the module docstring).

    Args:
        ax: the axes.
        result: the highlighted (usually deterministic) rollout, or ``None``.
        policy: the policy whose components are drawn.
        config: the rollout configuration (arm geometry, ``x_hat``).
        others: further rollouts drawn in gray (stochastic rollouts, random policies).
        space: when given (and a task-space policy), each component's mean box.
        n_poses: arm poses drawn along ``result``, evenly spaced in time.
        upto: draw ``result`` only up to this control step (for animations): the path so
            far and the arm at that step instead of ``n_poses`` poses.
    """
    mixture = policy_arrays(policy)
    arm = config.arm
    ax.add_patch(
        Circle(arm.base, arm.reach, fill=False, ls="--", lw=0.8, color="0.6", label="reach")
    )
    ax.plot(*arm.base, "ks", ms=8, zorder=6, label="shoulder")
    if space is not None and config.policy_space == "task":
        for k, box in enumerate(space.mean_bounds_per_component() or []):
            (x0, x1), (y0, y1) = box[1], box[2]
            ax.add_patch(
                Rectangle(
                    (x0, y0),
                    x1 - x0,
                    y1 - y0,
                    fill=False,
                    ls=":",
                    lw=1.0,
                    color=component_colour(k),
                    label="mean boxes" if k == 0 else None,
                )
            )
    for k, (mean, cov) in enumerate(marginal_ellipses(mixture, config)):
        colour = component_colour(k)
        label = f"component {k + 1} (2σ), t = {mixture.means[k, 0]:.2f} s"
        ax.add_patch(_ellipse(mean, cov, 2.0, color=colour, alpha=0.35, lw=0, label=label))
        ax.plot(*mean, "+", color=colour, ms=9, mew=2)
    for i, other in enumerate(others):
        ax.plot(
            other.hand[:, 0],
            other.hand[:, 1],
            color="0.55",
            lw=0.8,
            alpha=0.6,
            label="other rollouts" if i == 0 else None,
        )
    if result is not None:
        stop = result.hand.shape[0] if upto is None else upto + 1
        ax.plot(
            result.hand_reference[:stop, 0],
            result.hand_reference[:stop, 1],
            "--",
            color="0.2",
            lw=0.9,
            label="reference",
        )
        ax.plot(result.hand[:stop, 0], result.hand[:stop, 1], color="k", lw=2.0, label="rollout")
        if upto is None:
            steps = np.linspace(0, result.q.shape[0] - 1, max(n_poses, 1)).round().astype(int)
            for j, step in enumerate(steps):
                alpha = 0.25 + 0.75 * (j + 1) / len(steps)
                pose = "arm (fainter: earlier)" if j == 0 else None
                _draw_arm(ax, result.q[step], config, alpha=alpha, label=pose)
        else:
            _draw_arm(ax, result.q[upto], config, alpha=1.0, label="arm")
    target = r"target $\hat{x}$"
    ax.plot(*config.target, "*", color="crimson", ms=16, mec="k", zorder=7, label=target)
    reach = arm.reach
    bx, by = arm.base
    ax.set_xlim(bx - 0.55 * reach, bx + 1.15 * reach)
    ax.set_ylim(by - 0.85 * reach, by + 0.95 * reach)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(True, lw=0.3, alpha=0.5)


def _new_figure(size: tuple[float, float]) -> Figure:
    fig = Figure(figsize=size, dpi=110, layout="constrained")
    FigureCanvasAgg(fig)  # attaches the Agg canvas: no pyplot, no screen
    return fig


def draw_rollout(
    result: RolloutResult,
    policy: PolicyLike,
    config: RolloutConfig,
    path: str | Path | None = None,
    *,
    others: Sequence[RolloutResult] = (),
    space: SpaceSpec | None = None,
    n_poses: int = 5,
    title: str | None = None,
    profiles: bool = False,
) -> Figure:
    """Draw one rollout of ``policy`` (plus gray ``others``) and save it as a PNG.

    Args:
        result: the highlighted rollout.
        policy: its policy (components drawn as ellipses).
        config: the rollout configuration.
        path: where to write the PNG (``None``: only return the figure).
        others: more rollouts, drawn in gray.
        space: draws each component's mean box when given.
        n_poses: how many arm poses to draw.
        title: the axes title (default: f1 and f2 of ``result``).
        profiles: add a column with ``det(J^T J)`` and the distance to ``x_hat`` over time.

    Returns:
        The matplotlib figure.
    """
    fig = _new_figure((10.5, 6.2) if profiles else (6.4, 6.8))
    if profiles:
        grid = fig.add_gridspec(2, 2, width_ratios=(1.35, 1.0))
        ax = fig.add_subplot(grid[:, 0])
        ax_w, ax_d = fig.add_subplot(grid[0, 1]), fig.add_subplot(grid[1, 1])
        target = np.asarray(config.target)
        for i, run in enumerate([*others, result]):
            last = i == len(others)
            style = {"color": "k", "lw": 1.8} if last else {"color": "0.6", "lw": 0.7, "alpha": 0.6}
            ax_w.plot(run.t, run.manipulability, **style)  # type: ignore[arg-type]
            ax_d.plot(run.t, np.linalg.norm(run.hand - target, axis=1), **style)  # type: ignore[arg-type]
        mixture = policy_arrays(policy)
        for a in (ax_w, ax_d):
            for k in range(mixture.n_components):
                a.axvline(mixture.means[k, 0], color=component_colour(k), lw=1.2, alpha=0.8)
            a.grid(True, lw=0.3, alpha=0.5)
        ax_w.set_ylabel(r"$\det(J^\top J)$")
        ax_w.set_title(r"$f_1 = \min_t \det(J_t^\top J_t)$", fontsize=10)
        ax_d.set_ylabel(r"$\|x_t - \hat{x}\|$ [m]")
        ax_d.set_xlabel("t [s]")
        ax_d.set_title(r"$f_2 = \|x_T - \hat{x}\|$", fontsize=10)
    else:
        ax = fig.add_subplot()
    draw_scene(ax, result, policy, config, others=others, space=space, n_poses=n_poses)
    ax.set_title(
        title if title is not None else f"f1 = {result.f1:.4f}, f2 = {result.f2:.3f} m", fontsize=10
    )
    # Below the plane, where it hides nothing.
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.09), ncols=3, fontsize=7)
    if path is not None:
        fig.savefig(path)
    return fig


def draw_demonstrations(
    demonstrations: Sequence[FloatArray],
    policy: PolicyLike,
    path: str | Path | None = None,
    *,
    n_grid: int = 200,
    title: str | None = None,
) -> Figure:
    """Draw demonstrations, the GMM fitted to them and its GMR reference, and save a PNG.

    Rows are ``(t, z_1, …, z_O)``. With ``O ≥ 2`` the left panel is the ``(z_1, z_2)``
    plane: the demonstrations in gray, each component's marginal as a 2-sigma ellipse and the
    reference (GMR's conditional mean over ``t``) in black. The right column has each output
    over time: the demonstrations, the reference and its ±2σ band (the conditional mixture's
    total covariance), and the component means as vertical lines.

    Args:
        demonstrations: each an ``n_i x (1 + O)`` array.
        policy: the fitted mixture over the same ``1 + O`` dimensions.
        path: where to write the PNG (``None``: only return the figure).
        n_grid: how many times between the data's first and last the reference is drawn at.
        title: the figure title (default: the number of demonstrations and components).
    """
    mixture = policy_arrays(policy)
    n_out = mixture.n_dims - 1
    t_all = np.concatenate([d[:, 0] for d in demonstrations])
    grid = np.linspace(float(t_all.min()), float(t_all.max()), n_grid)
    conditional = condition(mixture.weights, mixture.means, mixture.covariances, [0], grid[:, None])
    reference, spread = conditional.mean(), conditional.covariance()
    shown = min(n_out, 3)
    plane = n_out >= 2
    fig = _new_figure((10.5, 2.2 * shown + 1.8) if plane else (6.4, 2.2 * shown + 0.8))
    layout = fig.add_gridspec(shown, 2 if plane else 1, width_ratios=(1.2, 1.0) if plane else None)
    if plane:
        ax = fig.add_subplot(layout[:, 0])
        for d in demonstrations:
            ax.plot(d[:, 1], d[:, 2], color="0.6", lw=0.8, alpha=0.8)
        for k in range(mixture.n_components):
            mean, cov = mixture.means[k, 1:3], mixture.covariances[k, 1:3, 1:3]
            colour = component_colour(k)
            ax.add_patch(_ellipse(mean, cov, 2.0, facecolor=colour, alpha=0.25, edgecolor=colour))
            ax.plot(*mean, "o", color=colour, ms=4, label=f"component {k + 1}")
        ax.plot(reference[:, 0], reference[:, 1], color="k", lw=1.8, label="GMR reference")
        ax.set_xlabel("dimension 1")
        ax.set_ylabel("dimension 2")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, lw=0.3, alpha=0.5)
        ax.legend(loc="best", fontsize=7)
    for o in range(shown):
        ax_o = fig.add_subplot(layout[o, 1] if plane else layout[o, 0])
        for d in demonstrations:
            ax_o.plot(d[:, 0], d[:, o + 1], color="0.6", lw=0.8, alpha=0.8)
        band = 2.0 * np.sqrt(np.maximum(spread[:, o, o], 0.0))
        low, high = reference[:, o] - band, reference[:, o] + band
        ax_o.fill_between(grid, low, high, color="k", alpha=0.12)
        ax_o.plot(grid, reference[:, o], color="k", lw=1.5)
        for k in range(mixture.n_components):
            ax_o.axvline(mixture.means[k, 0], color=component_colour(k), lw=1.0, alpha=0.8)
        ax_o.set_ylabel(f"dimension {o + 1}")
        ax_o.grid(True, lw=0.3, alpha=0.5)
        if o == shown - 1:
            ax_o.set_xlabel("t (dimension 0)")
    fig.suptitle(
        title
        if title is not None
        else f"{len(demonstrations)} demonstrations, {mixture.n_components} components",
        fontsize=10,
    )
    if path is not None:
        fig.savefig(path)
    return fig


def animate_rollout(
    result: RolloutResult,
    policy: PolicyLike,
    config: RolloutConfig,
    path: str | Path,
    *,
    fps: int = 25,
    space: SpaceSpec | None = None,
) -> None:
    """Write a GIF of one rollout (matplotlib animation through pillow).

    Args:
        result: the rollout.
        policy: its policy.
        config: the rollout configuration.
        path: the GIF to write.
        fps: frames per second of real time (control steps are subsampled to it).
        space: draws each component's mean box when given.
    """
    from matplotlib.animation import FuncAnimation, PillowWriter

    fig = _new_figure((5.2, 5.0))
    ax = fig.add_subplot()
    dt = float(result.t[1] - result.t[0]) if result.t.size > 1 else 1.0
    stride = max(1, round(1.0 / (fps * dt)))
    frames = [*range(0, result.t.size, stride)]
    if frames[-1] != result.t.size - 1:
        frames.append(result.t.size - 1)

    def frame(step: int) -> list[Artist]:
        ax.clear()
        draw_scene(ax, result, policy, config, space=space, upto=step)
        ax.set_title(f"t = {result.t[step]:.2f} s", fontsize=10)
        return []

    animation = FuncAnimation(fig, frame, frames=frames, blit=False)
    animation.save(str(path), writer=PillowWriter(fps=fps))


def main(argv: Sequence[str] | None = None) -> int:
    """Write the default task's pictures (``python -m gmmbo.simulator.picture [DIRECTORY]``)."""
    import argparse

    from gmmbo.simulator.task import default_task

    parser = argparse.ArgumentParser(
        prog="python -m gmmbo.simulator.picture", description="Pictures of the default task."
    )
    parser.add_argument("directory", nargs="?", default="docs/img")
    parser.add_argument("--random", type=int, default=30, help="random policies in gray")
    parser.add_argument("--no-gif", action="store_true")
    args = parser.parse_args(argv)
    out = Path(args.directory)
    out.mkdir(parents=True, exist_ok=True)
    task = default_task()
    config, space = task.config.rollout, task.space()
    rng = np.random.default_rng(0)
    randoms = [task.rollout(task.sample_policy(rng)) for _ in range(args.random)]
    centre = task.example_policy()
    result = task.rollout(centre)
    draw_rollout(
        result,
        centre,
        config,
        out / "default_task.png",
        others=randoms,
        space=space,
        title=f"default task: {args.random} random policies (gray), the centre policy (black)",
    )
    noisy = [task.rollout(centre, seed=s, stochastic=True) for s in range(12)]
    draw_rollout(
        result,
        centre,
        config,
        out / "default_task_stochastic.png",
        others=noisy,
        space=space,
        profiles=True,
        title="the centre policy: deterministic (black), 12 stochastic rollouts (gray)",
    )
    if not args.no_gif:
        animate_rollout(result, centre, config, out / "rollout.gif", space=space)
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main())
