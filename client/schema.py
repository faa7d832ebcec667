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
from datetime import datetime
from typing import Annotated, Literal

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    Strict,
    model_validator,
)

KernelName = Literal["gmm-ard", "gmm", "euclidean"]
CovarianceKind = Literal["diagonal", "full"]
WeightsKind = Literal["learned", "equal"]
Goal = Literal["minimize", "maximize"]
TrialStatus = Literal["pending", "completed", "failed"]
#: Why a trial failed: its worker told so, or no heartbeat came within the service's lease.
FailureReason = Literal["reported", "lease_expired"]

#: Largest mixture a study may declare; the kernel's cost grows like K² per pair of policies.
MAX_COMPONENTS = 32
#: Largest dimension of one component.
MAX_DIMS = 12
#: Tolerance of the checks that a covariance is symmetric and weights sum to one.
SYMMETRY_TOLERANCE = 1e-8
SIMPLEX_TOLERANCE = 1e-6


#: A finite JSON number: integers are accepted, ``true`` and ``"1.5"`` are not (pydantic's
#: lax mode would read them as 1.0 and 1.5, hiding a client's bug).
FiniteFloat = Annotated[float, Strict(), Field(allow_inf_nan=False)]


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


class SpaceSpec(WireModel):
    """The search space of GMM policies with K components in D dimensions.

    ``mean_bounds`` is either D ``[low, high]`` pairs shared by every component or K lists of
    D pairs (one box per component). A dimension whose low equals its high is fixed, e.g. each
    component's time coordinate in a time-indexed policy. ``std_bounds`` is one pair for every
    dimension or D pairs. Full covariances are parameterised by partial correlations in
    ``[-correlation_bound, correlation_bound]``, so every point of the box is positive
    definite. Learned weights are a softmax of logits in ``[-weight_logit_bound,
    weight_logit_bound]`` with component 0's logit held at 0.
    """

    n_components: int = Field(strict=True, ge=1, le=MAX_COMPONENTS, examples=[4])
    n_dims: int = Field(strict=True, ge=1, le=MAX_DIMS, examples=[3])
    mean_bounds: list[Bound] | list[Annotated[list[Bound], Field(min_length=1)]] = Field(
        examples=[[[0.0, 1.0], [-0.5, 0.5], [0.2, 0.9]]],
        min_length=1,
        max_length=MAX_COMPONENTS,
    )
    std_bounds: Bound | Annotated[list[Bound], Field(min_length=1)] = Field(examples=[[0.05, 0.3]])
    covariance: CovarianceKind = "diagonal"
    weights: WeightsKind = "equal"
    correlation_bound: float = Field(default=0.9, gt=0.0, lt=1.0)
    weight_logit_bound: float = Field(default=3.0, gt=0.0, le=20.0)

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
        for d, pair in enumerate(self.std_bounds_per_dim_or_none() or []):
            _check_bound(pair, f"std_bounds[{d}]", positive=True)
        if self.std_bounds_per_dim_or_none() is None:
            raise ValueError(
                f"std_bounds: expected one [low, high] pair or {D} pairs, "
                f"got {len(self.std_bounds)} entries"
            )
        return self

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

    def std_bounds_per_dim_or_none(self) -> list[list[float]] | None:
        sb = self.std_bounds
        if sb and isinstance(sb[0], list):
            pairs: list[list[float]] = sb  # type: ignore[assignment]
            return [list(p) for p in pairs] if len(pairs) == self.n_dims else None
        single: list[float] = sb  # type: ignore[assignment]
        return [list(single) for _ in range(self.n_dims)]

    def std_bounds_per_dim(self) -> list[list[float]]:
        """The standard-deviation bounds of every dimension, ``D x 2``."""
        pairs = self.std_bounds_per_dim_or_none()
        assert pairs is not None  # checked by the model validator
        return pairs


