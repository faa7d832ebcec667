"""Demonstrations: read demonstrated trajectories and fit a GMM policy to them by EM.

A demonstration is an ``n x D`` array of rows ``(t, x, y, …)``: time first, then the
outputs the policy produces (hand or joint coordinates). Several demonstrations are stacked
into one sample of the joint density ``p(t, x, y, …)`` and fitted by expectation
maximisation (scikit-learn's :class:`~sklearn.mixture.GaussianMixture`, k-means
initialisation, several starts, a fixed seed); conditioning the fitted mixture on ``t`` (GMR)
gives the policy's reference trajectory. This is the usual start of direct policy search on
a GMM: a user records a few kinesthetic demonstrations, fits the mixture, then adapts it with
BO (``SpaceSpec`` boxes around it).

Files (:func:`load_demonstrations`):

* ``.csv``: one demonstration per file, one row per line, comma-separated numbers; a first
  line that is not numeric is a header and is skipped, lines starting with ``#`` and blank
  lines are skipped.
* ``.json``: a list of rows (one demonstration), a list of such lists (several), or an
  object ``{"demonstrations": [...]}`` holding the latter.
* ``.npy``: a 2-D array (one demonstration) or a 3-D array (several of equal length).
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from gmmbo.client.schema import CovarianceKind, GMMPolicy
from gmmbo.simulator.errors import SimulatorError
from gmmbo.simulator.kinematics import FloatArray
from gmmbo.simulator.policy import policy_from_arrays

#: The variance added to every covariance's diagonal during EM (scikit-learn's ``reg_covar``):
#: keeps a component that sits on a few nearly collinear points positive definite.
DEFAULT_REGULARISATION = 1e-6
#: EM starts from this many k-means initialisations and keeps the best likelihood.
DEFAULT_STARTS = 5
SUFFIXES = (".csv", ".json", ".npy")


class InvalidDemonstrationError(SimulatorError, ValueError):
    """Demonstrations that cannot be fitted: unreadable, ragged, non-finite, too few points
    for the mixture's parameters. The message is one line and names the file or argument."""


@dataclass(frozen=True)
class FittedDemonstrations:
    """A fitted policy and what it was fitted on.

    Attributes:
        policy: the mixture, components sorted by their mean time.
        demonstrations: the demonstrations (each ``n_i x D``).
        log_likelihood: the mean log density per row of the stacked data under the policy.
        n_parameters: the mixture's free parameters (weights, means, covariances).
    """

    policy: GMMPolicy
    demonstrations: list[FloatArray]
    log_likelihood: float
    n_parameters: int


def n_mixture_parameters(n_components: int, n_dims: int, covariance: CovarianceKind) -> int:
    """The free parameters of a ``K``-component mixture in ``D`` dimensions.

    ``K − 1`` weights, ``K·D`` means and ``K·D(D + 1)/2`` (full) or ``K·D`` (diagonal)
    covariance entries.
    """
    per_covariance = n_dims * (n_dims + 1) // 2 if covariance == "full" else n_dims
    return (n_components - 1) + n_components * (n_dims + per_covariance)


def _as_demonstration(rows: Any, where: str) -> FloatArray:
    """One demonstration as an ``n x D`` float array, with one-line errors naming ``where``."""
    if isinstance(rows, list):
        if not rows:
            raise InvalidDemonstrationError(f"{where}: a demonstration is a non-empty list of rows")
        widths = {len(row) if isinstance(row, list) else -1 for row in rows}
        if -1 in widths:
            raise InvalidDemonstrationError(f"{where}: every row must be a list of numbers")
        if len(widths) > 1:
            first = len(rows[0])
            bad = next(i for i, row in enumerate(rows) if len(row) != first)
            raise InvalidDemonstrationError(
                f"{where}: ragged rows: row 0 has {first} values, row {bad} has {len(rows[bad])}"
            )
    try:
        array = np.asarray(rows, dtype=np.float64)
    except (TypeError, ValueError):
        raise InvalidDemonstrationError(f"{where}: every value must be a number") from None
    if array.ndim != 2:
        raise InvalidDemonstrationError(
            f"{where}: a demonstration is a 2-D array of rows (t, x, ...), got {array.ndim}-D"
        )
    if array.shape[1] < 2:
        raise InvalidDemonstrationError(
            f"{where}: rows need a time and at least one output (t, x, ...), "
            f"got {array.shape[1]} column"
        )
    if array.shape[0] < 2:
        raise InvalidDemonstrationError(f"{where}: a demonstration needs at least 2 rows")
    bad_rows = np.flatnonzero(~np.isfinite(array).all(axis=1))
    if bad_rows.size:
        raise InvalidDemonstrationError(
            f"{where}: row {int(bad_rows[0])} holds a NaN or infinite value"
        )
    return array


