"""Rollouts per second of the default task on one CPU core.

    python -m benchmarks.rollout            # 400 random policies
    python -m benchmarks.rollout --quick    # 40, for the test suite
    python -m benchmarks.rollout --json     # print a JSON report (--out PATH writes it)

The process pins itself to one core where the OS allows it and measures process CPU time.
Besides the whole rollout it times its parts: policy validation (pydantic, from a JSON dict),
the reference (vectorised GMR and inverse kinematics) and the physics (the servo loop with
pymunk stepping).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import pymunk

from benchmarks.machine_info import cpu_model
from benchmarks.results import write_json
from gmmbo.simulator.arm import PlanarArm
from gmmbo.simulator.control import track
from gmmbo.simulator.kinematics import inverse_kinematics
from gmmbo.simulator.policy import policy_arrays
from gmmbo.simulator.rollout import reference_from_policy
from gmmbo.simulator.task import default_task


def _pin_to_one_core() -> str:
    if hasattr(os, "sched_setaffinity"):
        core = min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {core})
        return f"pinned to core {core}"
    return "not pinned (no sched_setaffinity)"


def _time(fn: Callable[[], object], repeats: int) -> list[float]:
    """Seconds of each of ``repeats`` calls (process CPU time, so other load matters less)."""
    out = []
    for _ in range(repeats):
        start = time.process_time()
        fn()
        out.append(time.process_time() - start)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.rollout", description=__doc__)
    parser.add_argument("--quick", action="store_true", help="40 rollouts instead of 400")
    parser.add_argument("--json", action="store_true", help="print a JSON report")
    parser.add_argument("--out", type=Path, help="also write the JSON report here")
    args = parser.parse_args(argv)
    n = 40 if args.quick else 400
    pinning = _pin_to_one_core()

    task = default_task()
    config = task.config.rollout
    rng = np.random.default_rng(0)
    policies = [task.sample_policy(rng) for _ in range(n)]
    for policy in policies[:5]:  # warm-up: imports, caches
        task.rollout(policy)

    it = iter(range(10**9))
    whole = _time(lambda: task.rollout(policies[next(it) % n]), n)
    stochastic = _time(lambda: task.rollout(policies[next(it) % n], seed=1, stochastic=True), n)

    # the parts, on the same policies
    mixtures = [policy_arrays(p) for p in policies]
    h = config.controller.physics_dt
    times = np.arange(config.n_steps * config.controller.substeps + 1, dtype=np.float64) * h
    arm_cfg = config.arm
    bodies = [p.model_dump() for p in policies]  # as the CLI and the client receive them
    validate = _time(lambda: policy_arrays(bodies[next(it) % n]), n)

    def reference(k: int) -> tuple[np.ndarray, np.ndarray]:
        out = reference_from_policy(mixtures[k], times)
        q, _ = inverse_kinematics(
            out,
            arm_cfg.lengths,
            elbow=arm_cfg.elbow,
            joint_limits=arm_cfg.joint_limits,
            base=arm_cfg.base,
            q1_near=config.start[0],
        )
        return q, np.gradient(q, h, axis=0)

    refs = [reference(k) for k in range(n)]
    gmr_ik = _time(lambda: reference(next(it) % n), n)

    def physics() -> None:
        q, qd = refs[next(it) % n]
        track(PlanarArm(arm_cfg, q0=config.start), q, qd, config.controller)

    servo = _time(physics, n)

    median = statistics.median(whole)
    report = {
        "rollouts_per_second": 1.0 / median,
        "ms_per_rollout_median": 1e3 * median,
        "ms_per_rollout_p90": 1e3 * float(np.percentile(whole, 90)),
        "ms_per_stochastic_rollout_median": 1e3 * statistics.median(stochastic),
        "ms_validation_median": 1e3 * statistics.median(validate),
        "ms_gmr_and_ik_median": 1e3 * statistics.median(gmr_ik),
        "ms_physics_median": 1e3 * statistics.median(servo),
        "simulated_seconds": config.horizon,
        "servo_steps": config.n_steps * config.controller.substeps,
        "rollouts_timed": n,
        "cpu": cpu_model(),
        "cores_visible": os.cpu_count(),
        "pinning": pinning,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "pymunk": pymunk.version,
    }
    if args.out:
        write_json(args.out, report)
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(
            f"default task, {config.horizon:g} s horizon, {report['servo_steps']} servo steps, "
            f"{n} random policies, {pinning}"
        )
        print(
            f"  rollout (deterministic): {report['ms_per_rollout_median']:.2f} ms median, "
            f"{report['ms_per_rollout_p90']:.2f} ms p90  ->  "
            f"{report['rollouts_per_second']:.0f} rollouts/s on one core"
        )
        print(f"  rollout (stochastic):    {report['ms_per_stochastic_rollout_median']:.2f} ms")
        print(
            f"  parts: validation {report['ms_validation_median']:.2f} ms, "
            f"GMR + IK {report['ms_gmr_and_ik_median']:.2f} ms, "
            f"physics {report['ms_physics_median']:.2f} ms"
        )
        print(
            f"  {report['cpu']}, {report['cores_visible']} cores, Python {report['python']}, "
            f"numpy {report['numpy']}, pymunk {report['pymunk']}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
