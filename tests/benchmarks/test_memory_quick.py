"""``python -m benchmarks.memory --quick``: runs, writes its files, and the cache stays bounded."""

from __future__ import annotations

import json
from pathlib import Path

from benchmarks import memory


def test_quick_memory_benchmark_writes_results_and_the_cache_stays_bounded(
    tmp_path: Path,
) -> None:
    assert memory.main(["--quick", "--out", str(tmp_path), "--no-progress"]) == 0
    result = json.loads((tmp_path / "memory.json").read_text())
    assert (tmp_path / "memory.png").stat().st_size > 10_000
    plan = result["plan"]
    assert plan["studies"] == memory.QUICK.studies and plan["gp_cache_size"] == 3
    readings = result["readings"]
    assert [r["studies"] for r in readings][-1] == memory.QUICK.studies
    for reading in readings[1:]:
        # The server keeps the GPs of at most gp_cache_size studies, however many it served.
        assert reading["cached_studies"] == min(reading["studies"], plan["gp_cache_size"])
        assert reading["total_pss_mib"] > 0 and reading["server_rss_mib"] > 0
    assert set(result["summary"]) >= {"cache_full_total_mib", "growth_per_100_studies_mib"}
