"""``mjxrl render``: roll a policy out on the device, draw the frames on the host, write MP4 or GIF.

1. ``load_source(path) -> (cfg, learner or None)``: the resolved config of a run directory
   (its ``config.json``) or of a config file (``.json`` as written by ``mjxrl train``, or a
   ``.toml`` of overrides), and the trained learner parameters of seed 0 from the run's newest
   checkpoint (``load_checkpoint``; None for a config file or a run without checkpoints, when
   ``--policy auto`` falls back to freshly initialised parameters).
2. ``rollout``: ``jit(vmap over episodes(scan over steps))`` of the raw task under the policy
   (trained, freshly initialised ``init`` parameters, or uniform ``random`` actions), keeping
   ``qpos``/``qvel`` of every step; an episode ends at termination, a non-finite state or the
   time limit. Reset keys follow ``trainer.make_evaluate``, so an ``init``/trained rollout has the
   returns that evaluation would report for the same key.
3. ``render_frames``: ``mujoco.Renderer`` on a headless OpenGL context: EGL first (GPU or Mesa),
   then OSMesa (CPU software rendering). ``MUJOCO_GL`` chooses one explicitly; with neither
   working, ``RenderError`` names the missing system library and the package that provides it.
4. ``write_video``: MP4 through imageio + imageio-ffmpeg, GIF through Pillow.
"""

from __future__ import annotations

import ctypes.util
import importlib
import json
import os
import subprocess
import sys
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np

POLICIES = ("auto", "trained", "init", "random")
VIDEO_FORMATS = (".mp4", ".gif")
HEADLESS_BACKENDS = ("egl", "osmesa")

#: System library and Debian/Ubuntu package of each headless backend.
_GL_LIBS = {
    "egl": ("EGL", "libegl1 libegl-mesa0 (or an NVIDIA driver, which ships its own libEGL)"),
    "osmesa": ("OSMesa", "libosmesa6"),
}

NO_CHECKPOINT_NOTE = (
    "no checkpoint of trained parameters in this source (see `mjxrl train`): rendering {what}"
)


class RenderError(ValueError):
    """Rendering cannot proceed; the message says what is missing and how to get it."""


# ------------------------------------------------------------------------------ config and policy


def load_checkpoint(run_dir: str, cfg: Any, seed_index: int = 0) -> Any | None:
    """Trained ``LearnerState`` of seed ``seed_index`` from the newest checkpoint of ``run_dir``, or None."""
    import jax

    from . import checkpoint
    from .trainer import compile_program, seed_keys

    path = checkpoint.latest(run_dir)
    if path is None:
        return None
    template = jax.eval_shape(compile_program(cfg).init, seed_keys(cfg))
    try:
        state = checkpoint.restore(path, template)
    except checkpoint.CheckpointError as e:
        raise RenderError(str(e)) from None
    if not 0 <= seed_index < cfg.train.num_seeds:
        raise RenderError(f"seed index {seed_index} outside the run's {cfg.train.num_seeds} seeds")
    return jax.tree.map(lambda x: x[seed_index], state.learner)


def load_source(path: str) -> tuple[Any, Any | None]:
    """``(cfg, learner or None)`` of a run directory or a config file (.json resolved, .toml overrides)."""
    from .config import ConfigError, resolve

    run_dir = None
    if os.path.isdir(path):
        run_dir = path
        file = os.path.join(path, "config.json")
        if not os.path.exists(file):
            raise RenderError(f"{path} has no config.json (not an `mjxrl train` run directory)")
    elif os.path.isfile(path):
        file = path
    else:
        raise RenderError(f"{path} does not exist (pass a run directory or a config .json/.toml)")
    ext = os.path.splitext(file)[1].lower()
    if ext == ".toml":
        cfg = resolve(files=[file])
    elif ext == ".json":
        try:
            with open(file) as f:
                raw = json.load(f)
        except (OSError, ValueError) as e:
            raise RenderError(f"{file} is not valid JSON ({e})") from None
        if not isinstance(raw, dict):
            raise RenderError(f"{file} is not an mjxrl config (expected a JSON object)")
        try:
            cfg = resolve(extra=raw)
        except ConfigError as e:
            raise RenderError(f"{file}: {e}") from None
    else:
        raise RenderError(f"{path}: expected a run directory, a config .json or a .toml file")
    learner = load_checkpoint(run_dir, cfg) if run_dir else None
    return cfg, learner


