"""Study operations: which GP an ask uses while fits run in the background."""

from __future__ import annotations

import dataclasses
import itertools
import threading
from pathlib import Path

import pytest
import torch

from gmmbo.client.schema import AttachRequest, GMMPolicy, ModelSummary, StudyCreate, TellRequest
from gmmbo.service.bo.suggest import AcquisitionSettings
from gmmbo.service.model_cache import MAX_FIT_LAG, allowed_fit_lag, data_key
from gmmbo.service.operations import AskResult, StudyOperations, request_fingerprint
from gmmbo.service.prepared import PreparedStock
from gmmbo.service.settings import Settings
from gmmbo.service.storage import SQLStorage
from gmmbo.service.storage.records import thaw_json
from tests.service.gated_fits import GatedFits, wait_until

FAST = AcquisitionSettings(num_restarts=2, raw_samples=32, max_iterations=15, fit_restarts=1)


def make_operations(
    tmp_path: Path, *, background_fits: bool = True, **settings: object
) -> StudyOperations:
    url = f"sqlite:///{tmp_path / 'ops.db'}"
    storage = SQLStorage(url)
    storage.upgrade_schema()
    options = Settings(database_url=url, gp_fit_mode="thread", log_level="warning", **settings)  # type: ignore[arg-type]
    return StudyOperations(storage, options, acquisition=FAST, background_fits=background_fits)


SPEC = StudyCreate.model_validate(
    {
        "name": "lag",
        "space": {
            "n_components": 2,
            "n_dims": 2,
            "mean_bounds": [[-1, 1], [-1, 1]],
            "std_bounds": [0.1, 0.4],
        },
        "objective": {"metric": "cost"},
        "n_initial": 3,
        "seed": 0,
    }
)


def cost(policy: dict) -> float:
    return float(sum((m - 0.3) ** 2 for m in policy["means"][1]))


def test_an_ask_never_uses_hyperparameters_fitted_on_much_less_data(tmp_path: Path) -> None:
    operations = make_operations(tmp_path)
    try:
        # Unseeded: a seeded study's only worker always gets an exact fit.
        study = operations.create_study(SPEC.model_copy(update={"seed": None}))
        for _ in range(4):  # Sobol trials, then a first GP ask (which fits)
            (trial,) = operations.ask(study.id, 1, "w").trials
            operations.tell(
                study.id, TellRequest(trial_id=trial.id, values={"cost": cost(dict(trial.policy))})
            )
        # Many observations arrive at once (warm start from elsewhere): the last fit saw 4.
        space = operations.models.entry(operations.get_study(study.id)).space
        for policy in space.to_policies(space.sample(16, seed=5)):
            operations.attach(
                study.id, AttachRequest(policy=policy, values={"cost": cost(policy.model_dump())})
            )
        (trial,) = operations.ask(study.id, 1, "w").trials
        cache = operations.models.entry(operations.get_study(study.id))
        assert cache.model is not None
        assert cache.model.n_observations == 20
        # The model the ask used was fitted on (nearly) all 20 observations, not carried
        # over from the fit on 4.
        assert cache.fitted_n is not None and cache.fitted_n >= 20 - int(MAX_FIT_LAG * 20)
        assert torch.isfinite(cache.model.predict_mean(space.sample(3, seed=1))).all()
    finally:
        operations.close()
        operations.storage.close()


