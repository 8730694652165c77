"""Offline tracking is deterministic: the same frames give the same points (no wall-clock logic)."""

from __future__ import annotations

from server.sources.synthetic import SyntheticActor
from server.tracking.pipeline import Tracker


def _run(n: int) -> list[tuple]:
    actor = SyntheticActor(320, 240, 30.0, seed=5)
    tracker = Tracker()
    out = []
    for i in range(n):
        img, _ = actor.render(i * 7)  # skip through the script: expressions, head motion, roll
        r = tracker.process(img, i / 30.0)
        out.append((r.face, tuple(sorted((k, p.x, p.y, p.valid) for k, p in r.points.items())),
                    tuple(sorted(r.channels.items()))))
    return out


def test_two_runs_give_identical_results() -> None:
    first, second = _run(40), _run(40)
    assert sum(f[0] is not None for f in first) >= 38
    assert first == second