def choose_policy(policy: str, learner: Any | None) -> tuple[str, str | None]:
    """Resolve ``--policy`` against what the source provides: (policy, note for the user or None)."""
    if policy not in POLICIES:
        raise RenderError(f"--policy {policy!r}; valid: {', '.join(POLICIES)}")
    if policy == "trained" and learner is None:
        raise RenderError(NO_CHECKPOINT_NOTE.format(what="is impossible") + "; use --policy init or random")
    if policy == "auto":
        if learner is not None:
            return "trained", None
        return "init", NO_CHECKPOINT_NOTE.format(what="the untrained (freshly initialised) policy instead")
    return policy, None


# -------------------------------------------------------------------------------------- rollout


@dataclass
class Rollout:
    """Host arrays of ``episodes`` rollouts; step ``t`` of episode ``e`` is valid for ``t <= lengths[e]``."""

    qpos: np.ndarray  # [E, T+1, nq] (index 0: the reset state)
    qvel: np.ndarray  # [E, T+1, nv]
    act: np.ndarray | None  # [E, T+1, na] for models with actuator activations
    lengths: np.ndarray  # [E] env steps taken
    returns: np.ndarray  # [E]
    dt: float  # seconds of simulated time per env step
    model: Any  # the task's host mujoco.MjModel (for drawing)


def rollout(
    cfg: Any,
    policy: str = "init",
    learner: Any | None = None,
    episodes: int = 1,
    seed: int | None = None,
    max_steps: int | None = None,
) -> Rollout:
    """Roll ``episodes`` episodes of ``cfg``'s task out on the device with one ``jit(vmap(scan))``."""
    import jax

    if policy == "trained" and learner is None:
        raise RenderError("--policy trained needs trained parameters (a checkpoint)")
    run = rollout_fn(cfg, policy, episodes, max_steps)
    return run(learner, jax.random.PRNGKey(cfg.train.seed if seed is None else seed))


def rollout_fn(
    cfg: Any, policy: str = "trained", episodes: int = 1, max_steps: int | None = None, components: Any = None
) -> Any:
    """``run(learner, key) -> Rollout`` of ``rollout``, compiled once for every call (training videos
    call it every ``train.video_interval`` env steps with the current learner)."""
    import jax
    import jax.numpy as jnp

    from .trainer import build

    if episodes < 1:
        raise RenderError(f"--episodes {episodes} must be >= 1")
    c = components or build(cfg)
    env = c.env
    horizon = max_steps or cfg.env.episode_length or env.episode_length
    if horizon < 1:
        raise RenderError(f"--max-steps {max_steps} must be >= 1")
    if policy not in ("trained", "init", "random"):
        raise RenderError(f"--policy {policy!r}; valid: {', '.join(POLICIES)}")
    has_act = env.mj_model.na > 0

    def run(learner, key_reset, key_init, key_act):
        state = jax.vmap(env.reset)(jax.random.split(key_reset, episodes))
        if policy == "init":  # fresh parameters, as init_state draws them (inside the jit: fast)
            learner = c.algo.init(key_init, state.obs[0], jnp.zeros(c.space.low.shape))

        def act(obs, k):
            if policy == "random":
                return c.space.uniform(k, (obs.shape[0],))
            return c.algo.act(learner, obs)

        def body(carry, k):
            state, alive, ret, length = carry
            nxt = jax.vmap(env.step)(state, act(state.obs, k))
            finite = jnp.isfinite(nxt.reward) & jnp.all(jnp.isfinite(nxt.obs), axis=-1)
            ret = ret + jnp.where(alive & finite, nxt.reward, 0.0)
            length = length + alive.astype(jnp.int32)
            alive = alive & finite & (nxt.done == 0)
            d = nxt.pipeline_state
            return (nxt, alive, ret, length), (d.qpos, d.qvel, d.act if has_act else None)

        init = (state, jnp.ones(episodes, bool), jnp.zeros(episodes), jnp.zeros(episodes, jnp.int32))
        (_, _, ret, length), traj = jax.lax.scan(body, init, jax.random.split(key_act, horizon))
        d0 = state.pipeline_state
        first = (d0.qpos, d0.qvel, d0.act if has_act else None)
        # [T+1, E, ...] -> [E, T+1, ...]
        traj = jax.tree.map(lambda a, b: jnp.swapaxes(jnp.concatenate([a[None], b]), 0, 1), first, traj)
        return traj, ret, length

    compiled = jax.jit(run)

    def call(learner: Any, key: jax.Array) -> Rollout:
        key_reset, key_init, key_act = jax.random.split(key, 3)
        learner = learner if policy == "trained" else None
        (qpos, qvel, act_), ret, length = jax.device_get(compiled(learner, key_reset, key_init, key_act))
        return Rollout(
            np.asarray(qpos),
            np.asarray(qvel),
            None if act_ is None else np.asarray(act_),
            np.asarray(length),
            np.asarray(ret),
            float(env.dt),
            env.mj_model,
        )

    return call


