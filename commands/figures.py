"""The figures ``gmmbo optimize`` writes: the best cost so far and the component relevance.

Imports matplotlib (the ``sim`` extra), so only the commands import this module, when they
run. Figures are drawn on the Agg canvas without pyplot: no screen, no global state.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from gmmbo.client.schema import Goal, ModelSummary

__all__ = [
    "PAPER",
    "RELEVANCE_MEANS",
    "best_so_far",
    "best_so_far_figure",
    "pareto_front_figure",
    "relevance_figure",
]

#: The paper whose equations the kernels implement (eq. 2: ``gmm``, eq. 4: ``gmm-ard``).
PAPER = "Kernel Design for Gaussian Mixture Models in Direct Policy Search"
#: What a component's relevance is, in one line.
RELEVANCE_MEANS = (
    "relevance = total-effect share: the part of the GP mean's variance over the space that "
    "goes when only that component's parameters are redrawn, normalised to sum to 1"
)


def _figure(size: tuple[float, float]) -> Figure:
    fig = Figure(figsize=size, dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def best_so_far(values: Sequence[float | None], goal: Goal) -> list[float | None]:
    """The best value among ``values[: i + 1]`` for every ``i`` (``None`` entries, failed
    trials, are skipped; ``None`` until the first value)."""
    best: float | None = None
    out: list[float | None] = []
    for value in values:
        if value is not None and (
            best is None or (value < best if goal == "minimize" else value > best)
        ):
            best = value
        out.append(best)
    return out


def best_so_far_figure(
    numbers: Sequence[int],
    values: Sequence[float | None],
    *,
    failed: Sequence[int] = (),
    goal: Goal,
    metric: str,
    n_initial: int,
    path: str | Path,
    title: str | None = None,
    axis_label: str | None = None,
) -> Figure:
    """Each trial's objective (dots; failed trials as crosses at the bottom) and the best
    so far (a step line) over the trial number, with the end of the Sobol design marked.

    Args:
        numbers: The trials' numbers (``n``).
        values: Their objective values, ``None`` for failed or pending trials (``n``).
        failed: The numbers of the failed trials.
        goal: ``"minimize"`` or ``"maximize"``.
        metric: The objective's name, for the labels.
        n_initial: Trials of the initial (Sobol) design.
        path: The PNG to write.
        title: The axes title.
        axis_label: The y axis's label, with the unit (default: ``metric``).
    """
    fig = _figure((7.0, 4.2))
    ax = fig.add_subplot()
    done = [(n, v) for n, v in zip(numbers, values, strict=True) if v is not None]
    log_scale = bool(done) and all(v > 0 for _, v in done)
    if done:
        ax.plot(
            [n for n, _ in done],
            [v for _, v in done],
            "o",
            color="0.55",
            ms=4,
            label=f"{metric} of each trial",
        )
        best = best_so_far(values, goal)
        steps = [(n, b) for n, b in zip(numbers, best, strict=True) if b is not None]
        ax.step(
            [n for n, _ in steps],
            [b for _, b in steps],
            where="post",
            color="tab:blue",
            lw=2.0,
            label=f"best so far ({goal})",
        )
        final = steps[-1][1]
        ax.annotate(
            f"{final:.4g}",
            (steps[-1][0], final),
            textcoords="offset points",
            xytext=(4, 6 if goal == "minimize" else -12),
            color="tab:blue",
            fontsize=9,
        )
    if failed:
        low = min((v for _, v in done), default=1.0)
        ax.plot(list(failed), [low] * len(failed), "x", color="tab:red", ms=6, label="failed")
    if numbers and n_initial < max(numbers) + 1:
        ax.axvline(n_initial - 0.5, color="0.3", ls="--", lw=0.9)
        ax.text(
            n_initial - 0.5,
            1.0,
            " GP ",
            transform=ax.get_xaxis_transform(),
            va="top",
            ha="left",
            fontsize=8,
        )
        ax.text(
            n_initial - 0.5,
            1.0,
            " Sobol ",
            transform=ax.get_xaxis_transform(),
            va="top",
            ha="right",
            fontsize=8,
        )
    if log_scale:
        ax.set_yscale("log")
    ax.set_xlabel("trial number")
    ax.set_ylabel(axis_label or metric)
    ax.grid(True, lw=0.3, alpha=0.6)
    ax.set_title(title or f"{metric}: best so far over {len(numbers)} trials", fontsize=10)
    if done or failed:
        ax.legend(fontsize=8, loc="upper right" if goal == "minimize" else "lower right")
    fig.savefig(path)
    return fig


def relevance_figure(
    model: ModelSummary,
    *,
    metric: str,
    colours: Sequence[str],
    path: str | Path,
) -> Figure:
    """Bars of each mixture component's relevance (left) and of the GP's lengthscales
    (right: eq. 4's per-component lengthscales for ``gmm-ard``, the one lengthscale of
    ``gmm``, or the per-parameter lengthscales of ``euclidean``).

    Args:
        model: ``GET /v1/studies/{id}/model``.
        metric: The objective's name, for the title.
        colours: One colour per component (as in the rollout pictures).
        path: The PNG to write.
    """
    fig = _figure((9.0, 4.2))
    ax_rel, ax_len = fig.subplots(1, 2, width_ratios=(1.0, 1.0))
    K = len(model.component_relevance)
    names = [f"{k + 1}" for k in range(K)]
    colour_of = [colours[k % len(colours)] for k in range(K)]
    bars = ax_rel.bar(names, model.component_relevance, color=colour_of)
    ax_rel.bar_label(bars, fmt="%.2f", fontsize=8)
    ax_rel.set_ylim(0, max(1.0, max(model.component_relevance, default=0.0)) * 1.1)
    ax_rel.set_xlabel("component")
    ax_rel.set_ylabel("relevance (total-effect share)")
    ax_rel.set_title(f"which component {metric} depends on", fontsize=10)
    if model.component_lengthscales is not None:
        lengths, labels, cols = model.component_lengthscales, names, colour_of
        ax_len.set_xlabel("component")
        ax_len.set_title("lengthscale ℓ_k of each component (eq. 4)", fontsize=10)
    else:
        lengths = model.lengthscales
        labels = [f"{i + 1}" for i in range(len(lengths))]
        cols = ["0.5"] * len(lengths)
        ax_len.set_xlabel("parameter" if len(lengths) > 1 else "")
        ax_len.set_title(
            "lengthscale of each parameter" if len(lengths) > 1 else "the lengthscale",
            fontsize=10,
        )
    positions = list(range(len(lengths)))
    bars = ax_len.bar(positions, lengths, color=cols)
    step = 1 if len(lengths) <= 12 else 2 if len(lengths) <= 30 else 5
    ax_len.set_xticks(positions[::step], labels[::step])
    if len(lengths) <= 12:
        ax_len.bar_label(bars, fmt="%.3g", fontsize=8)
    if lengths and all(v > 0 for v in lengths) and max(lengths) / min(lengths) > 50:
        ax_len.set_yscale("log")
    ax_len.set_ylabel("lengthscale")
    for ax in (ax_rel, ax_len):
        ax.grid(True, axis="y", lw=0.3, alpha=0.6)
    chosen = f" (chosen by `{model.requested_kernel}`)" if model.requested_kernel == "auto" else ""
    fig.suptitle(
        f"{model.kernel} GP{chosen} on {model.n_observations} trials "
        f"(outputscale {model.outputscale:.3g}, noise {model.noise:.2g})",
        fontsize=10,
    )
    fig.supxlabel(
        f"{RELEVANCE_MEANS}.\nEquation numbers: “{PAPER}”.",
        fontsize=7.5,
        color="0.3",
    )
    fig.savefig(path)
    return fig


def pareto_front_figure(
    points: Sequence[tuple[float, float]],
    front: Sequence[tuple[float, float]],
    *,
    infeasible: Sequence[tuple[float, float]] = (),
    metrics: tuple[str, str],
    goals: tuple[Goal, Goal],
    path: str | Path,
    title: str | None = None,
    axis_labels: tuple[str, str] | None = None,
) -> Figure:
    """Two objectives of every completed trial (dots), the Pareto front (the non-dominated
    feasible trials, joined by the steps of the region they dominate) and the infeasible
    trials (crosses).

    Args:
        points: ``(first, second)`` objective values of the feasible completed trials.
        front: The front's values, any order.
        infeasible: The values of completed trials that miss a constraint.
        metrics, goals: The two objectives' names and goals.
        path: The PNG to write.
        title: The axes title; axis_labels: the axes' labels (default: the metrics).
    """
    fig = _figure((6.4, 4.8))
    ax = fig.add_subplot()
    if points:
        ax.plot(*zip(*points, strict=True), "o", color="0.6", ms=4, label="trials")
    if infeasible:
        ax.plot(*zip(*infeasible, strict=True), "x", color="tab:red", ms=5, label="infeasible")
    if front:
        # Along the first objective from its best end: the second then worsens step by step.
        ordered = sorted(front, reverse=goals[0] == "maximize")
        ax.step(
            [p[0] for p in ordered],
            [p[1] for p in ordered],
            where="post",
            color="tab:blue",
            lw=1.2,
        )
        ax.plot(
            [p[0] for p in ordered],
            [p[1] for p in ordered],
            "o",
            color="tab:blue",
            ms=6,
            label=f"Pareto front ({len(front)} trials)",
        )
    labels = axis_labels or metrics
    ax.set_xlabel(f"{labels[0]} ({goals[0]})")
    ax.set_ylabel(f"{labels[1]} ({goals[1]})")
    ax.grid(True, lw=0.3, alpha=0.6)
    ax.set_title(title or f"{metrics[0]} vs {metrics[1]}: the Pareto front", fontsize=10)
    if points or infeasible:
        ax.legend(fontsize=8)
    fig.savefig(path)
    return fig
