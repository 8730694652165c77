"""``track --take``: a video tracked offline becomes a take with the same frames as the jsonl."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import pytest

from server.__main__ import main
from server.sources.synthetic import SyntheticActor
from server.takes import open_take
from server.takes.convert import frame_to_track_dict


def test_track_take_matches_the_jsonl(tmp_path: Path) -> None:
    actor = SyntheticActor(320, 240, 25.0, seed=4)
    video = tmp_path / "perf.mp4"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 25.0, (320, 240))
    for i in range(10):
        writer.write(actor.render(i)[0])
    writer.release()
    out = tmp_path / "out"
    assert main(["track", str(video), "--out", str(out), "--quiet", "--take"]) == 0
    rows = [json.loads(line) for line in (out / "perf.jsonl").read_text().splitlines()]
    take = open_take(out / "perf.frtake")
    frames = list(take.frames())
    assert len(frames) == len(rows) == 10
    assert take.header.source.endswith("perf.mp4") and take.header.origin == "track"
    for i, (row, frame) in enumerate(zip(rows, frames)):
        d = frame_to_track_dict(i, frame)
        assert d["t"] == pytest.approx(row["t"], abs=1e-3)
        assert (d["face"] is None) == (row["face"] is None)
        for name, xy in row["points"].items():
            if xy is None:
                continue
            assert d["points"][name] == pytest.approx(xy, abs=0.05), name
