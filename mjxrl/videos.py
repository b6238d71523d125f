"""Videos during training (``train.video_interval``): one episode of the current deterministic policy
(seed index 0) every ``video_interval`` env steps, to ``RUN_DIR/videos/step_<N>.mp4`` (``.gif`` when
imageio-ffmpeg is missing).

Headless (EGL or OSMesa, as ``mjxrl render``). Where nothing can draw or write, the run goes on
without videos after one warning; a video that fails later is skipped with a warning too: videos never
stop a run. The episode's rollout is compiled once per run (``render.rollout_fn``) and uses its own
key (``train.seed`` + the env step), so recording never changes training.
"""

from __future__ import annotations

import os
import sys
from typing import Any

import numpy as np


class TrainingVideos:
    """Records the videos of one run; ``__call__(env_steps, state)`` is the host loop's ``on_state``."""

    def __init__(self, cfg: Any, out_dir: str, components: Any = None, log: Any = None):
        self.cfg, self.out_dir = cfg, out_dir
        self.every = int(cfg.train.video_interval)
        self.log = log or (lambda msg: print(f"mjxrl: warning: {msg}", file=sys.stderr))
        self.components = components
        self.enabled = self.every > 0 and self._check()
        self._run: Any = None
        self.written: list[str] = []

    def _check(self) -> bool:
        from . import render

        self.ext = os.path.splitext(render.default_out())[1]
        try:
            render.check_out(f"video{self.ext}", 320, 240)
            render.ensure_gl()
        except render.RenderError as e:
            self.log(f"train.video_interval={self.every:,}: no videos for this run ({e})")
            return False
        return True

    def due(self, env_steps: int) -> bool:
        """Whether the chunk that ended at ``env_steps`` crossed a multiple of ``video_interval``."""
        chunk = self.cfg.train.log_interval
        return self.enabled and env_steps // self.every > (env_steps - chunk) // self.every

    def __call__(self, env_steps: int, state: Any) -> None:
        if not self.due(env_steps):
            return
        import jax

        from . import render

        try:
            if self._run is None:
                self._run = render.rollout_fn(self.cfg, "trained", 1, components=self.components)
            learner = jax.tree.map(lambda x: np.asarray(x[0]), state.learner)  # seed index 0
            key = jax.random.PRNGKey(int(self.cfg.train.seed) + env_steps)
            frames, fps = render.render_frames(self._run(learner, key))
            path = os.path.join(self.out_dir, "videos", f"step_{env_steps:012d}{self.ext}")
            self.written.append(render.write_video(frames, path, fps))
        except render.RenderError as e:  # e.g. the disk filled up: the run itself goes on
            self.log(f"the video at {env_steps:,} env steps was skipped ({e})")