def test_concurrent_identical_asks_return_one_set_of_trials_with_their_own_policies(
    tmp_path: Path,
) -> None:
    """Two asks by one worker at once: both see no pending trial, both compute, the second
    insert returns the first's trials. Their cached encodings must be the stored policies'."""
    operations = make_operations(tmp_path)
    try:
        study = operations.create_study(SPEC)
        for _ in range(4):
            (trial,) = operations.ask(study.id, 1, "w").trials
            operations.tell(
                study.id, TellRequest(trial_id=trial.id, values={"cost": cost(dict(trial.policy))})
            )
        results: list = []
        barrier = threading.Barrier(2)

        def ask() -> None:
            barrier.wait()
            results.append(operations.ask(study.id, 2, "racer"))

        threads = [threading.Thread(target=ask) for _ in range(2)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        ids = [sorted(t.id for t in result.trials) for result in results]
        assert ids[0] == ids[1] and len(ids[0]) == 2
        assert operations.get_study(study.id).n_trials == 6
        cache = operations.models.entry(operations.get_study(study.id))
        for trial in results[0].trials:
            stored = GMMPolicy.model_validate(thaw_json(trial.policy))
            assert torch.allclose(cache.encoded[trial.id], cache.space.encode(stored), atol=1e-9)
    finally:
        operations.close()
        operations.storage.close()


def test_an_ask_and_a_model_read_wait_for_the_background_fit_of_their_data(
    tmp_path: Path,
) -> None:
    """Single-flight: the fit on 5 trials runs once (held open until both others wait for
    it); the ask and the model read get its result instead of fitting again."""
    operations = make_operations(tmp_path)
    fits = GatedFits(held_n=5)
    operations.models._fits.close()
    operations.models._fits = fits
    models = operations.models
    try:
        study = operations.create_study(SPEC)
        space = models.entry(study).space
        policies = space.to_policies(space.sample(5, seed=2))
        for policy in policies[:4]:
            operations.attach(
                study.id, AttachRequest(policy=policy, values={"cost": cost(policy.model_dump())})
            )
        assert models._executor is not None
        models._executor.submit(lambda: None).result()  # the refits on 2-4 trials are done
        before = models.stats.run
        operations.attach(
            study.id,
            AttachRequest(policy=policies[4], values={"cost": cost(policies[4].model_dump())}),
        )
        wait_until(lambda: models.stats.run == before + 1)  # the background fit on 5 is held
        results: dict[str, object] = {}
        asker = threading.Thread(
            target=lambda: results.update(ask=operations.ask(study.id, 1, "w"))
        )
        asker.start()
        wait_until(lambda: models.stats.joined == 1)
        reader = threading.Thread(
            target=lambda: results.update(summary=operations.model_summary(study.id))
        )
        reader.start()
        wait_until(lambda: models.stats.joined == 2)
        fits.gate.set()
        asker.join()
        reader.join()
        assert fits.held_calls == 1 and models.stats.run == before + 1
        ask = results["ask"]
        assert isinstance(ask, AskResult) and ask.created and ask.source == "gp"
        summary = results["summary"]
        assert isinstance(summary, ModelSummary) and summary.n_observations == 5
        entry = models.entry(operations.get_study(study.id))
        assert entry.model is not None and entry.model.fitted and entry.model.n_observations == 5
    finally:
        fits.gate.set()
        operations.close()
        operations.storage.close()


def test_request_fingerprints_ignore_spelling_but_not_content() -> None:
    plain = TellRequest.model_validate_json('{"trial_id": "t", "values": {"cost": 1.0}}')
    respelled = TellRequest.model_validate_json(
        '{"values": {"cost": 1}, "status": "completed", "trial_id": "t"}'
    )
    other = TellRequest(trial_id="t", values={"cost": 1.5})

    assert request_fingerprint("tell", plain) == request_fingerprint("tell", respelled)
    assert request_fingerprint("tell", plain) != request_fingerprint("tell", other)
    assert request_fingerprint("tell", plain) != request_fingerprint("attach", plain)


def test_a_keyed_attach_replayed_by_operations_attaches_once(tmp_path: Path) -> None:
    operations = make_operations(tmp_path)
    try:
        study = operations.create_study(SPEC)
        space = operations.models.entry(operations.get_study(study.id)).space
        (policy,) = space.to_policies(space.sample(1, seed=3))
        request = AttachRequest(policy=policy, values={"cost": 1.0})

        first = operations.attach(study.id, request, idempotency_key="key")
        again = operations.attach(study.id, request, idempotency_key="key")

        assert (first.replayed, again.replayed) == (False, True)
        assert first.trial == again.trial
        assert [t.id for t in operations.trials(study.id)] == [first.trial.id]
    finally:
        operations.close()
        operations.storage.close()


def test_the_gp_cache_is_bounded_and_evicted_studies_still_ask(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'bounded.db'}"
    storage = SQLStorage(url)
    storage.upgrade_schema()
    settings = Settings(
        database_url=url, gp_fit_mode="thread", log_level="warning", gp_cache_size=3
    )
    operations = StudyOperations(storage, settings, acquisition=FAST, background_fits=False)
    try:
        studies = []
        for index in range(7):
            study = operations.create_study(SPEC.model_copy(update={"seed": index}))
            space = operations.models.entry(study).space
            for policy in space.to_policies(space.sample(5, seed=index)):
                operations.attach(
                    study.id,
                    AttachRequest(policy=policy, values={"cost": cost(policy.model_dump())}),
                )
            result = operations.ask(study.id, 1, "w")
            assert result.source == "gp"
            studies.append(study)
            assert operations.cached_studies == min(index + 1, 3)
        assert not operations._ask_queues  # no ask runs: no queue is kept
        # The first study's GP was evicted: its next ask refits from the database and works.
        (pending,) = operations.ask(studies[0].id, 1, "w").trials
        operations.tell(studies[0].id, TellRequest(trial_id=pending.id, values={"cost": 0.5}))
        again = operations.ask(studies[0].id, 1, "w2")
        assert again.created and again.source == "gp"
        assert operations.cached_studies == 3
    finally:
        operations.close()
        operations.storage.close()


AUTO_SPEC = StudyCreate.model_validate(
    {
        "name": "auto",
        "space": {
            "n_components": 3,
            "n_dims": 2,
            "mean_bounds": [[[t, t], [-1.0, 1.0]] for t in (0.0, 0.5, 1.0)],
            "std_bounds": [[0.2, 0.2], [0.05, 0.3]],
            "gmr": {"inputs": [0], "grid": {"low": 0.0, "high": 1.0, "n": 11}},
        },
        "objective": {"metric": "cost"},
        "kernel": "auto",
        "n_initial": 3,
        "seed": None,  # a seeded study's fits start from its last ask's model, not the newest
    }
)


# Ten GP fits: two comparisons of the four candidates (n = 12, 15) and two refits of the
# kernel in use: about 80 s of CPU (each fit screens 33 starts, runs L-BFGS-B from 1-2),
# which on 2 cores shared with other work once took 583 s, near the 600 s default timeout.
@pytest.mark.timeout(1800)
def test_a_kernel_comparison_that_finishes_late_still_sets_the_kernel(tmp_path: Path) -> None:
    """With fast rollouts, a background comparison of kernels finishes after newer data
    arrived; the model built on the newer data must still use its choice."""
    url = f"sqlite:///{tmp_path / 'ops.db'}"
    storage = SQLStorage(url)
    storage.upgrade_schema()
    settings = Settings(database_url=url, gp_fit_mode="thread", log_level="warning")
    operations = StudyOperations(storage, settings, acquisition=FAST, background_fits=False)
    try:
        study = operations.create_study(AUTO_SPEC)
        cache = operations.models.entry(operations.get_study(study.id))
        policies = cache.space.to_policies(cache.space.sample(17, seed=3))

        def attach(count: int) -> None:
            for _ in range(count):
                policy = policies.pop()
                operations.attach(
                    study.id,
                    AttachRequest(policy=policy, values={"cost": cost(policy.model_dump())}),
                )

        def data_and_key() -> tuple:
            snapshot = operations.storage.snapshot(study.id)
            data = operations.models.study_data(snapshot, cache)
            key = data_key(snapshot.trials, "cost")
            return snapshot.study, data, key

        attach(12)
        operations.model_summary(study.id)  # the first comparison, at 12 observations
        assert cache.model is not None and cache.model.selection is not None
        assert cache.model.selection.chosen_at == 12
        attach(3)
        late = data_and_key()  # 15 observations: a comparison is due (ceil(12 * 1.2))
        attach(1)
        record, data, key = data_and_key()
        # An ask's quick refit, n = 16.
        operations.models.fit(record, data, key, cache, compare=False)
        assert cache.model.n_observations == 16 and cache.model.selection.chosen_at == 12
        late_record, late_data, late_key = late
        # The comparison finishes late.
        operations.models.fit(late_record, late_data, late_key, cache, compare=True)
        assert cache.model.n_observations == 16  # the newer model keeps its slot ...
        attach(1)
        operations.model_summary(study.id)  # the model on 17 observations
        assert cache.model.n_observations == 17
        assert cache.model.selection is not None
        assert cache.model.selection.chosen_at == 15  # ... but the late choice is not lost
        assert {c.n_observations for c in cache.model.selection.candidates} >= {15}
    finally:
        operations.close()


def test_a_gp_cache_size_of_zero_keeps_no_gp_between_requests(tmp_path: Path) -> None:
    """``gp_cache_size = 0`` means none: each ask fits (warm-started from the database) and
    nothing of the study stays in memory afterwards, not even the one GP."""
    operations = make_operations(tmp_path, gp_cache_size=0)
    try:
        study = operations.create_study(SPEC)
        space = operations.models.entry(study).space
        for policy in space.to_policies(space.sample(5, seed=0)):
            operations.attach(
                study.id, AttachRequest(policy=policy, values={"cost": cost(policy.model_dump())})
            )
        for worker in ("a", "b"):
            result = operations.ask(study.id, 1, worker)
            assert result.created and result.source == "gp"
            assert operations.cached_studies == 0 and not operations.models._entries
            (trial,) = result.trials
            operations.tell(
                study.id, TellRequest(trial_id=trial.id, values={"cost": cost(dict(trial.policy))})
            )
        # The fits' hyperparameters are in the database, so a restart or the next ask
        # warm-starts from them; the model is still readable.
        assert operations.get_study(study.id).model_state is not None
        assert operations.model_summary(study.id).n_observations == 7
        assert operations.cached_studies == 0
    finally:
        operations.close()
        operations.storage.close()


def test_the_study_cache_extends_its_kernel_terms_as_trials_are_appended(tmp_path: Path) -> None:
    """The Gram terms are the study cache's: each ask's model extends the last ones by the
    new trials (the same object while nothing changed), and they equal terms built afresh."""
    from gmmbo.service.bo.kernels.terms import PPKTerms, training_terms

    operations = make_operations(tmp_path, background_fits=False)
    try:
        study = operations.create_study(SPEC.model_copy(update={"kernel": "gmm-ard"}))
        space = operations.models.entry(study).space
        for policy in space.to_policies(space.sample(4, seed=1)):
            operations.attach(
                study.id, AttachRequest(policy=policy, values={"cost": cost(policy.model_dump())})
            )
        seen: list[PPKTerms] = []
        for _ in range(3):
            (trial,) = operations.ask(study.id, 1, "w").trials
            cache = operations.models.entry(operations.get_study(study.id))
            terms = cache.terms["gmm-ard"]
            assert isinstance(terms, PPKTerms)
            assert cache.model is not None and cache.model.terms is terms
            seen.append(terms)
            operations.tell(
                study.id, TellRequest(trial_id=trial.id, values={"cost": cost(dict(trial.policy))})
            )
        assert [t.n for t in seen] == [4, 5, 6]
        # Each was the previous one extended: the old pairs are the very same values.
        for old, new in itertools.pairwise(seen):
            pairs = old.gram.cross.aa.shape[0]
            assert torch.equal(new.gram.cross.aa[:pairs], old.gram.cross.aa)
        x = operations.models.study_data(operations.storage.snapshot(study.id), cache).completed_x
        fresh = training_terms(space, "gmm-ard", x[:6])
        assert isinstance(fresh, PPKTerms)
        assert torch.allclose(seen[-1].gram.cross.ab, fresh.gram.cross.ab, rtol=1e-10, atol=1e-10)
        assert torch.allclose(
            seen[-1].gram.self_a.log_const, fresh.gram.self_a.log_const, rtol=1e-10, atol=1e-10
        )
    finally:
        operations.close()
        operations.storage.close()


def test_a_read_of_another_metrics_model_leaves_the_asks_warm_start_alone(
    tmp_path: Path,
) -> None:
    """``GET /model?metric=g`` on data no ask has seen fits g's GP; a seeded study's next
    ask must still warm-start g's fit from the model its last ask used."""
    operations = make_operations(tmp_path, background_fits=False)
    constraint = {"metric": "g", "op": "<=", "bound": 0.5}
    spec = StudyCreate.model_validate({**SPEC.model_dump(), "constraints": [constraint]})
    try:
        study = operations.create_study(spec)

        def step() -> None:
            (trial,) = operations.ask(study.id, 1, "w").trials
            policy = dict(trial.policy)
            values = {"cost": cost(policy), "g": float(policy["means"][0][0])}
            operations.tell(study.id, TellRequest(trial_id=trial.id, values=values))

        for _ in range(4):  # the Sobol design, then a GP ask: it fits g's GP
            step()
        entry = operations.models.entry(operations.get_study(study.id))
        asked = dict(entry.outcome_models)
        assert set(asked) == {"g"}
        summary = operations.model_summary(study.id, metric="g")  # on 4 trials: no ask's
        assert summary.metric == "g" and summary.n_observations == 4
        assert entry.outcome_models == asked  # the ask's model is still the warm start
        (key, read_model) = entry.outcome_reads["g"]
        assert operations.model_summary(study.id, metric="g").n_observations == 4
        assert entry.outcome_reads["g"][1] is read_model  # the next read reuses it
        step()  # the ask on these 4 trials fits its own g, from the ask's last one
        assert entry.outcome_models["g"][0] == key
        assert entry.outcome_models["g"][1] is not read_model
    finally:
        operations.close()
        operations.storage.close()


def assert_two_identical_studies_asked_at_once_agree(
    tmp_path: Path, overrides: dict[str, object], n_trials: int
) -> None:
    """Two studies of ``SPEC | overrides`` (seeded), each asked and told ``n_trials`` times
    on its own thread while the other asks and both refit in the background: the trials
    are bitwise the same."""
    operations = make_operations(tmp_path)
    trials: dict[str, list[dict[str, object]]] = {}

    def run(name: str) -> None:
        spec = SPEC.model_dump() | {"name": name, "kernel": "euclidean"} | overrides
        study = operations.create_study(StudyCreate.model_validate(spec))
        policies = []
        for _ in range(n_trials):
            (trial,) = operations.ask(study.id, 1, "w").trials
            policy = dict(trial.policy)
            values = {"cost": cost(policy), "g": float(policy["means"][0][0])}
            operations.tell(study.id, TellRequest(trial_id=trial.id, values=values))
            policies.append(policy)
        trials[name] = policies

    try:
        threads = [threading.Thread(target=run, args=(name,)) for name in ("a", "b")]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        assert set(trials) == {"a", "b"}  # neither thread failed
        for number, (a, b) in enumerate(zip(trials["a"], trials["b"], strict=True)):
            assert a == b, f"trial {number} differs"
    finally:
        operations.close()
        operations.storage.close()


def test_two_identical_seeded_constrained_studies_asked_at_once_give_the_same_trials(
    tmp_path: Path,
) -> None:
    """A seeded study with an outcome constraint (3 trials of the Sobol design, then 5
    constrained LogEI asks). GPyTorch's settings (``fast_pred_var``,
    ``lazily_evaluate_kernels``, ...) are process-wide and every posterior call enters and
    leaves them, so a suggestion computed through GPyTorch's posterior changed in the last
    bits with what other threads did meanwhile (before the constrained LogEI read its
    moments off ``PreparedGP``: trial 4 differed by 1 ulp, trial 8 by O(1))."""
    constraints = [{"metric": "g", "op": "<=", "bound": 0.5}]
    assert_two_identical_studies_asked_at_once_agree(tmp_path, {"constraints": constraints}, 8)


def test_two_identical_seeded_two_objective_studies_asked_at_once_give_the_same_trials(
    tmp_path: Path,
) -> None:
    """As above, for a seeded study with two objectives (3 Sobol trials, then 3 qLogNEHVI
    asks): qLogNEHVI samples GPyTorch's posterior, whose code path reads the settings that
    the other thread's fits and asks enter and leave; before ``bo.thread_settings`` made
    them per thread, trial 3 (the first GP trial) differed in 3 of 3 runs."""
    objectives = [{"metric": "cost", "goal": "minimize"}, {"metric": "g", "goal": "maximize"}]
    overrides: dict[str, object] = {"objective": None, "objectives": objectives}
    assert_two_identical_studies_asked_at_once_agree(tmp_path, overrides, 6)


class HeldFits(GatedFits):
    """Every fit waits for ``gate``."""

    def fit(self, space: object, kernel: object, train_x: torch.Tensor, *a: object, **kw: object):  # type: ignore[no-untyped-def]
        self.held_calls += 1
        assert self.gate.wait(timeout=300), "the gate was never opened"
        return super().fit(space, kernel, train_x, *a, **kw)


def test_with_several_trials_pending_an_ask_carries_hyperparameters_half_the_data_behind(
    tmp_path: Path,
) -> None:
    """The last fit saw 10 of 14 observations and the refit is held. An ask with 2 trials
    pending (several workers) uses those hyperparameters on all 14 (``carried``, no wait);
    with 1 pending it waits for a fit, as a single worker's ask must (lag 4 > 10 % of 14)."""
    operations = make_operations(tmp_path, parallel_fit_lag=0.5)
    models = operations.models
    fits = HeldFits(held_n=0)
    try:
        study = operations.create_study(SPEC.model_copy(update={"seed": None}))
        space = models.entry(study).space
        policies = space.to_policies(space.sample(14, seed=3))
        for policy in policies[:10]:
            operations.attach(
                study.id, AttachRequest(policy=policy, values={"cost": cost(policy.model_dump())})
            )
        assert models._executor is not None
        models._executor.submit(lambda: None).result()  # the refits up to 10 are done
        entry = models.entry(operations.get_study(study.id))
        assert entry.fitted_n == 10
        models._fits = fits  # from here on no fit finishes until the gate opens
        for policy in policies[10:]:
            operations.attach(
                study.id, AttachRequest(policy=policy, values={"cost": cost(policy.model_dump())})
            )
        snapshot = operations.storage.snapshot(study.id)
        data = models.study_data(snapshot, entry)
        key = data_key(snapshot.trials, "cost")
        assert allowed_fit_lag(14, 2, 0.5) >= 4 > allowed_fit_lag(14, 1, 0.5)
        assert allowed_fit_lag(14, 2) < 4  # the default: off

        def ask_with(n_pending: int) -> tuple[threading.Thread, list]:
            pending = dataclasses.replace(data, pending_x=space.sample(n_pending, seed=9))
            got: list = []
            thread = threading.Thread(
                target=lambda: got.append(
                    models.for_ask(snapshot.study, pending, key, entry, exact=False)
                )
            )
            thread.start()
            return thread, got

        several, got_several = ask_with(2)
        several.join(timeout=120)
        assert not several.is_alive()
        (asked,) = got_several
        assert asked.way == "carried" and asked.lag == 4
        assert asked.model.n_observations == 14 and not asked.model.fitted
        entry.model_key = None  # forget the carried model: the next ask decides again
        single, got_single = ask_with(1)
        wait_until(lambda: fits.held_calls >= 2)  # the held refit, and this ask's own fit
        assert single.is_alive() and not got_single  # it waits for a fit
        fits.gate.set()
        single.join(timeout=300)
        (asked,) = got_single
        assert asked.way in ("fitted", "awaited") and asked.model.fitted
        assert asked.model.n_observations == 14
    finally:
        fits.gate.set()
        operations.close()
        operations.storage.close()


def test_preparations_back_off_after_stocks_that_served_no_ask(tmp_path: Path) -> None:
    """After m stocks in a row that served nothing, the next 2**m - 1 preparations after
    ordinary asks are skipped (m at most 3); a stock that serves an ask resets it."""
    operations = make_operations(tmp_path)
    try:

        def miss() -> None:
            stale = PreparedStock(version=1, known=frozenset(), pending=frozenset(), items=[])
            operations._prepared["s"] = stale
            operations._missed("s", stale)
            assert "s" not in operations._prepared

        def due(times: int) -> list[bool]:
            return [operations._preparation_due("s") for _ in range(times)]

        assert due(2) == [True, True]
        expected_skips = [1, 3, 7, 7]
        for skips in expected_skips:
            miss()
            assert due(skips + 1) == [False] * skips + [True]
        operations._prepare_misses.pop("s")  # what serving an ask from a stock does
        miss()
        assert due(2) == [False, True]
    finally:
        operations.close()
        operations.storage.close()
