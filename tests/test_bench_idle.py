"""bench/bench_idle.py runs end to end on the synthetic room (no ../shared needed) and reports the
idle gate's effect through what runs (searches a second), not through its timings."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_bench_idle_prints_gate_on_and_off_rows_and_the_entry_latency() -> None:
    out = subprocess.run([sys.executable, str(ROOT / "bench" / "bench_idle.py"), "--size", "320x240",
                          "--seconds", "2.5"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    rows = {(m[1], m[2]): float(m[3]) for m in
            re.finditer(r"^(still|flicker)\s+(on|off)\s+[\d.]+\s+([\d.]+)\s+\d+%$", out.stdout, re.M)}
    assert len(rows) == 4, out.stdout
    for scene in ("still", "flicker"):
        assert rows[(scene, "off")] == 30.0  # every faceless frame searched
        assert rows[(scene, "on")] <= 10.5   # idle_min_gap_s 0.1: at most 10 a second
    assert rows[("still", "on")] <= 3.0      # a still room: about every idle_interval_s
    lat = re.findall(r"gate (on|off): a face walking in is tracked (\d+) frame", out.stdout)
    assert {g for g, _ in lat} == {"on", "off"}, out.stdout
    assert all(int(n) <= 3 for _, n in lat)  # at most idle_min_gap_s (3 frames at 30 fps) late