# ------------------------------------------------------------------------------------ GL backend

_PROBE = """
import mujoco
m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom type="sphere" size="0.1"/></worldbody></mujoco>')
d = mujoco.MjData(m)
r = mujoco.Renderer(m, 16, 16)
mujoco.mj_forward(m, d)
r.update_scene(d)
assert r.render().shape == (16, 16, 3)
"""

_backend: str | None = None


def probe_backend(backend: str, timeout: float = 120.0) -> str | None:
    """Try ``MUJOCO_GL=backend`` in a fresh interpreter: None when it renders, else why not."""
    env = {**os.environ, "MUJOCO_GL": backend}
    if backend in HEADLESS_BACKENDS:
        env["PYOPENGL_PLATFORM"] = backend
    try:
        proc = subprocess.run(
            [sys.executable, "-c", _PROBE],
            env=env,
            capture_output=True,
            text=True,
            timeout=timeout,
            close_fds=False,  # lets subprocess use posix_spawn: no fork of this (multithreaded JAX) process
        )
    except (OSError, subprocess.TimeoutExpired) as e:
        return f"probe failed: {e}"
    if proc.returncode == 0:
        return None
    lines = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()]
    return lines[-1].strip() if lines else f"exit code {proc.returncode}"


def _missing_lib_hint(backend: str) -> str | None:
    lib, package = _GL_LIBS[backend]
    if ctypes.util.find_library(lib) is None:
        return f"lib{lib}.so not found: apt-get install {package}"
    return None


def gl_unavailable_message(errors: dict[str, str]) -> str:
    """The error text when no backend works: each backend's reason, the libraries to install."""
    lines = ["no headless OpenGL backend works for mujoco.Renderer:"]
    for backend, err in errors.items():
        hint = _missing_lib_hint(backend) if backend in _GL_LIBS else None
        lines.append(f"  MUJOCO_GL={backend}: {hint or err}")
    lines.append(
        "install one of: `apt-get install libegl1 libegl-mesa0` (EGL: GPU driver or Mesa) or "
        "`apt-get install libosmesa6` (OSMesa: CPU software rendering); PyOpenGL comes with mujoco. "
        "Or set MUJOCO_GL to a backend that works on this machine."
    )
    return "\n".join(lines)


def _activate(backend: str) -> None:
    """Make ``mujoco.Renderer`` use ``backend`` in this process (mujoco may already be imported)."""
    os.environ["MUJOCO_GL"] = backend
    if backend not in HEADLESS_BACKENDS:
        return
    platform = os.environ.get("PYOPENGL_PLATFORM")
    if "OpenGL.platform" in sys.modules and (platform or "").lower() != backend:
        raise RenderError(
            f"PyOpenGL is already initialised for platform {platform or '(default)'} in this process; "
            f"run the command in a fresh process with MUJOCO_GL={backend}"
        )
    os.environ["PYOPENGL_PLATFORM"] = backend
    try:
        from mujoco.rendering.classic import gl_context
    except ImportError:  # older layouts
        from mujoco import gl_context
    # mujoco picked its context class from MUJOCO_GL when first imported; point it at ours.
    gl_context.GLContext = importlib.import_module(f"mujoco.{backend}").GLContext


