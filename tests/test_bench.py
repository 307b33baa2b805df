"""`ultraslow bench --quick` runs and prints every key of the performance issue (not that it is fast)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
KEYS = [
    "sim_rtf",
    "stack_lockstep_rtf_vbl",
    "stack_lockstep_rtf_nn",
    "tick_latency_us_p50",
    "tick_latency_us_p99",
    "nn_step_us",
    "vbl_qp_step_us",
    "nn_vs_qp_speedup",
    "vbl_qp_cached_step_us",
    "nn_vs_qp_cached_speedup",
    "realtime_deadline_miss_rate",
    "zenoh_rtt_us_p50",
    "zenoh_rtt_us_p99",
    "can_rtt_us_p50",
    "can_rtt_us_p99",
    "zenoh_loaded_rtt_us_p90",
    "zenoh_loaded_rtt_us_p90_io_normal",
    "zenoh_loaded_rtt_p90_ratio_io_fifo_over_normal",
    "phase2_macro_iter_s",
    "certify_s",
    "controller_rss_mb",
    "sim_rss_mb",
    "step_cpu_us_p50",
    "step_cpu_us_p99",
    "controller_cpu_us_per_tick",
    "sim_cpu_us_per_tick",
    "host_yardstick_s",
]


def test_quick_bench_prints_every_key() -> None:
    res = subprocess.run(
        [sys.executable, "-m", "tools.cli", "bench", "--quick", "--json"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    out = json.loads(res.stdout)
    missing = [k for k in KEYS if k not in out]
    assert not missing, missing
    for k in KEYS:
        assert isinstance(out[k], int | float) and math.isfinite(out[k]) and out[k] >= 0, (k, out[k])
    assert out["quick"] is True
    # Every figure says how it was measured.
    assert any(k.startswith("_") and "how" in v for k, v in out.items() if isinstance(v, dict))
    # The realtime figure comes with what the host gave its run (physics and controller time a tick).
    rt = out["_realtime_deadline_miss_rate"]
    assert 0 < rt["sim_physics_us_p50"] <= rt["sim_physics_us_p99"]
    assert 0 < rt["tick_cpu_us_p50"] <= rt["tick_cpu_us_p99"]


def test_full_bench_steps_run_on_a_collect_logs_recorded_inputs(tmp_path: Path) -> None:
    # The full bench's data path (CI's quick bench uses synthetic inputs instead).
    from test_pipeline import write_go2_log

    from tools.bench import SHIPPED_MODELS, BenchConfig, bench_steps, recorded_data, synthetic_data

    cfg = BenchConfig(quick=True)
    log = write_go2_log(tmp_path / "run.mcap", "rflh", n_segments=3, n_per_segment=200, box_fraction=0.002)
    data = recorded_data(cfg, log)
    assert data.pair == "rflh" and len(data.inputs) == cfg.step_n and data.start is None
    assert data.x.shape[1] == 12 and data.y.shape[1] == 6 and len(data.x) == len(data.y)
    out = bench_steps(cfg, data)
    assert out["nn_step_us"] > 0 and out["vbl_qp_step_us"] > 0 and "recorded" in out["_steps"]["how"]
    syn = synthetic_data(cfg, SHIPPED_MODELS / "rflh.npz")
    # Synthetic targets in network coordinates are of the recorded data's order (|y| ~ 1).
    assert 0.1 < float(np.median(np.abs(syn.y))) < 10.0 and syn.start is not None


def test_markdown_table_is_headed_by_command_commit_and_date() -> None:
    from tools.bench import to_markdown

    res = {
        "machine": {"cpu": "x", "cores": 2, "python": "3.11"},
        "quick": True,
        "step_cpu_us_p50": 250.0,
        "step_cpu_us_p99": 600.0,
        "host_yardstick_s": 0.05,
        "tick_latency_us_p50": 700.0,
        "_stack_lockstep_nn": {"how": "lockstep nn run"},
        "_step_cpu": {"how": "replay | in process", "target": "p50 <= 300, p99 <= 700",
                      "groups": {"vbl_four_leg": {"p50": 250.0, "p99": 600.0, "max": 900.0, "ticks": 10}}},
    }
    md = to_markdown(res, "ultraslow bench --markdown docs/performance.md")
    head = md.splitlines()[2]
    assert head.startswith("Command: `ultraslow bench --markdown docs/performance.md` · commit ")
    assert time.strftime("%Y-%m-%d", time.gmtime()) in head
    assert "| `step_cpu_us_p50` | 250 | p50 <= 300, p99 <= 700 | replay / in process |" in md
    assert "| vbl_four_leg | 10 | 250 | 600 | 900 |" in md
    assert "| `tick_latency_us_p50` | 700 |  | lockstep nn run |" in md  # the headline: the last policy's run