def _cholesky_failure(matrix: list[list[float]]) -> int | None:
    """The 0-based index of the first non-positive pivot of ``matrix``, or ``None`` if PD."""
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
    return None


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


# --------------------------------------------------------------------------------------------
# Studies
# --------------------------------------------------------------------------------------------

MetricName = Annotated[
    str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z_][A-Za-z0-9_.\-]*$")
]


class ObjectiveSpec(WireModel):
    """Which reported metric the study optimises, and in which direction."""

    metric: MetricName = Field(examples=["cost"])
    goal: Goal = "minimize"


class StudyCreate(WireModel):
    """Body of ``POST /v1/studies``."""

    name: PlainStr = Field(min_length=1, max_length=200, examples=["reach-f2"])
    space: SpaceSpec
    objective: ObjectiveSpec
    kernel: KernelName = "gmm-ard"
    n_initial: int = Field(
        default=8, strict=True, ge=1, le=1000, description="Sobol trials before the GP"
    )
    seed: int | None = Field(default=None, strict=True, ge=0, le=2**31 - 1)


class StudyPublic(WireModel):
    """A study as the API returns it."""

    id: str
    name: str
    space: SpaceSpec
    objective: ObjectiveSpec
    kernel: KernelName
    n_initial: int
    seed: int | None
    created_at: datetime
    n_trials: int = 0
    n_completed: int = 0


class StudyList(WireModel):
    studies: list[StudyPublic]


# --------------------------------------------------------------------------------------------
# Trials
# --------------------------------------------------------------------------------------------

WorkerId = Annotated[PlainStr, Field(min_length=1, max_length=128)]
MetricValues = Annotated[dict[MetricName, FiniteFloat], Field(min_length=1, max_length=64)]


class AskRequest(WireModel):
    """Body of ``POST /v1/studies/{id}/ask``. A retried ask with the same ``worker_id`` returns
    that worker's pending trials instead of creating new ones."""

    count: int = Field(default=1, strict=True, ge=1, le=64)
    worker_id: WorkerId | None = None


class TrialPublic(WireModel):
    """A trial: one policy to evaluate, and (once told) its result."""

    id: str
    number: int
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


class AskResponse(WireModel):
    trials: list[TrialPublic]


class TellRequest(WireModel):
    """Body of ``POST /v1/studies/{id}/tell``: either ``values`` (completed) or
    ``status: "failed"``."""

    trial_id: PlainStr = Field(min_length=1, max_length=64)
    values: MetricValues | None = None
    status: Literal["completed", "failed"] = "completed"

    @model_validator(mode="after")
    def _values_xor_failed(self) -> TellRequest:
        if self.status == "completed" and self.values is None:
            raise ValueError("values: required unless status is 'failed'")
        if self.status == "failed" and self.values is not None:
            raise ValueError("values: a failed trial carries no values")
        return self


class AttachRequest(WireModel):
    """Body of ``POST /v1/studies/{id}/trials``: a policy evaluated elsewhere (warm start)."""

    policy: GMMPolicy
    values: MetricValues


class TrialList(WireModel):
    trials: list[TrialPublic]


# --------------------------------------------------------------------------------------------
# Model and predictions
# --------------------------------------------------------------------------------------------


class ModelSummary(WireModel):
    """The study's fitted GP, as ``GET /v1/studies/{id}/model`` reports it."""

    kernel: KernelName
    n_observations: int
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


class PredictRequest(WireModel):
    policies: list[GMMPolicy] = Field(min_length=1, max_length=1000)


class PredictResponse(WireModel):
    """Posterior mean and standard deviation, in the objective's units."""

    mean: list[float]
    std: list[float]


class ErrorBody(WireModel):
    """Every 4xx and 5xx carries this body."""

    error: str = Field(description="Machine-readable error type", examples=["not_found"])
    detail: str = Field(description="What went wrong, naming the field where there is one")
    field: str | None = Field(default=None, examples=["policy.covariances"])