def _csv_rows(path: Path) -> list[list[float]]:
    rows: list[list[float]] = []
    with path.open(newline="") as handle:
        for line_number, fields in enumerate(csv.reader(handle), start=1):
            cells = [cell.strip() for cell in fields]
            if not any(cells) or cells[0].startswith("#"):
                continue
            try:
                row = [float(cell) for cell in cells]
            except ValueError:
                if not rows and line_number == 1:
                    continue  # a header
                raise InvalidDemonstrationError(
                    f"{path}: line {line_number} is not a row of numbers: {','.join(cells)[:60]!r}"
                ) from None
            if rows and len(row) != len(rows[0]):
                raise InvalidDemonstrationError(
                    f"{path}: ragged rows: line {line_number} has {len(row)} values, "
                    f"the first row has {len(rows[0])}"
                )
            rows.append(row)
    return rows


def _read_file(path: Path) -> list[FloatArray]:
    suffix = path.suffix.lower()
    if suffix not in SUFFIXES:
        expected = ", ".join(SUFFIXES)
        raise InvalidDemonstrationError(
            f"{path}: unknown file type {suffix or '(none)'!r}; expected one of {expected}"
        )
    try:
        if suffix == ".csv":
            return [_as_demonstration(_csv_rows(path), str(path))]
        if suffix == ".npy":
            array = np.load(path, allow_pickle=False)
            if array.ndim == 3:
                return [_as_demonstration(a, f"{path}[{i}]") for i, a in enumerate(array)]
            return [_as_demonstration(array, str(path))]
        data = json.loads(path.read_text())
    except InvalidDemonstrationError:
        raise
    except OSError as exc:
        raise InvalidDemonstrationError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except (ValueError, UnicodeDecodeError) as exc:
        raise InvalidDemonstrationError(f"{path}: not valid {suffix[1:]}: {exc}") from None
    if isinstance(data, dict):
        if "demonstrations" not in data:
            raise InvalidDemonstrationError(
                f'{path}: a JSON object must hold a "demonstrations" list'
            )
        data = data["demonstrations"]
        if not isinstance(data, list) or not all(isinstance(d, list) for d in data):
            raise InvalidDemonstrationError(
                f"{path}: demonstrations must be a list of demonstrations"
            )
        nested = True
    else:
        # a list of rows, or a list of demonstrations (lists of rows)
        nested = (
            isinstance(data, list)
            and bool(data)
            and isinstance(data[0], list)
            and bool(data[0])
            and isinstance(data[0][0], list)
        )
    if nested:
        if not data:
            raise InvalidDemonstrationError(f"{path}: no demonstrations")
        return [_as_demonstration(d, f"{path}: demonstration {i}") for i, d in enumerate(data)]
    return [_as_demonstration(data, str(path))]


def load_demonstrations(paths: Sequence[str | Path]) -> list[FloatArray]:
    """Read demonstrations from files (see the module docstring for the formats).

    Returns:
        the demonstrations, each an ``n_i x D`` array, all with the same ``D``.

    Raises:
        InvalidDemonstrationError: one line naming the file and the problem.
    """
    if not paths:
        raise InvalidDemonstrationError("no demonstration files given")
    demonstrations = [demo for path in paths for demo in _read_file(Path(path))]
    return check_demonstrations(demonstrations)


