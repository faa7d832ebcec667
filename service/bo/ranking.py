"""Which trial a fitted GP names the best: its posterior means, with ties broken by each
trial's value shrunk by its standard error (``GET /best?by=model``)."""

from __future__ import annotations

from collections.abc import Sequence


def best_by_model(
    values: Sequence[float],
    errors: Sequence[float],
    means: Sequence[float],
    numbers: Sequence[int],
    sign: float,
) -> int:
    """The index of the trial whose GP posterior mean is best (``sign``: +1 maximise, -1
    minimise); every sequence has one entry per completed trial: its told value, the
    value's standard error (0 if none was told), the posterior mean and the trial number.

    Means equal to rounding are ties, which a flat GP makes of every trial (a fit at a few
    noisy points may explain all their spread as noise: outputscale ~0): the model then
    cannot tell them apart, so the ties are ranked by each trial's own value shrunk toward
    the others' by its standard error (a random-effects estimate, DerSimonian-Laird), so
    a lucky value with a large error is not taken for the best; then by lower number."""
    signed_values = [sign * v for v in values]
    signed = [sign * m for m in means]
    top = max(signed)
    spread = max(signed_values) - min(signed_values)
    tolerance = 1e-9 * max(spread, abs(top), 1e-300)
    tied = [i for i, m in enumerate(signed) if top - m <= tolerance]
    shrunk = shrunk_values([signed_values[i] for i in tied], [errors[i] for i in tied])
    ranked = zip(tied, shrunk, strict=True)
    return max(ranked, key=lambda pair: (pair[1], -numbers[pair[0]]))[0]


def shrunk_values(values: Sequence[float], errors: Sequence[float]) -> list[float]:
    """Each value's random-effects estimate: ``mu + tau2 / (tau2 + v_i) * (y_i - mu)``, with
    ``v_i`` its standard error squared, the between-trial variance ``tau2`` by
    DerSimonian-Laird's moments and ``mu`` the precision-weighted mean; a value without an
    error (0) is its own estimate."""
    spread = max(values) - min(values) if values else 0.0
    if len(values) < 2 or spread == 0.0 or max(errors) == 0.0:
        return list(values)
    # In units of the spread, so nothing overflows; a value told without an error weighs as
    # one known to a part in a million of the spread, one with an error a million times
    # the spread as one that says nothing.
    base = min(values)
    scaled = [(y - base) / spread for y in values]
    ratios = [min(max(e / spread, 1e-6), 1e6) for e in errors]
    variances = [r * r for r in ratios]
    weights = [1.0 / v for v in variances]
    total = sum(weights)
    fixed = sum(w * y for w, y in zip(weights, scaled, strict=True)) / total
    q = sum(w * (y - fixed) ** 2 for w, y in zip(weights, scaled, strict=True))
    denominator = total - sum(w * w for w in weights) / total
    tau2 = max(0.0, (q - (len(values) - 1)) / denominator) if denominator > 0 else 0.0
    if tau2 == 0.0:  # no spread beyond the errors: every trial estimates the same mean
        return [base + spread * fixed] * len(values)
    random_weights = [1.0 / (v + tau2) for v in variances]
    mu = sum(w * y for w, y in zip(random_weights, scaled, strict=True)) / sum(random_weights)
    return [
        base + spread * (mu + tau2 / (tau2 + v) * (y - mu))
        for y, v in zip(scaled, variances, strict=True)
    ]