def ensure_gl() -> str:
    """Pick and activate a working GL backend (MUJOCO_GL if set, else EGL, then OSMesa)."""
    global _backend
    if _backend is not None:
        return _backend
    requested = os.environ.get("MUJOCO_GL", "").strip().lower()
    candidates = [requested] if requested else list(HEADLESS_BACKENDS)
    errors: dict[str, str] = {}
    for backend in candidates:
        err = probe_backend(backend)
        if err is None:
            _activate(backend)
            _backend = backend
            return backend
        errors[backend] = err
    raise RenderError(gl_unavailable_message(errors))


# -------------------------------------------------------------------------------------- frames


def _free_camera(model: Any, data: Any, rollout_: Rollout, mujoco: Any) -> Any:
    """A fixed free camera framing the world origin and every body position the rollout visits.

    Also scales the world axes (drawn at the origin) and brightens the headlight, since such
    models (the ``point`` task) have no floor or lights of their own.
    """
    points = [np.zeros((1, 3))]
    for e in range(rollout_.qpos.shape[0]):
        for t in range(int(rollout_.lengths[e]) + 1):
            data.qpos[:] = rollout_.qpos[e, t]
            mujoco.mj_kinematics(model, data)
            points.append(data.xpos[1:].copy())
    pts = np.concatenate(points)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    span = hi - lo
    size = max(float(np.max(span)), 2.0 * float(model.stat.extent), 0.5)
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = (lo + hi) / 2
    cam.distance = 1.7 * size
    planar = span[2] < 0.05 * max(float(np.max(span[:2])), 1e-9)
    cam.elevation = -90.0 if planar else -20.0
    cam.azimuth = 90.0
    mean = max(float(model.stat.meansize), 1e-6)
    model.vis.scale.framelength = 0.15 * size / mean
    model.vis.scale.framewidth = 0.01 * size / mean
    model.vis.headlight.ambient[:] = 0.5
    model.vis.headlight.diffuse[:] = 0.8
    return cam


def render_frames(
    rollout_: Rollout, width: int = 320, height: int = 240, fps: float = 30.0
) -> tuple[list[np.ndarray], float]:
    """RGB frames [H, W, 3] of every episode in turn, and the video's frame rate.

    Every ``k``-th env step is drawn, ``k = round(1 / (dt * fps))`` (at least 1), so the video
    plays in real time. The model's first camera (the gym tasks' tracking camera) is used; a
    model without cameras gets a fixed camera framing the whole rollout, plus the world axes.
    """
    backend = ensure_gl()
    import mujoco

    model = rollout_.model
    model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), width)
    model.vis.global_.offheight = max(int(model.vis.global_.offheight), height)
    stride = max(1, round(1.0 / (rollout_.dt * fps)))
    data = mujoco.MjData(model)
    option = mujoco.MjvOption()
    if model.ncam > 0:
        camera: Any = 0
    else:
        camera = _free_camera(model, data, rollout_, mujoco)
        option.frame = mujoco.mjtFrame.mjFRAME_WORLD
    try:
        renderer = mujoco.Renderer(model, height=height, width=width)
    except Exception as e:  # GL context creation failed although the probe succeeded
        raise RenderError(f"mujoco.Renderer failed on MUJOCO_GL={backend}: {e}") from None
    frames = []
    try:
        for e in range(rollout_.qpos.shape[0]):
            for t in range(0, int(rollout_.lengths[e]) + 1, stride):
                data.qpos[:] = rollout_.qpos[e, t]
                data.qvel[:] = rollout_.qvel[e, t]
                if rollout_.act is not None:
                    data.act[:] = rollout_.act[e, t]
                mujoco.mj_forward(model, data)
                renderer.update_scene(data, camera=camera, scene_option=option)
                frames.append(renderer.render().copy())
    finally:
        renderer.close()
    return frames, 1.0 / (rollout_.dt * stride)


