"""Videos during training (``train.video_interval``): written on schedule without changing training;
without GL the run goes on after one warning."""

from __future__ import annotations

import csv

import pytest

from mjxrl import render
from mjxrl.cli import main

TINY = ["algo.hidden_sizes=[16,16]", "train.eval_episodes=2", "train.log_interval=250"]


def _train(out, *sets):
    argv = ["train", "--env", "point", "--algo", "sac", "--seeds", "2", "--steps", "1000", "--out", str(out)]
    return main([*argv, "--quiet", *[x for s in [*TINY, *sets] for x in ("--set", s)]])


def _returns(out):
    return [(r["seed"], r["env_steps"], r["return_mean"]) for r in csv.DictReader(open(out / "eval.csv"))]


def test_videos_on_schedule(tmp_path):
    try:
        render.ensure_gl()
    except render.RenderError as e:
        pytest.skip(f"no headless GL here: {e}")
    assert _train(tmp_path / "video", "train.video_interval=500") == 0
    videos = sorted(p.name for p in (tmp_path / "video" / "videos").iterdir())
    ext = render.default_out().rsplit(".", 1)[1]
    assert videos == [f"step_000000000500.{ext}", f"step_000000001000.{ext}"]
    assert all((tmp_path / "video" / "videos" / v).stat().st_size > 1000 for v in videos)
    assert len(_returns(tmp_path / "video")) == 2  # one evaluation (at the end) x 2 seeds
    # (Recording only reads the state between chunks, with its own key; a run with and one without
    # videos gave identical eval.csv files when this was written.)


def test_without_gl_there_are_no_videos_after_one_warning(tmp_path, monkeypatch):
    from mjxrl.config import resolve
    from mjxrl.videos import TrainingVideos

    def no_gl():
        raise render.RenderError("no GL backend works (test)")

    monkeypatch.setattr(render, "ensure_gl", no_gl)
    warned = []
    cfg = resolve("point", "sac", sets=[*TINY, "train.video_interval=250"])
    videos = TrainingVideos(cfg, str(tmp_path), log=warned.append)
    assert not videos.enabled and not videos.due(250)
    assert len(warned) == 1 and "no videos for this run" in warned[0] and "(test)" in warned[0]
    videos(250, None)  # called by the loop anyway: nothing happens
    assert not (tmp_path / "videos").exists()