def check_demonstrations(demonstrations: Sequence[npt.ArrayLike]) -> list[FloatArray]:
    """Validate in-memory demonstrations (each ``n_i x D`` rows, one ``D`` for all)."""
    if not demonstrations:
        raise InvalidDemonstrationError("no demonstrations")
    checked = [_as_demonstration(d, f"demonstration {i}") for i, d in enumerate(demonstrations)]
    widths = [d.shape[1] for d in checked]
    if len(set(widths)) > 1:
        bad = next(i for i, w in enumerate(widths) if w != widths[0])
        raise InvalidDemonstrationError(
            f"demonstration {bad} has {widths[bad]} columns, demonstration 0 has {widths[0]}: "
            "every demonstration needs the same (t, x, ...) columns"
        )
    return checked


def fit_policy(
    demonstrations: Sequence[npt.ArrayLike],
    n_components: int,
    *,
    covariance: CovarianceKind = "full",
    seed: int = 0,
    regularisation: float = DEFAULT_REGULARISATION,
    starts: int = DEFAULT_STARTS,
) -> FittedDemonstrations:
    """Fit a ``K``-component GMM policy to demonstrations by EM (scikit-learn).

    Args:
        demonstrations: each an ``n_i x D`` array (or list of rows) of ``(t, x, y, …)``.
        n_components: ``K ≥ 1``.
        covariance: ``"full"`` or ``"diagonal"`` covariances.
        seed: the seed of EM's k-means initialisations (the fit is deterministic given it).
        regularisation: the variance added to each covariance's diagonal (``reg_covar``).
        starts: EM restarts; the best likelihood is kept.

    Returns:
        the policy (``K`` components over ``D`` dimensions, sorted by their mean time, the
        first column) and fit diagnostics.

    Raises:
        InvalidDemonstrationError: bad demonstrations, ``K < 1``, or fewer rows in total than
            the mixture has parameters.
    """
    # Imported here: only this needs scikit-learn (and its threadpoolctl).
    from sklearn.mixture import GaussianMixture
    from threadpoolctl import threadpool_limits

    if isinstance(n_components, bool) or not isinstance(n_components, int) or n_components < 1:
        raise InvalidDemonstrationError(
            f"n_components: a mixture needs at least 1 component, got {n_components!r}"
        )
    if covariance not in ("full", "diagonal"):
        raise InvalidDemonstrationError(f"covariance: 'full' or 'diagonal', got {covariance!r}")
    if not (math.isfinite(regularisation) and regularisation > 0):
        raise InvalidDemonstrationError(
            f"regularisation: must be a positive number, got {regularisation!r}"
        )
    if starts < 1:
        raise InvalidDemonstrationError(f"starts: at least 1, got {starts!r}")
    checked = check_demonstrations(demonstrations)
    data = np.concatenate(checked, axis=0)
    n_rows, n_dims = data.shape
    n_parameters = n_mixture_parameters(n_components, n_dims, covariance)
    if n_rows < n_parameters:
        raise InvalidDemonstrationError(
            f"demonstrations: {n_rows} rows in all, fewer than the {n_parameters} parameters of "
            f"a {n_components}-component {covariance} mixture in {n_dims} dimensions "
            "(record more points or use fewer components)"
        )
    distinct = np.unique(data, axis=0).shape[0]
    if distinct < n_components:
        raise InvalidDemonstrationError(
            f"demonstrations: only {distinct} distinct rows for {n_components} components"
        )
    # D x D matrices: BLAS threads only add overhead (and contend on a loaded machine).
    with threadpool_limits(limits=1):
        mixture = GaussianMixture(
            n_components=n_components,
            covariance_type="full" if covariance == "full" else "diag",
            reg_covar=regularisation,
            n_init=starts,
            random_state=seed,
            max_iter=500,
        ).fit(data)
    order = np.argsort(mixture.means_[:, 0], kind="stable")
    weights = mixture.weights_[order]
    means = mixture.means_[order]
    raw = mixture.covariances_[order]
    covariances = raw if covariance == "full" else np.stack([np.diag(v) for v in raw])
    policy = policy_from_arrays(weights / weights.sum(), means, covariances)
    return FittedDemonstrations(
        policy=policy,
        demonstrations=checked,
        log_likelihood=float(mixture.score(data)),
        n_parameters=n_parameters,
    )
