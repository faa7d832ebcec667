"""Policies on the wire (``gmmbo.client.schema.GMMPolicy``) and as numpy arrays.

The simulator takes the service's policy format, ``{weights: [K], means: [K][D],
covariances: [K][D][D]}``, and validates it with the wire schema (pydantic only; no torch, no
``service``), turning pydantic's report into one line that names the field.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from pydantic import ValidationError

from gmmbo.client.schema import GMMPolicy
from gmmbo.simulator.errors import InvalidPolicyError
from gmmbo.simulator.kinematics import FloatArray

PolicyLike = GMMPolicy | Mapping[str, Any]


def validation_message(error: ValidationError) -> str:
    """One line from a pydantic error: ``field: message`` for each problem, ``; ``-joined.

    Fields are written as in the schema's own messages, e.g. ``means[0][2]``.
    """
    parts = []
    for item in error.errors():
        where = "".join(
            f"[{part}]" if isinstance(part, int) else f".{part}" for part in item["loc"]
        )
        where = where.removeprefix(".")
        message = str(item["msg"]).removeprefix("Value error, ")
        # the schema's own messages already start with the field they are about
        named = bool(where) and message.startswith(str(item["loc"][0]))
        parts.append(message if named or not where else f"{where}: {message}")
    return "; ".join(parts).replace("\n", " ")


def parse_policy(policy: PolicyLike) -> GMMPolicy:
    """Validate ``policy`` (a :class:`GMMPolicy` or its JSON dict).

    Raises:
        InvalidPolicyError: with a one-line message naming the offending field.
    """
    if isinstance(policy, GMMPolicy):
        return policy
    if not isinstance(policy, Mapping):
        raise InvalidPolicyError(
            "a policy is a JSON object {weights, means, covariances}, "
            f"got {type(policy).__name__}"
        )
    try:
        return GMMPolicy.model_validate(dict(policy))
    except ValidationError as exc:
        raise InvalidPolicyError(validation_message(exc)) from None


@dataclass(frozen=True)
class MixtureArrays:
    """A GMM as arrays: ``weights`` (``K``), ``means`` (``K x D``), ``covariances``
    (``K x D x D``)."""

    weights: FloatArray
    means: FloatArray
    covariances: FloatArray

    @property
    def n_components(self) -> int:
        return int(self.weights.shape[0])

    @property
    def n_dims(self) -> int:
        return int(self.means.shape[1])

    def to_policy(self) -> GMMPolicy:
        """The wire policy (validated; covariances are symmetrised first)."""
        return policy_from_arrays(self.weights, self.means, self.covariances)


def policy_arrays(policy: PolicyLike) -> MixtureArrays:
    """Validate ``policy`` and return it as float arrays.

    Raises:
        InvalidPolicyError: if the policy is malformed.
    """
    parsed = parse_policy(policy)
    return MixtureArrays(
        weights=np.array(parsed.weights, dtype=np.float64),
        means=np.array(parsed.means, dtype=np.float64),
        covariances=np.array(parsed.covariances, dtype=np.float64),
    )


def policy_from_arrays(
    weights: npt.ArrayLike, means: npt.ArrayLike, covariances: npt.ArrayLike
) -> GMMPolicy:
    """Build a wire policy from a ``K`` array, a ``K x D`` array and a ``K x D x D`` array.

    Raises:
        InvalidPolicyError: if the result is not a valid policy.
    """
    cov = np.asarray(covariances, dtype=np.float64)
    cov = 0.5 * (cov + np.swapaxes(cov, -1, -2))  # exact symmetry survives the JSON round trip
    return parse_policy(
        {
            "weights": np.asarray(weights, dtype=np.float64).tolist(),
            "means": np.asarray(means, dtype=np.float64).tolist(),
            "covariances": cov.tolist(),
        }
    )