# --------------------------------------------------------------------------------------- video


def default_out() -> str:
    """``video.mp4`` when imageio-ffmpeg is installed, else ``video.gif``."""
    try:
        import imageio_ffmpeg  # noqa: F401

        return "video.mp4"
    except ImportError:
        return "video.gif"


def check_out(path: str, width: int, height: int) -> None:
    """Refuse an unknown video format, a missing writer or an odd MP4 size before any work is done."""
    ext = os.path.splitext(path)[1].lower()
    if ext not in VIDEO_FORMATS:
        raise RenderError(f"--out {path}: unknown video format {ext or '(none)'!r}; use .mp4 or .gif")
    if width < 1 or height < 1:
        raise RenderError(f"--width/--height must be >= 1 (got {width}x{height})")
    if ext == ".mp4":
        try:
            import imageio  # noqa: F401
            import imageio_ffmpeg  # noqa: F401
        except ImportError:
            raise RenderError(
                "writing MP4 needs imageio and imageio-ffmpeg: pip install 'mjxrl[results]' "
                "(or write a GIF: --out video.gif)"
            ) from None
        if width % 2 or height % 2:
            raise RenderError(f"MP4 (H.264) needs an even width and height (got {width}x{height})")
    else:
        try:
            import PIL  # noqa: F401
        except ImportError:
            raise RenderError("writing GIF needs Pillow: pip install 'mjxrl[results]'") from None


def write_video(frames: list[np.ndarray], path: str, fps: float) -> str:
    """MP4 (imageio-ffmpeg, H.264) or GIF (Pillow, looping) by the extension of ``path``."""
    if not frames:
        raise RenderError("no frames to write")
    check_out(path, frames[0].shape[1], frames[0].shape[0])
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    try:
        if path.lower().endswith(".mp4"):
            import imageio.v2 as imageio

            with warnings.catch_warnings():
                # imageio starts ffmpeg with fork+exec; JAX warns about any fork of its process.
                warnings.filterwarnings("ignore", message="os.fork", category=RuntimeWarning)
                with imageio.get_writer(
                    path, fps=fps, codec="libx264", pixelformat="yuv420p", macro_block_size=2
                ) as w:
                    for f in frames:
                        w.append_data(f)
        else:
            from PIL import Image

            images = [Image.fromarray(f) for f in frames]
            images[0].save(path, save_all=True, append_images=images[1:], duration=round(1000 / fps), loop=0)
    except OSError as e:
        raise RenderError(f"--out {path}: cannot write ({e})") from None
    return path


def render(
    source: str,
    out: str | None = None,
    episodes: int = 1,
    policy: str = "auto",
    seed: int | None = None,
    max_steps: int | None = None,
    width: int = 320,
    height: int = 240,
    fps: float = 30.0,
    log: Any = None,
) -> dict[str, Any]:
    """``mjxrl render``: load, roll out, draw, write. Returns a summary (path, frames, returns, ...)."""
    out = out or default_out()
    check_out(out, width, height)
    if not fps > 0:  # also catches nan
        raise RenderError(f"--fps {fps}: must be > 0 (the target frame rate, e.g. 30)")
    cfg, learner = load_source(source)
    policy, note = choose_policy(policy, learner)
    if note and log:
        log(f"note: {note}")
    ensure_gl()  # fail before compiling the rollout if nothing can draw
    ro = rollout(cfg, policy, learner, episodes, seed, max_steps)
    frames, video_fps = render_frames(ro, width, height, fps)
    write_video(frames, out, video_fps)
    return {
        "out": out,
        "env": cfg.env.name,
        "algo": cfg.algo.name,
        "policy": policy,
        "episodes": episodes,
        "frames": len(frames),
        "fps": round(video_fps, 3),
        "returns": [round(float(r), 3) for r in ro.returns],
        "lengths": [int(n) for n in ro.lengths],
        "gl": _backend,
    }
