"""Demo takes from the synthetic actor's exact ground truth (no camera, no tracker needed).

Useful to rehearse a client against a known performance and as test data: every frame carries
the actor's true points and the channel values its script drew.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator
from typing import Any

from protocol.names import CHANNEL_BY_NAME, POINT_NAMES
from server.tracking.result import PointObs, TrackResult


def _clamp(name: str, v: float) -> float:
    spec = CHANNEL_BY_NAME[name]
    return min(spec.hi, max(spec.lo, v))


def result_from_truth(truth: Any, width: int, height: int, centre: tuple[float, float]) -> TrackResult:
    """A TrackResult holding a synthetic frame's truth (``ActorTruth``) as if tracked perfectly."""
    p = truth.params
    points = {n: PointObs(float(x), float(y), 1.0, True) for n, (x, y) in truth.points.items() if n in POINT_NAMES}
    ch: dict[str, float | None] = {}
    for name in ("mouth_open", "mouth_wide", "brow_l_raise", "brow_r_raise", "gaze_x_l", "gaze_x_r", "head_roll",
                 "head_scale"):
        if name in p and math.isfinite(p[name]):
            ch[name] = _clamp(name, float(p[name]))
    if "gaze_x_l" in ch and "gaze_x_r" in ch:
        ch["gaze_x"] = 0.5 * (ch["gaze_x_l"] + ch["gaze_x_r"])  # type: ignore[operator]
    for side in ("l", "r"):
        if f"blink_{side}" in p and math.isfinite(p[f"blink_{side}"]):
            ch[f"eye_blink_{side}"] = _clamp(f"eye_blink_{side}", float(p[f"blink_{side}"]))
    if "head_x" in p:
        ch["head_x"] = _clamp("head_x", (float(p["head_x"]) - centre[0]) / (width / 2.0))
    if "head_y" in p:
        ch["head_y"] = _clamp("head_y", (float(p["head_y"]) - centre[1]) / (height / 2.0))
    return TrackResult(t=float(truth.t), width=width, height=height, face=tuple(truth.face_box), points=points,
                       channels=ch, state="tracking")


def actor_results(n: int, *, width: int = 320, height: int = 240, fps: float = 30.0,
                  seed: int = 0) -> Iterator[TrackResult]:
    """``n`` perfectly tracked frames of the synthetic actor (renders each frame for its truth)."""
    from server.sources.synthetic import SyntheticActor

    actor = SyntheticActor(width, height, fps, seed)
    for i in range(n):
        _, truth = actor.render(i)
        yield result_from_truth(truth, width, height, actor.centre)


def write_demo_take(path: str | os.PathLike[str], n: int, *, width: int = 320, height: int = 240,
                    fps: float = 30.0, seed: int = 0, overwrite: bool = False) -> dict[str, Any]:
    """A take of ``n`` synthetic-actor frames at ``path``; returns the writer's summary."""
    from .writer import write_take_from_results

    return write_take_from_results(path, actor_results(n, width=width, height=height, fps=fps, seed=seed),
                                   fps=fps, source=f"synthetic:seed={seed}", width=width, height=height,
                                   overwrite=overwrite)
