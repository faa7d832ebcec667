"""The wire schema of the gmmbo HTTP API, defined once.

The service validates requests with these models and serialises responses with them; the
client SDK parses responses with them. This module imports pydantic and the standard library
only, so ``pip install gmmbo`` (no extras) gives a working client without torch.

Structural checks on a policy (shapes, symmetry, positive definiteness, the simplex) live
here too, in plain Python, so that the simulator and the client can refuse a malformed
policy without importing torch. Bounds checks need the study's space and live in the
service's ``PolicySpace``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    GetJsonSchemaHandler,
    ModelWrapValidatorHandler,
    Strict,
    ValidationError,
    model_validator,
)
from pydantic.json_schema import JsonSchemaValue
from pydantic_core import CoreSchema, InitErrorDetails

#: The kernels a fitted model can have (``auto`` always resolves to one of these). The one
#: list of kernel names: the service and the commands take theirs from these Literals
#: (``typing.get_args``).
FittedKernelName = Literal["trajectory", "euclidean", "ppk-smooth", "gmm-ard", "gmm"]
#: A study's kernel: ``auto`` (the default) chooses among the others at every refit; see
#: docs/kernels.md.
KernelName = Literal["auto", FittedKernelName]
CovarianceKind = Literal["diagonal", "full"]
WeightsKind = Literal["learned", "equal"]
Goal = Literal["minimize", "maximize"]
TrialStatus = Literal["pending", "completed", "failed"]
#: What a tell finishes a trial as.
FinishStatus = Literal["completed", "failed"]
#: Why a trial failed: its worker told so, or no heartbeat came within the service's lease.
FailureReason = Literal["reported", "lease_expired"]
#: How ``GET /best`` ranks completed trials: by the GP's posterior mean at them (noise-aware)
#: or by their told values.
BestBy = Literal["model", "observed"]
#: The score ``auto`` chooses a kernel by: leave-one-out predictive density or evidence.
SelectionCriterion = Literal["loo", "evidence"]
#: What suggested an asked trial: the initial Sobol design or the GP's acquisition.
Suggester = Literal["sobol", "gp"]
#: An outcome constraint's relation: a trial is feasible when ``metric op bound``.
ConstraintOp = Literal["<=", ">="]

#: Largest mixture a study may declare; the kernel's cost grows like K² per pair of policies.
MAX_COMPONENTS = 32
#: Largest dimension of one component.
MAX_DIMS = 12
#: Most points a GMR grid may have (the trajectory kernel's features grow with it).
MAX_GMR_POINTS = 512
#: The largest |log(w_k / w_0)| a space may allow (e^20: a weight ratio of 5e8).
MAX_WEIGHT_LOGIT = 20.0
#: Tolerance of the checks that a covariance is symmetric and weights sum to one.
SYMMETRY_TOLERANCE = 1e-8
SIMPLEX_TOLERANCE = 1e-6


#: A finite JSON number: integers are accepted, ``true`` and ``"1.5"`` are not (pydantic's
#: lax mode would read them as 1.0 and 1.5, hiding a client's bug).
FiniteFloat = Annotated[float, Strict(), Field(allow_inf_nan=False)]


def _integral_number(value: object) -> object:
    # JSON has one number type and JSON Schema's "integer" is any number with no fractional
    # part, so `5.0` is the integer 5; `5.5` stays a float and fails the strict check.
    if isinstance(value, float) and value.is_integer():
        return int(value)
    return value


#: An integer, as JSON Schema's ``"type": "integer"`` means it: ``5`` and ``5.0`` are 5;
#: ``5.5``, ``true`` and ``"5"`` are refused (lax mode would read the last two as 1 and 5).
#: Every integer field of the wire schema is one.
WireInt = Annotated[int, Strict(), BeforeValidator(_integral_number)]


class WireModel(BaseModel):
    """Base of every wire model: unknown fields are refused, NaN and infinities never parse."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=False)


Bound = Annotated[list[FiniteFloat], Field(min_length=2, max_length=2)]


def _no_control_characters(value: str) -> str:
    if any(ord(c) < 32 and c not in "\t" for c in value):
        raise ValueError("must not contain control characters (such as NUL or newlines)")
    return value


#: A string that every database can store and every log line can show.
PlainStr = Annotated[str, AfterValidator(_no_control_characters)]


def _check_bound(pair: list[float], where: str, *, positive: bool = False) -> None:
    low, high = pair
    if low > high:
        raise ValueError(f"{where}: low {low} is greater than high {high}")
    if positive and low <= 0:
        raise ValueError(f"{where}: standard deviations must be positive, got low {low}")


# --------------------------------------------------------------------------------------------
# Policy space and policy
# --------------------------------------------------------------------------------------------


class GMRGrid(WireModel):
    """``n`` evenly spaced values of the (single) GMR input from ``low`` to ``high``."""

    low: FiniteFloat = Field(examples=[0.0])
    high: FiniteFloat = Field(examples=[2.0])
    n: WireInt = Field(default=41, ge=2, le=MAX_GMR_POINTS, examples=[41])

    @model_validator(mode="after")
    def _check_order(self) -> GMRGrid:
        if not self.low < self.high:
            raise ValueError(f"high: must be greater than low ({self.low}), got {self.high}")
        return self


class GMRSpec(WireModel):
    """How the policies are executed: Gaussian mixture regression on ``inputs``.

    The robot conditions the GMM on the ``inputs`` dimensions (time, say) and follows the
    conditional mean of the other dimensions (the outputs). The ``trajectory`` kernel compares
    policies by that conditional mean at the query points: ``grid`` (one input) or ``points``
    (any number of inputs, one row per point), 2 to 512 points, in execution order.
    ``reference: "sampled"`` says that rollouts sample their reference from the conditional
    distribution instead of following its mean. ``windows`` splits the points into that many
    consecutive windows, each with its own lengthscale per output dimension (ARD over time).
    """

    inputs: list[WireInt] = Field(min_length=1, max_length=MAX_DIMS, examples=[[0]])
    grid: GMRGrid | None = None
    points: (
        Annotated[
            list[Annotated[list[FiniteFloat], Field(min_length=1, max_length=MAX_DIMS)]],
            Field(min_length=2, max_length=MAX_GMR_POINTS),
        ]
        | None
    ) = None
    reference: Literal["mean", "sampled"] = Field(
        default="mean",
        description="How the robot follows the conditional: its mean (deterministic "
        "rollouts), or a reference sampled from it (stochastic rollouts; the trajectory "
        "kernel then also compares the conditional standard deviations)",
    )
    windows: WireInt | None = Field(
        default=None,
        ge=1,
        le=64,
        description="Windows of consecutive points with their own lengthscales "
        "(default: 4, or one per point if there are fewer)",
    )

    @model_validator(mode="after")
    def _check_points(self) -> GMRSpec:
        if len(set(self.inputs)) != len(self.inputs):
            raise ValueError(f"inputs: each dimension may appear once, got {self.inputs}")
        if (self.grid is None) == (self.points is None):
            raise ValueError("grid: give exactly one of grid (one input) and points")
        if self.grid is not None and len(self.inputs) != 1:
            raise ValueError(
                f"grid: a grid is for one input; use points for {len(self.inputs)} inputs"
            )
        if self.points is not None:
            for j, row in enumerate(self.points):
                if len(row) != len(self.inputs):
                    raise ValueError(
                        f"points[{j}]: expected {len(self.inputs)} values (one per input), "
                        f"got {len(row)}"
                    )
        if self.windows is not None and self.windows > self.n_points:
            raise ValueError(
                f"windows: at most one window per point ({self.n_points}), got {self.windows}"
            )
        return self

    @property
    def n_windows(self) -> int:
        """The number of lengthscale windows (``windows``, by default ``min(4, n_points)``)."""
        return self.windows if self.windows is not None else min(4, self.n_points)

    @property
    def n_points(self) -> int:
        if self.grid is not None:
            return self.grid.n
        return len(self.points or [])

    def query_points(self) -> list[list[float]]:
        """The points at which the policy is conditioned, ``n_points x len(inputs)``."""
        if self.points is not None:
            return [list(row) for row in self.points]
        assert self.grid is not None  # checked by the model validator
        g = self.grid
        step = (g.high - g.low) / (g.n - 1)
        return [[g.low + j * step] for j in range(g.n)]


class SpaceSpec(WireModel):
    """The search space of GMM policies with K components in D dimensions.

    ``mean_bounds`` is either D ``[low, high]`` pairs shared by every component or K lists of
    D pairs (one box per component). A dimension whose low equals its high is fixed, e.g. each
    component's time coordinate in a time-indexed policy. ``std_bounds`` is one pair for every
    dimension, D pairs, or K lists of D pairs (one per component). Full covariances are
    parameterised by partial correlations in ``[-correlation_bound, correlation_bound]`` (or
    per component and pair in ``correlation_bounds``), so every point of the box is positive
    definite. Learned weights are a softmax of logits ``log(w_k / w_0)`` in
    ``[-weight_logit_bound, weight_logit_bound]`` (or per component in
    ``weight_logit_bounds``) with component 0's logit held at 0.

    :meth:`around` builds a space around a policy (a demonstration): boxes centred on its
    parameters, and ``centre`` records the policy, which must lie in the space.
    """

    n_components: WireInt = Field(ge=1, le=MAX_COMPONENTS, examples=[4])
    n_dims: WireInt = Field(ge=1, le=MAX_DIMS, examples=[3])
    mean_bounds: list[Bound] | list[Annotated[list[Bound], Field(min_length=1)]] = Field(
        examples=[[[0.0, 1.0], [-0.5, 0.5], [0.2, 0.9]]],
        min_length=1,
        max_length=MAX_COMPONENTS,
    )
    std_bounds: (
        Bound
        | Annotated[list[Bound], Field(min_length=1)]
        | Annotated[
            list[Annotated[list[Bound], Field(min_length=1)]],
            Field(min_length=1, max_length=MAX_COMPONENTS),
        ]
    ) = Field(examples=[[0.05, 0.3]])
    covariance: CovarianceKind = "diagonal"
    weights: WeightsKind = "equal"
    correlation_bound: float = Field(default=0.9, gt=0.0, lt=1.0)
    weight_logit_bound: float = Field(default=3.0, gt=0.0, le=20.0)
    weight_logit_bounds: Annotated[list[Bound], Field(max_length=MAX_COMPONENTS)] | None = Field(
        default=None,
        description="K − 1 [low, high] pairs of log(w_k / w_0), k = 1 … K − 1, in [-20, 20] "
        "(learned weights only; instead of weight_logit_bound)",
    )
    correlation_bounds: (
        Annotated[
            list[Annotated[list[Bound], Field(max_length=MAX_DIMS * (MAX_DIMS - 1) // 2)]],
            Field(min_length=1, max_length=MAX_COMPONENTS),
        ]
        | None
    ) = Field(
        default=None,
        description="K lists of D(D − 1)/2 [low, high] pairs of partial correlations in "
        "(-1, 1), row by row of the strict lower triangle (full covariances only; instead of "
        "correlation_bound)",
    )
    centre: GMMPolicy | None = Field(
        default=None,
        description="The policy the space was built around (e.g. a demonstration, see "
        "SpaceSpec.around in the SDK); it must lie in the space",
    )
    gmr: GMRSpec | None = Field(
        default=None,
        description="How policies are executed (GMR inputs and query points); the "
        "`trajectory` kernel needs it, and `auto` then considers that kernel.",
        examples=[{"inputs": [0], "grid": {"low": 0.0, "high": 2.0, "n": 41}}],
    )

    @model_validator(mode="after")
    def _check_layout(self) -> SpaceSpec:
        K, D = self.n_components, self.n_dims
        boxes = self.mean_bounds_per_component()
        if boxes is None:
            raise ValueError(
                f"mean_bounds: expected {D} [low, high] pairs or {K} lists of {D} pairs, "
                f"got {len(self.mean_bounds)} entries"
            )
        for k, box in enumerate(boxes):
            for d, pair in enumerate(box):
                _check_bound(pair, f"mean_bounds[{k}][{d}]")
        std_boxes = self.std_bounds_per_component_or_none()
        if std_boxes is None:
            raise ValueError(
                f"std_bounds: expected one [low, high] pair, {D} pairs or {K} lists of {D} "
                f"pairs, got {len(self.std_bounds)} entries"
            )
        nested = self._nested(self.std_bounds)
        for k, box in enumerate(std_boxes if nested else std_boxes[:1]):
            for d, pair in enumerate(box):
                where = f"std_bounds[{k}][{d}]" if nested else f"std_bounds[{d}]"
                _check_bound(pair, where, positive=True)
        self._check_weight_logit_bounds()
        self._check_correlation_bounds()
        if self.centre is not None:
            _check_centre(self, self.centre)
        if self.gmr is not None:
            for j, d in enumerate(self.gmr.inputs):
                if not 0 <= d < D:
                    raise ValueError(f"gmr.inputs[{j}]: {d} is not a dimension in 0..{D - 1}")
            if len(self.gmr.inputs) >= D:
                raise ValueError(
                    f"gmr.inputs: at least one of the {D} dimensions must be an output"
                )
        return self

    def gmr_outputs(self) -> list[int]:
        """The output dimensions of GMR (every dimension not an input); ``[]`` without gmr."""
        if self.gmr is None:
            return []
        return [d for d in range(self.n_dims) if d not in self.gmr.inputs]

    def mean_bounds_per_component(self) -> list[list[list[float]]] | None:
        """The mean box of every component, ``K x D x 2``; ``None`` if the layout is wrong."""
        K, D = self.n_components, self.n_dims
        mb = self.mean_bounds
        if mb and mb[0] and isinstance(mb[0][0], list):
            nested: list[list[list[float]]] = mb  # type: ignore[assignment]
            if len(nested) != K or any(len(box) != D for box in nested):
                return None
            return [[list(p) for p in box] for box in nested]
        flat: list[list[float]] = mb  # type: ignore[assignment]
        if len(flat) != D:
            return None
        return [[list(p) for p in flat] for _ in range(K)]

    @staticmethod
    def _nested(bounds: Any) -> bool:
        return (
            bool(bounds)
            and isinstance(bounds[0], list)
            and bool(bounds[0])
            and isinstance(bounds[0][0], list)
        )

    def std_bounds_per_component_or_none(self) -> list[list[list[float]]] | None:
        K, D = self.n_components, self.n_dims
        sb = self.std_bounds
        if self._nested(sb):
            nested: list[list[list[float]]] = sb  # type: ignore[assignment]
            if len(nested) != K or any(len(box) != D for box in nested):
                return None
            return [[list(p) for p in box] for box in nested]
        if sb and isinstance(sb[0], list):
            pairs: list[list[float]] = sb  # type: ignore[assignment]
            if len(pairs) != D:
                return None
            return [[list(p) for p in pairs] for _ in range(K)]
        single: list[float] = sb  # type: ignore[assignment]
        return [[list(single) for _ in range(D)] for _ in range(K)]

    def std_bounds_per_component(self) -> list[list[list[float]]]:
        """The standard-deviation bounds of every component and dimension, ``K x D x 2``."""
        boxes = self.std_bounds_per_component_or_none()
        assert boxes is not None  # checked by the model validator
        return boxes

    def weight_logit_bounds_per_component(self) -> list[list[float]]:
        """``(K − 1) x 2``: the bounds of ``log(w_k / w_0)`` for k = 1 … K − 1."""
        if self.weight_logit_bounds is not None:
            return [list(p) for p in self.weight_logit_bounds]
        b = self.weight_logit_bound
        return [[-b, b] for _ in range(self.n_components - 1)]

    def correlation_bounds_per_component(self) -> list[list[list[float]]]:
        """``K x P x 2`` (P = D(D − 1)/2): the bounds of each component's partial correlations."""
        if self.correlation_bounds is not None:
            return [[list(p) for p in pairs] for pairs in self.correlation_bounds]
        r, P = self.correlation_bound, self.n_dims * (self.n_dims - 1) // 2
        return [[[-r, r] for _ in range(P)] for _ in range(self.n_components)]

    def _check_weight_logit_bounds(self) -> None:
        if self.weight_logit_bounds is None:
            return
        if self.weights != "learned":
            raise ValueError("weight_logit_bounds: only for a space with learned weights")
        K = self.n_components
        if len(self.weight_logit_bounds) != K - 1:
            raise ValueError(
                f"weight_logit_bounds: expected {K - 1} pairs (components 1 … {K - 1}), "
                f"got {len(self.weight_logit_bounds)}"
            )
        for j, pair in enumerate(self.weight_logit_bounds):
            _check_bound(pair, f"weight_logit_bounds[{j}]")
            if max(abs(pair[0]), abs(pair[1])) > MAX_WEIGHT_LOGIT:
                raise ValueError(
                    f"weight_logit_bounds[{j}]: must lie in [-{MAX_WEIGHT_LOGIT:g}, "
                    f"{MAX_WEIGHT_LOGIT:g}], got {pair}"
                )

    def _check_correlation_bounds(self) -> None:
        if self.correlation_bounds is None:
            return
        if self.covariance != "full":
            raise ValueError("correlation_bounds: only for a space with full covariances")
        K, P = self.n_components, self.n_dims * (self.n_dims - 1) // 2
        if len(self.correlation_bounds) != K or any(
            len(pairs) != P for pairs in self.correlation_bounds
        ):
            raise ValueError(
                f"correlation_bounds: expected {K} lists of {P} [low, high] pairs (one per "
                "pair of dimensions)"
            )
        for k, pairs in enumerate(self.correlation_bounds):
            for p, pair in enumerate(pairs):
                _check_bound(pair, f"correlation_bounds[{k}][{p}]")
                if not -1.0 < pair[0] <= pair[1] < 1.0:
                    raise ValueError(
                        f"correlation_bounds[{k}][{p}]: partial correlations lie in (-1, 1), "
                        f"got {pair}"
                    )

    @classmethod
    def around(
        cls,
        policy: GMMPolicy,
        *,
        mean_radius: float | Sequence[float] = 0.0,
        mean_radius_stds: float = 1.0,
        fixed_mean_dims: Sequence[int] = (),
        std_factor: float = 1.5,
        weight_logit_radius: float | None = 0.5,
        correlation_radius: float | None = 0.3,
        gmr: GMRSpec | None = None,
    ) -> SpaceSpec:
        """A space of policies near ``policy`` (e.g. one fitted to demonstrations).

        Args:
            policy: the centre (``K`` components in ``D`` dimensions).
            mean_radius: each component's mean box is its mean ± this (one value, or one per
                dimension), plus ``mean_radius_stds`` times the component's own standard
                deviation in that dimension. BOpt-GMM's ±10 % of a demonstration's means is
                ``mean_radius=[0.1 * range_d ...]``.
            mean_radius_stds: the radius in units of each component's standard deviation.
            fixed_mean_dims: dimensions whose means stay at the centre's (e.g. ``[0]``, the
                components' times, for a time-indexed policy).
            std_factor: each standard deviation lies within ``[σ / f, σ · f]`` (``f ≥ 1``;
                1 keeps it fixed).
            weight_logit_radius: ``log(w_k / w_0)`` within ± this of the centre's (learned
                weights; 0 keeps them fixed); ``None``: equal weights (the centre's must be).
            correlation_radius: partial correlations within ± this of the centre's (full
                covariances; 0 keeps them fixed); ``None``: diagonal covariances (the
                centre's must be diagonal).
            gmr: how the policies are executed (see :class:`GMRSpec`).

        Returns:
            A space whose ``centre`` is ``policy``: covariance ``full`` when
            ``correlation_radius`` is given and the centre is not diagonal, weights
            ``learned`` unless they are equal and ``weight_logit_radius`` is ``None``.

        Raises:
            ValueError: for radii out of range, or a centre the choices cannot hold.
        """
        K, D = policy.n_components, policy.n_dims
        radii = (
            [float(mean_radius)] * D
            if isinstance(mean_radius, int | float)
            else list(map(float, mean_radius))
        )
        if len(radii) != D or any(not (math.isfinite(r) and r >= 0) for r in radii):
            raise ValueError(f"mean_radius: one value >= 0 or {D}, got {mean_radius!r}")
        if not (math.isfinite(mean_radius_stds) and mean_radius_stds >= 0):
            raise ValueError(f"mean_radius_stds: must be >= 0, got {mean_radius_stds!r}")
        if not (math.isfinite(std_factor) and std_factor >= 1):
            raise ValueError(f"std_factor: must be >= 1, got {std_factor!r}")
        if any(not 0 <= d < D for d in fixed_mean_dims):
            raise ValueError(f"fixed_mean_dims: dimensions lie in 0..{D - 1}")
        stds = [[math.sqrt(policy.covariances[k][d][d]) for d in range(D)] for k in range(K)]
        mean_bounds = [
            [
                [m, m]
                if d in fixed_mean_dims
                else [
                    m - radii[d] - mean_radius_stds * stds[k][d],
                    m + radii[d] + mean_radius_stds * stds[k][d],
                ]
                for d, m in enumerate(policy.means[k])
            ]
            for k in range(K)
        ]
        std_bounds = [[[s / std_factor, s * std_factor] for s in row] for row in stds]
        diagonal = all(
            policy.covariances[k][i][j] == 0.0
            for k in range(K)
            for i in range(D)
            for j in range(D)
            if i != j
        )
        fields: dict[str, Any] = {}
        if correlation_radius is not None and not diagonal:
            if not 0 <= correlation_radius < 2:
                raise ValueError(f"correlation_radius: in [0, 2), got {correlation_radius!r}")
            limit = 1.0 - 1e-6
            fields["covariance"] = "full"
            fields["correlation_bounds"] = [
                [
                    [max(-limit, z - correlation_radius), min(limit, z + correlation_radius)]
                    for z in partial_correlations(cov)
                ]
                for cov in policy.covariances
            ]
        elif not diagonal:
            raise ValueError(
                "correlation_radius: the centre has correlated dimensions; give a radius "
                "(a diagonal space cannot hold it)"
            )
        equal = all(abs(w - 1.0 / K) <= SIMPLEX_TOLERANCE for w in policy.weights)
        if weight_logit_radius is not None and K > 1:
            if not (math.isfinite(weight_logit_radius) and weight_logit_radius >= 0):
                raise ValueError(f"weight_logit_radius: must be >= 0, got {weight_logit_radius!r}")
            logits = [math.log(w / policy.weights[0]) for w in policy.weights[1:]]
            fields["weights"] = "learned"
            fields["weight_logit_bounds"] = [
                [
                    max(-MAX_WEIGHT_LOGIT, z - weight_logit_radius),
                    min(MAX_WEIGHT_LOGIT, z + weight_logit_radius),
                ]
                for z in logits
            ]
        elif not equal:
            raise ValueError(
                "weight_logit_radius: the centre's weights are not equal; give a radius"
            )
        return cls(
            n_components=K,
            n_dims=D,
            mean_bounds=mean_bounds,
            std_bounds=std_bounds,
            gmr=gmr,
            centre=policy,
            **fields,
        )


def _cholesky(matrix: list[list[float]]) -> list[list[float]] | int:
    """The lower Cholesky factor of ``matrix`` (pure Python), or the 0-based index of its
    first non-positive pivot if it is not positive definite."""
    n = len(matrix)
    lower = [[0.0] * n for _ in range(n)]
    for i in range(n):
        for j in range(i + 1):
            s = matrix[i][j] - sum(lower[i][m] * lower[j][m] for m in range(j))
            if i == j:
                if not s > 0.0 or not math.isfinite(s):
                    return i
                lower[i][i] = math.sqrt(s)
            else:
                lower[i][j] = s / lower[j][j]
    return lower


def _cholesky_failure(matrix: list[list[float]]) -> int | None:
    """The 0-based index of the first non-positive pivot of ``matrix``, or ``None`` if PD."""
    factor = _cholesky(matrix)
    return factor if isinstance(factor, int) else None


def _check_weights(weights: list[float]) -> list[float]:
    if any(w < 0 for w in weights):
        raise ValueError("weights: every weight must be non-negative (weights lie on the simplex)")
    if any(w > 1.0 + SIMPLEX_TOLERANCE for w in weights):
        # Also keeps fsum from overflowing on weights such as 1e308.
        raise ValueError("weights: every weight must be at most 1 (weights lie on the simplex)")
    total = math.fsum(weights)
    if abs(total - 1.0) > SIMPLEX_TOLERANCE:
        raise ValueError(f"weights: must sum to 1 (the simplex), they sum to {total:.9g}")
    return weights


def _check_covariances(covariances: list[list[list[float]]]) -> list[list[list[float]]]:
    for k, cov in enumerate(covariances):
        D = len(cov)
        if any(len(row) != D for row in cov):
            raise ValueError(f"covariances[{k}]: must be a square D x D matrix")
        for i in range(D):
            for j in range(i):
                a, b = cov[i][j], cov[j][i]
                if abs(a - b) > SYMMETRY_TOLERANCE * max(1.0, abs(a), abs(b)):
                    raise ValueError(
                        f"covariances[{k}]: not symmetric ([{i}][{j}] = {a} but [{j}][{i}] = {b})"
                    )
        pivot = _cholesky_failure(cov)
        if pivot is not None:
            raise ValueError(
                f"covariances[{k}]: not positive definite (Cholesky fails at pivot {pivot})"
            )
    return covariances


def partial_correlations(covariance: list[list[float]]) -> list[float]:
    """The C-vine partial correlations of a covariance matrix (pure Python, ``D ≤ 12``).

    The inverse of the map the service decodes full covariances with: with ``L`` the Cholesky
    factor of the correlation matrix, ``z[i, j] = L[i, j] / √(1 − Σ_{m<j} L[i, m]²)``, row by
    row of the strict lower triangle.
    """
    D = len(covariance)
    stds = [math.sqrt(covariance[i][i]) for i in range(D)]
    corr = [[covariance[i][j] / (stds[i] * stds[j]) for j in range(D)] for i in range(D)]
    lower = _cholesky(corr)
    if isinstance(lower, int):  # a GMMPolicy's covariances are positive definite
        raise ValueError(f"not positive definite (Cholesky fails at pivot {lower})")
    out: list[float] = []
    for i in range(1, D):
        remaining = 1.0
        for j in range(i):
            out.append(lower[i][j] / math.sqrt(max(remaining, 1e-300)))
            remaining -= lower[i][j] ** 2
    return out


def _outside(value: float, pair: list[float], tolerance: float = 1e-9) -> bool:
    low, high = pair
    slack = tolerance * max(1.0, abs(low), abs(high))
    return value < low - slack or value > high + slack


def _check_centre(space: SpaceSpec, policy: GMMPolicy) -> None:
    """Raise ``ValueError`` naming ``centre.<field>`` if ``policy`` is not in ``space``."""
    try:
        policy.check_fits(space)
    except ValueError as exc:
        raise ValueError(f"centre.{exc}") from None
    K, D = space.n_components, space.n_dims
    boxes = space.mean_bounds_per_component() or []
    std_boxes = space.std_bounds_per_component()
    for k in range(K):
        for d in range(D):
            if _outside(policy.means[k][d], boxes[k][d]):
                raise ValueError(
                    f"centre.means[{k}][{d}]: {policy.means[k][d]:.6g} is outside the space's "
                    f"mean_bounds {boxes[k][d]}"
                )
            std = math.sqrt(policy.covariances[k][d][d])
            if _outside(std, std_boxes[k][d]):
                raise ValueError(
                    f"centre.covariances[{k}][{d}][{d}]: standard deviation {std:.6g} is outside "
                    f"the space's std_bounds {std_boxes[k][d]}"
                )
        if space.covariance == "diagonal":
            if any(
                policy.covariances[k][i][j] != 0.0 for i in range(D) for j in range(D) if i != j
            ):
                raise ValueError(f"centre.covariances[{k}]: the space has diagonal covariances")
        else:
            bounds = space.correlation_bounds_per_component()[k]
            for p, z in enumerate(partial_correlations(policy.covariances[k])):
                if _outside(z, bounds[p]):
                    raise ValueError(
                        f"centre.covariances[{k}]: partial correlation {z:.4g} (pair {p}) is "
                        f"outside the space's bounds {bounds[p]}"
                    )
    if space.weights == "equal":
        if any(abs(w - 1.0 / K) > SIMPLEX_TOLERANCE for w in policy.weights):
            raise ValueError(f"centre.weights: the space has equal weights 1/{K}")
        return
    logit_bounds = space.weight_logit_bounds_per_component()
    for k in range(1, K):
        if policy.weights[k] <= 0 or policy.weights[0] <= 0:
            raise ValueError(f"centre.weights[{k}]: learned weights must be positive")
        logit = math.log(policy.weights[k] / policy.weights[0])
        if _outside(logit, logit_bounds[k - 1]):
            raise ValueError(
                f"centre.weights[{k}]: log(w_{k} / w_0) = {logit:.4g} is outside the space's "
                f"bounds {logit_bounds[k - 1]}"
            )


class GMMPolicy(WireModel):
    """A Gaussian mixture policy ``{weights: [K], means: [K][D], covariances: [K][D][D]}``.

    Parsing checks what can be checked without a space: finite numbers, consistent shapes,
    weights on the simplex, symmetric positive-definite covariances.
    """

    weights: Annotated[
        list[FiniteFloat],
        Field(min_length=1, max_length=MAX_COMPONENTS),
        AfterValidator(_check_weights),
    ] = Field(examples=[[0.5, 0.5]])
    means: Annotated[
        list[Annotated[list[FiniteFloat], Field(min_length=1, max_length=MAX_DIMS)]],
        Field(min_length=1, max_length=MAX_COMPONENTS),
    ] = Field(examples=[[[0.0, 0.1], [1.0, -0.2]]])
    covariances: Annotated[
        list[
            Annotated[
                list[Annotated[list[FiniteFloat], Field(min_length=1, max_length=MAX_DIMS)]],
                Field(min_length=1, max_length=MAX_DIMS),
            ]
        ],
        Field(min_length=1, max_length=MAX_COMPONENTS),
        AfterValidator(_check_covariances),
    ] = Field(examples=[[[[0.01, 0.0], [0.0, 0.02]], [[0.01, 0.0], [0.0, 0.02]]]])

    @model_validator(mode="after")
    def _check_shapes(self) -> GMMPolicy:
        K = len(self.weights)
        if len(self.means) != K:
            raise ValueError(
                f"means: expected {K} components (one per weight), got {len(self.means)}"
            )
        if len(self.covariances) != K:
            raise ValueError(
                f"covariances: expected {K} components (one per weight), "
                f"got {len(self.covariances)}"
            )
        D = len(self.means[0])
        for k, mean in enumerate(self.means):
            if len(mean) != D:
                raise ValueError(
                    f"means[{k}]: expected {D} dimensions like means[0], got {len(mean)}"
                )
        for k, cov in enumerate(self.covariances):
            if len(cov) != D:
                raise ValueError(
                    f"covariances[{k}]: expected a {D} x {D} matrix, got {len(cov)} rows"
                )
        return self

    @property
    def n_components(self) -> int:
        return len(self.weights)

    @property
    def n_dims(self) -> int:
        return len(self.means[0])

    def check_fits(self, space: SpaceSpec) -> None:
        """Raise ``ValueError`` naming the field if this policy's shape does not fit ``space``."""
        if self.n_components != space.n_components:
            raise ValueError(
                f"weights: the space has {space.n_components} components, "
                f"the policy has {self.n_components}"
            )
        if self.n_dims != space.n_dims:
            raise ValueError(
                f"means: the space has {space.n_dims} dimensions, the policy has {self.n_dims}"
            )


# SpaceSpec.centre is a GMMPolicy, defined after SpaceSpec (whose check_fits it takes).
SpaceSpec.model_rebuild()


# --------------------------------------------------------------------------------------------
# Studies
# --------------------------------------------------------------------------------------------

#: What a metric's name looks like (the keys of a tell's ``values``).
METRIC_NAME_PATTERN = r"^[A-Za-z_][A-Za-z0-9_.\-]*$"
MetricName = Annotated[str, Field(min_length=1, max_length=64, pattern=METRIC_NAME_PATTERN)]


class ObjectiveSpec(WireModel):
    """Which reported metric the study optimises, and in which direction."""

    metric: MetricName = Field(examples=["cost"])
    goal: Goal = "minimize"


class TrustRegionSpec(WireModel):
    """A TuRBO-style trust region: the acquisition is optimised in a box around the best
    trial, which doubles after ``success_tolerance`` improving GP trials in a row, halves
    after ``failure_tolerance`` non-improving ones and restarts at ``initial_length`` when it
    falls below ``min_length`` (lengths in units of the unit cube; see
    ``gmmbo.service.bo.trust_region``). The defaults are TuRBO-1's."""

    initial_length: float = Field(default=0.8, gt=0.0, le=2.0)
    min_length: float = Field(default=0.5**7, gt=0.0, le=2.0)
    max_length: float = Field(default=1.6, gt=0.0, le=2.0)
    success_tolerance: WireInt = Field(default=3, ge=1, le=1000)
    failure_tolerance: WireInt | None = Field(
        default=None,
        ge=1,
        le=1000,
        description="Non-improving GP trials in a row before the box halves; null: max(4, d)",
    )

    @model_validator(mode="after")
    def _check_lengths(self) -> TrustRegionSpec:
        if not self.min_length < self.initial_length:
            raise ValueError(
                f"min_length: must be below initial_length ({self.initial_length}), "
                f"got {self.min_length}"
            )
        if not self.initial_length <= self.max_length:
            raise ValueError(
                f"max_length: must be at least initial_length ({self.initial_length}), "
                f"got {self.max_length}"
            )
        return self


#: Most objectives a study may have (qLogNEHVI's hypervolume grows costly beyond a few).
MAX_OBJECTIVES = 4
#: Most outcome constraints a study may have (one GP each).
MAX_CONSTRAINTS = 8


class ConstraintSpec(WireModel):
    """An outcome constraint: a trial is feasible when its ``metric`` is ``op`` ``bound``."""

    metric: MetricName = Field(examples=["f1"])
    op: ConstraintOp = Field(examples=[">="])
    bound: FiniteFloat = Field(examples=[0.02])

    def satisfied(self, value: float) -> bool:
        """Whether ``value`` of the metric meets the constraint."""
        return value <= self.bound if self.op == "<=" else value >= self.bound


def feasible(values: dict[str, float] | None, constraints: Sequence[ConstraintSpec]) -> bool:
    """Whether a completed trial's ``values`` meet every constraint."""
    return values is not None and all(c.satisfied(float(values[c.metric])) for c in constraints)


class StudyCreate(WireModel):
    """Body of ``POST /v1/studies``: one ``objective`` or a list of ``objectives`` (1 to 4),
    optionally outcome ``constraints`` and, with several objectives, a ``reference_point``."""

    name: PlainStr = Field(min_length=1, max_length=200, examples=["reach-f2"])
    space: SpaceSpec
    objective: ObjectiveSpec | None = Field(
        default=None, description="The metric to optimise (or give `objectives`)"
    )
    objectives: (
        Annotated[list[ObjectiveSpec], Field(min_length=1, max_length=MAX_OBJECTIVES)] | None
    ) = Field(
        default=None,
        description="1 to 4 metrics to optimise together (instead of `objective`); with two "
        "or more, the study searches for their Pareto front (`GET .../pareto`)",
    )
    reference_point: (
        Annotated[list[FiniteFloat], Field(min_length=2, max_length=MAX_OBJECTIVES)] | None
    ) = Field(
        default=None,
        description="Several objectives: the hypervolume's reference point, one value per "
        "objective in its units (the worst value worth having); default: inferred from the "
        "observed front",
    )
    constraints: Annotated[list[ConstraintSpec], Field(max_length=MAX_CONSTRAINTS)] = Field(
        default_factory=list,
        description="Outcome constraints: a trial is feasible when each holds; `best` and "
        "`pareto` return feasible trials only",
    )
    kernel: KernelName = "auto"
    n_initial: WireInt = Field(default=8, ge=1, le=1000, description="Sobol trials before the GP")
    seed: WireInt | None = Field(default=None, ge=0, le=2**31 - 1)
    trust_region: TrustRegionSpec | None = Field(
        default=None,
        description="Optimise the acquisition in a TuRBO-style box around the best trial "
        "(`{}` for the defaults); null: over the whole space",
    )
    learn_failures: Annotated[bool, Strict()] = Field(
        default=True,
        description="Learn from trials told failed: a failure model weighs the acquisition "
        "and failed policies are never suggested again (false: failed trials are ignored, "
        "as before issue 14)",
    )
    divergence_bound: float | None = Field(
        default=None,
        gt=0.0,
        le=1e6,
        description="Keep every suggestion within this normalised PPK distance (eq. 2) of "
        "`space.centre` (a space built around a policy); null: no bound",
    )
    start_at_centre: Annotated[bool, Strict()] = Field(
        default=True,
        description="Trial 0 is the space's centre: `space.centre` if the space was built "
        "around a policy, else the middle of every box (equal weights, each mean at its "
        "box's middle, each std the geometric middle of its bounds), as Ax's default "
        "design does; false: trial 0 is the study's first Sobol point",
    )

    @model_validator(mode="after")
    def _check_kernel(self) -> StudyCreate:
        if self.divergence_bound is not None and self.space.centre is None:
            raise ValueError(
                "divergence_bound: bounds the distance from space.centre, and the space has "
                "none; build it around a policy (SpaceSpec.around)"
            )
        if self.kernel == "trajectory" and self.space.gmr is None:
            raise ValueError(
                "kernel: 'trajectory' compares GMR trajectories; declare space.gmr "
                '(e.g. {"inputs": [0], "grid": {"low": 0, "high": 2, "n": 41}})'
            )
        return self

    @model_validator(mode="wrap")
    @classmethod
    def _objective_required(
        cls, data: Any, handler: ModelWrapValidatorHandler[StudyCreate]
    ) -> StudyCreate:
        """A body with neither ``objective`` nor ``objectives`` lists the objective among
        its missing fields, so that one answer names every field to add (the check below
        runs only once every field has parsed)."""
        try:
            return handler(data)
        except ValidationError as exc:
            errors = exc.errors()
            lacks = isinstance(data, dict) and not {"objective", "objectives"} & set(data)
            if not lacks or any(e["loc"] == () for e in errors):
                raise
            details = [
                InitErrorDetails(
                    type=e["type"], loc=e["loc"], input=e["input"], ctx=e.get("ctx", {})
                )
                for e in errors
            ]
            details.append(InitErrorDetails(type="missing", loc=("objective",), input=data))
            raise ValidationError.from_exception_data(exc.title, details) from None

    @model_validator(mode="after")
    def _check_outcomes(self) -> StudyCreate:
        if self.objective is not None and self.objectives is not None:
            raise ValueError("objectives: give either objective or objectives, not both")
        if self.objective is None and self.objectives is None:
            raise ValueError("objective: required (or a list of objectives)")
        metrics = [o.metric for o in self.all_objectives]
        for j, metric in enumerate(metrics):
            if metric in metrics[:j]:
                raise ValueError(f"objectives[{j}].metric: {metric!r} appears twice")
        if self.reference_point is not None and len(self.reference_point) != len(metrics):
            raise ValueError(
                f"reference_point: expected one value per objective ({len(metrics)}), "
                f"got {len(self.reference_point)}"
            )
        if self.reference_point is not None and len(metrics) < 2:
            raise ValueError("reference_point: only for two or more objectives")
        constrained = [c.metric for c in self.constraints]
        for j, metric in enumerate(constrained):
            if metric in metrics:
                raise ValueError(
                    f"constraints[{j}].metric: {metric!r} is an objective; constrain another metric"
                )
            if metric in constrained[:j]:
                raise ValueError(f"constraints[{j}].metric: {metric!r} appears twice")
        if self.trust_region is not None and len(self.outcome_metrics) > 1:
            # The box follows the best trial of one objective, which these studies lack.
            raise ValueError("trust_region: not with several objectives or outcome constraints")
        return self

    @property
    def all_objectives(self) -> list[ObjectiveSpec]:
        """The objectives, one or more (``objective`` is a list of one)."""
        if self.objectives is not None:
            return list(self.objectives)
        assert self.objective is not None  # checked by the model validator
        return [self.objective]

    @property
    def primary(self) -> ObjectiveSpec:
        """The first objective: the one a single-objective study optimises."""
        return self.all_objectives[0]

    @property
    def outcome_metrics(self) -> list[str]:
        """Every metric a tell must carry: the objectives', then the constrained ones."""
        return [o.metric for o in self.all_objectives] + [c.metric for c in self.constraints]

    @property
    def multi_objective(self) -> bool:
        return len(self.all_objectives) > 1


class StudyPublic(WireModel):
    """A study as the API returns it."""

    id: str
    name: str
    space: SpaceSpec
    objective: ObjectiveSpec = Field(description="The (first) objective")
    objectives: list[ObjectiveSpec] = Field(
        description="Every objective (one, unless the study is multi-objective)"
    )
    reference_point: list[float] | None = None
    constraints: list[ConstraintSpec] = Field(default_factory=list)
    kernel: KernelName
    n_initial: WireInt
    seed: WireInt | None
    trust_region: TrustRegionSpec | None = None
    learn_failures: bool = True
    divergence_bound: float | None = None
    start_at_centre: bool = True
    created_at: datetime
    n_trials: WireInt = 0
    n_completed: WireInt = 0


class StudyList(WireModel):
    studies: list[StudyPublic]


# --------------------------------------------------------------------------------------------
# Trials
# --------------------------------------------------------------------------------------------

WorkerId = Annotated[PlainStr, Field(min_length=1, max_length=128)]


class KeysInPropertyNames:
    """Puts every constraint on a dict's keys into its JSON Schema's ``propertyNames``.

    pydantic states a key ``pattern`` as ``patternProperties``, which constrains only the
    values of keys that match and lets any other key through, so the published schema would
    allow keys the service refuses; ``propertyNames`` refuses them, and the values' schema
    becomes ``additionalProperties``.
    """

    def __get_pydantic_json_schema__(
        self, core_schema: CoreSchema, handler: GetJsonSchemaHandler
    ) -> JsonSchemaValue:
        schema: dict[str, Any] = handler.resolve_ref_schema(handler(core_schema))
        if len(schema.get("patternProperties", {})) == 1:
            ((pattern, values),) = schema.pop("patternProperties").items()
            schema["propertyNames"] = {**schema.get("propertyNames", {}), "pattern": pattern}
            schema["additionalProperties"] = values
        return schema


MetricValues = Annotated[
    dict[MetricName, FiniteFloat], Field(min_length=1, max_length=64), KeysInPropertyNames()
]


#: A standard error of a metric's value: finite and non-negative.
StandardError = Annotated[float, Strict(), Field(ge=0, allow_inf_nan=False)]
MetricSems = Annotated[
    dict[MetricName, StandardError], Field(min_length=1, max_length=64), KeysInPropertyNames()
]
#: Several episodes' values of one metric (at least 2: their spread is the noise).
EpisodeValues = Annotated[list[FiniteFloat], Field(min_length=2, max_length=10_000)]
MetricEpisodes = Annotated[
    dict[MetricName, EpisodeValues], Field(min_length=1, max_length=64), KeysInPropertyNames()
]


class AskRequest(WireModel):
    """Body of ``POST /v1/studies/{id}/ask``. A retried ask with the same ``worker_id`` returns
    that worker's pending trials instead of creating new ones."""

    count: WireInt = Field(default=1, ge=1, le=64)
    worker_id: WorkerId | None = None


class TrialPublic(WireModel):
    """A trial: one policy to evaluate, and (once told) its result."""

    id: str
    number: WireInt
    status: TrialStatus
    worker_id: str | None
    policy: GMMPolicy
    values: dict[str, float] | None = None
    created_at: datetime
    finished_at: datetime | None = None
    heartbeat_at: datetime | None = Field(
        default=None,
        description="The worker's last sign of life: set by the ask, renewed by heartbeats.",
    )
    lease_expires_at: datetime | None = Field(
        default=None,
        description="Pending trials, when the service has a lease: the trial fails at this "
        "time unless a heartbeat renews it (`heartbeat_at` + the lease). Else null.",
    )
    failure_reason: FailureReason | None = Field(
        default=None,
        description="Failed trials: `reported` (told failed) or `lease_expired` (no "
        "heartbeat within the lease). Else null.",
    )
    sems: dict[str, float] | None = Field(
        default=None,
        description="Standard errors of `values` where the tell gave them (or its "
        "episodes gave them: their standard error of the mean). Else null.",
    )
    episodes: dict[str, list[float]] | None = Field(
        default=None,
        description="The episodes' values of the metrics told as episodes (`values` holds "
        "their mean). Else null.",
    )
    suggested_kernel: FittedKernelName | None = Field(
        default=None,
        description="Trials the GP suggested: the kernel of the model that suggested it (for "
        "`auto`, the one chosen at the time). Else null (Sobol, attached, or asked before "
        "the service recorded it).",
    )


class AskResponse(WireModel):
    trials: list[TrialPublic]


class TellRequest(WireModel):
    """Body of ``POST /v1/studies/{id}/tell``: either ``values`` (completed) or
    ``status: "failed"``.

    A noisy evaluation may say how noisy: ``sems`` gives a standard error for metrics of
    ``values``; ``episodes`` gives several episodes' values of a metric instead of one value
    (the service stores them and models their mean with its standard error).
    """

    trial_id: PlainStr = Field(min_length=1, max_length=64)
    values: MetricValues | None = None
    status: FinishStatus = "completed"
    sems: MetricSems | None = Field(
        default=None,
        description="A standard error (finite, >= 0) per metric of `values`: the GP takes "
        "it as known noise",
    )
    episodes: MetricEpisodes | None = Field(
        default=None,
        description="Several episodes' values (at least 2) per metric not in `values`: "
        "stored, and modelled as their mean with its standard error",
    )

    @model_validator(mode="after")
    def _values_xor_failed(self) -> TellRequest:
        if self.status == "completed" and self.values is None and self.episodes is None:
            raise ValueError("values: required unless status is 'failed'")
        if self.status == "failed":
            for name in ("values", "sems", "episodes"):
                if getattr(self, name) is not None:
                    raise ValueError(f"{name}: a failed trial carries no {name}")
        told = self.values or {}
        for metric in self.sems or {}:
            if metric not in told:
                raise ValueError(f"sems.{metric}: a standard error of a metric not in values")
        for metric, episodes in (self.episodes or {}).items():
            if metric in told:
                raise ValueError(f"episodes.{metric}: the metric is in values too; give one")
            try:
                _mean_and_sem(episodes)
            except (OverflowError, ValueError):
                raise ValueError(
                    f"episodes.{metric}: their mean and spread must be finite numbers"
                ) from None
        return self

    def observed(self) -> tuple[dict[str, float] | None, dict[str, float] | None]:
        """The values and standard errors to store: ``values`` and ``sems`` with each
        episode metric's mean and standard error of the mean (sample std / sqrt(n))."""
        if self.values is None and self.episodes is None:
            return None, None
        values = dict(self.values or {})
        sems = dict(self.sems or {})
        for metric, episodes in (self.episodes or {}).items():
            values[metric], sems[metric] = _mean_and_sem(episodes)
        return values, sems or None


def _mean_and_sem(episodes: Sequence[float]) -> tuple[float, float]:
    """The mean of ``n >= 2`` values and its standard error (sample std / sqrt(n)).

    Raises:
        OverflowError, ValueError: the mean or the spread is not a finite number.
    """
    n = len(episodes)
    mean = math.fsum(episodes) / n
    variance = math.fsum((v - mean) ** 2 for v in episodes) / (n - 1)
    sem = math.sqrt(variance / n)
    if not (math.isfinite(mean) and math.isfinite(sem)):
        raise ValueError("not finite")
    return mean, sem


class AttachRequest(WireModel):
    """Body of ``POST /v1/studies/{id}/trials``: a policy evaluated elsewhere (warm start)."""

    policy: GMMPolicy
    values: MetricValues


class TrialList(WireModel):
    trials: list[TrialPublic]


# --------------------------------------------------------------------------------------------
# Progress: what a watcher (the dashboard) reads
# --------------------------------------------------------------------------------------------

#: Where a trial came from: the Sobol design, the GP, attached (evaluated elsewhere), or
#: ``ask`` (asked before the service recorded Sobol or GP).
TrialOrigin = Literal[Suggester, "attach", "ask"]
#: Sort orders of ``GET /v1/studies/{id}/trial-page``: by number or by the objective's value.
TrialOrder = Literal["number", "-number", "value", "-value"]


class StudyProgress(WireModel):
    """Where a study stands: counts, best value, the kernel in use, the last activity."""

    id: str
    name: str
    created_at: datetime
    kernel: KernelName = Field(description="The study's kernel setting")
    model_kernel: FittedKernelName | None = Field(
        description="The kernel of the model in use (the chosen one for `auto`); null "
        "before the first fit"
    )
    metric: MetricName
    goal: Goal
    n_trials: WireInt
    n_completed: WireInt
    n_pending: WireInt
    n_failed: WireInt
    best_value: float | None = Field(
        description="Best completed value of the objective among the trials that meet the "
        "constraints; null before one does, and for a study with several objectives"
    )
    last_activity_at: datetime = Field(
        description="The latest ask, attach or finish (the study's creation before any)"
    )
    version: WireInt = Field(
        description="Changes whenever the study's trials change: poll it to know when to "
        "reload the rest"
    )


class StudyProgressList(WireModel):
    studies: list[StudyProgress]


class TrialHistory(WireModel):
    """Every trial of a study as columns (no policies), by number: what a progress curve
    needs, small enough for 10,000 trials."""

    metric: MetricName
    goal: Goal
    n_initial: WireInt = Field(description="The study's Sobol design size")
    number: list[WireInt]
    status: list[TrialStatus]
    source: list[TrialOrigin] = Field(
        description="`sobol` (the initial design), `gp` (the model's suggestion), `attach` "
        "(evaluated elsewhere), or `ask` (asked before the service recorded which)"
    )
    value: list[float | None] = Field(
        description="The objective's value of a completed trial, else null"
    )
    best: list[float | None] = Field(
        description="Best value so far, after each trial (feasible trials only; null for "
        "a study with several objectives)"
    )
    kernel: list[FittedKernelName | None] = Field(
        default_factory=list,
        description="The kernel of the GP that suggested each trial (for `auto`, the one "
        "chosen then); null for other trials",
    )


class TrialPage(WireModel):
    """One page of a study's trials."""

    trials: list[TrialPublic]
    total: WireInt = Field(description="Trials that match the filter, over all pages")
    offset: WireInt
    limit: WireInt


class PolicyReference(WireModel):
    """A policy's GMR reference: the conditional mean (and standard deviation) of its output
    dimensions at the study's declared query points."""

    inputs: list[WireInt]
    outputs: list[WireInt]
    points: list[list[float]] = Field(description="``P x I`` query points")
    mean: list[list[float]] = Field(description="``P x O`` conditional means")
    std: list[list[float]] = Field(description="``P x O`` conditional standard deviations")


# --------------------------------------------------------------------------------------------
# Model and predictions
# --------------------------------------------------------------------------------------------


class KernelCandidate(WireModel):
    """One kernel that ``auto`` fitted, and how well it explains the data."""

    kernel: FittedKernelName
    n_observations: WireInt = Field(description="Observations the candidate was fitted on")
    loo_log_density: float | None = Field(
        default=None,
        description="Mean leave-one-out predictive log density per observation (closed "
        "form), on the standardised objective; higher is better",
    )
    log_evidence: float | None = Field(
        default=None,
        description="Log marginal likelihood plus log priors per observation, at the fit",
    )


class FailureModelSummary(WireModel):
    """The study's failure model: a GP on the success indicator of its completed (1) and
    told-failed (0) trials, whose probability of success weighs the acquisition."""

    n_failures: WireInt = Field(description="Trials told failed (expired leases not counted)")
    n_successes: WireInt = Field(description="Completed trials")
    lengthscales: list[float] = Field(
        description="Fitted ARD lengthscales over the unit cube, one per coordinate"
    )


class TrustRegionSummary(WireModel):
    """The trust region the next GP ask optimises in (``GET /model``)."""

    length: float = Field(description="Side of the box in units of the unit cube")
    lower: list[float] = Field(description="The box's lower corner in the unit cube (d)")
    upper: list[float] = Field(description="The box's upper corner in the unit cube (d)")
    centre_trial: WireInt = Field(description="Number of the best trial, the box's centre")
    successes: WireInt = Field(description="Improving GP trials in a row")
    failures: WireInt = Field(description="Non-improving GP trials in a row")
    restarts: WireInt = Field(description="Times the box fell below min_length and restarted")


class ModelSummary(WireModel):
    """The study's fitted GP, as ``GET /v1/studies/{id}/model`` reports it."""

    metric: str | None = Field(
        default=None,
        description="The metric this GP models: the first objective's, or the one asked for "
        "with `?metric=` (a second objective, a constrained metric)",
    )
    kernel: FittedKernelName = Field(description="The kernel of the model in use")
    requested_kernel: KernelName = Field(
        default="auto", description="The study's kernel setting (`auto` chooses `kernel`)"
    )
    candidates: list[KernelCandidate] = Field(
        default_factory=list,
        description="`auto` only: every kernel it compared at its last choice",
    )
    selection: SelectionCriterion | None = Field(
        default=None, description="`auto` only: the score it chooses by"
    )
    n_observations: WireInt
    component_relevance: list[float] = Field(
        description="Share of the posterior mean's variance owed to each mixture component "
        "(total-effect sensitivity indices, normalised to sum to 1)."
    )
    component_lengthscales: list[float] | None = Field(
        default=None, description="gmm-ard only: eq. 4's lengthscale of each component."
    )
    lengthscales: list[float]
    outputscale: float
    noise: float
    failures: FailureModelSummary | None = Field(
        default=None,
        description="The failure model, once the study has a trial told failed and a "
        "completed one; else null",
    )
    trust_region: TrustRegionSummary | None = Field(
        default=None,
        description="A study with a trust region: the box its next GP ask optimises in "
        "(on the first objective's summary)",
    )


class PredictRequest(WireModel):
    policies: list[GMMPolicy] = Field(min_length=1, max_length=1000)
    metric: str | None = Field(
        default=None,
        description="The modelled metric to predict (a second objective, a constrained "
        "metric); null: the first objective's",
    )


class PredictResponse(WireModel):
    """Posterior mean and standard deviation, in the metric's units."""

    mean: list[float]
    std: list[float]


class ErrorBody(WireModel):
    """Every 4xx and 5xx carries this body."""

    error: str = Field(description="Machine-readable error type", examples=["not_found"])
    detail: str = Field(description="What went wrong, naming the field where there is one")
    field: str | None = Field(default=None, examples=["policy.covariances"])
