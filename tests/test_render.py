"""render: config/checkpoint hook, the on-device rollout (no GL needed), the no-GL error, and frames.

Drawing needs a headless OpenGL backend (EGL or OSMesa); the tests that draw are skipped, with
the reason, on machines without one.
"""

import importlib.util
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjxrl import render
from mjxrl.cli import main
from mjxrl.config import resolve, to_json
from mjxrl.trainer import build, make_evaluate

SETS = ["algo.hidden_sizes=[16,16]", "train.eval_episodes=2"]


@pytest.fixture
def run_dir(tmp_path):
    path = tmp_path / "run"
    path.mkdir()
    (path / "config.json").write_text(to_json(resolve("point", "sac", sets=SETS)))
    return path


@pytest.fixture(scope="module")
def gl():
    try:
        return render.ensure_gl()
    except render.RenderError as e:
        reasons = "; ".join(line.strip() for line in str(e).splitlines()[1:-1])
        pytest.skip(f"no headless OpenGL backend on this machine ({reasons})")


def test_load_source_and_policy(run_dir, monkeypatch):
    cfg, learner = render.load_source(str(run_dir))
    assert (cfg.env.name, cfg.algo.name, cfg.algo.hidden_sizes) == ("point", "sac", (16, 16))
    assert learner is None  # this run directory has no checkpoint
    policy, note = render.choose_policy("auto", learner)
    assert policy == "init" and "checkpoint" in note
    with pytest.raises(render.RenderError, match="checkpoint"):
        render.choose_policy("trained", None)
    # the plug-in point of the checkpoint issue: load_checkpoint's result becomes the trained policy
    monkeypatch.setattr(render, "load_checkpoint", lambda d, c: "PARAMS")
    assert render.load_source(str(run_dir / "config.json"))[1] is None  # a bare config has no checkpoint
    assert render.load_source(str(run_dir))[1] == "PARAMS"
    assert render.choose_policy("auto", "PARAMS") == ("trained", None)


def test_rollout_matches_evaluation():
    """An ``init`` rollout has exactly the returns ``make_evaluate`` reports for the same params and key."""
    cfg = resolve("point", "sac", sets=SETS)
    ro = render.rollout(cfg, "init", episodes=2, seed=7)
    assert ro.qpos.shape == (2, 51, 2) and ro.qvel.shape == (2, 51, 2)
    assert list(ro.lengths) == [50, 50] and ro.dt == pytest.approx(0.04)
    assert np.all(np.abs(ro.qpos[:, 0]) <= 1.0)  # reset noise scale of the point task
    c = build(cfg)
    key_reset, key_init, _ = jax.random.split(jax.random.PRNGKey(7), 3)

    @jax.jit
    def evaluate(key_reset, key_init):
        obs = jax.vmap(c.env.reset)(jax.random.split(key_reset, 2)).obs[0]
        learner = c.algo.init(key_init, obs, jnp.zeros(c.space.low.shape))
        return make_evaluate(c)(learner, key_reset)

    expected = evaluate(key_reset, key_init)
    np.testing.assert_allclose(ro.returns, np.asarray(expected["returns"]), rtol=1e-5)
    # reward = -|qpos| - 0.1 |a|^2 <= -|qpos| at every step after the reset
    dist = np.linalg.norm(ro.qpos[:, 1:], axis=-1).sum(axis=1)
    assert np.all(ro.returns <= -dist + 1e-4)


def test_no_gl_backend_names_the_libraries(monkeypatch):
    monkeypatch.setattr(render, "_backend", None)
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.setattr(render, "probe_backend", lambda backend: f"{backend} context failed")
    monkeypatch.setattr(render.ctypes.util, "find_library", lambda name: None)
    with pytest.raises(render.RenderError) as e:
        render.ensure_gl()
    msg = str(e.value)
    assert "MUJOCO_GL=egl: libEGL.so not found: apt-get install libegl1" in msg
    assert "MUJOCO_GL=osmesa: libOSMesa.so not found: apt-get install libosmesa6" in msg


def test_cli_errors_exit_2(run_dir, tmp_path, capsys):
    cases = [
        (["render", str(run_dir), "--out", str(tmp_path / "v.avi")], "unknown video format '.avi'"),
        (["render", str(tmp_path)], "has no config.json"),
        (["render", str(tmp_path / "nope")], "does not exist"),
        (
            ["render", str(run_dir), "--policy", "trained", "--out", "x.gif"],
            "no checkpoint of trained parameters",
        ),
        (["render", str(run_dir), "--fps", "0", "--out", str(tmp_path / "v.gif")], "--fps 0.0: must be > 0"),
    ]
    # MP4 needs imageio-ffmpeg (the `results` extra, not the `test` one): either way a clear exit 2.
    mp4_ok = importlib.util.find_spec("imageio_ffmpeg") is not None
    mp4_message = "even width" if mp4_ok else "writing MP4 needs imageio and imageio-ffmpeg"
    cases.append((["render", str(run_dir), "--out", str(tmp_path / "v.mp4"), "--width", "33"], mp4_message))
    for argv, message in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert message in err, (argv, err)
    assert not (tmp_path / "v.avi").exists() and os.listdir(run_dir) == ["config.json"]


def test_render_gif_frames(gl, run_dir, tmp_path, capsys):
    from PIL import Image

    out = tmp_path / "v.gif"
    argv = ["render", str(run_dir), "--policy", "random", "--max-steps", "4", "--episodes", "2"]
    assert main([*argv, "--width", "64", "--height", "48", "--out", str(out)]) == 0
    assert "frames" in capsys.readouterr().out
    with Image.open(out) as im:
        assert im.format == "GIF" and im.size == (64, 48)
        assert im.n_frames == 2 * 5  # 2 episodes x (reset + 4 steps): dt 0.04 s at 30 fps -> every step
        frames = []
        for i in range(im.n_frames):
            im.seek(i)
            frames.append(np.asarray(im.convert("RGB"), np.float32))
    assert all(f.max() > 100 for f in frames)  # the lit sphere and the world axes are drawn
    assert np.abs(frames[4] - frames[0]).max() > 0  # the point mass moved


def test_render_mp4(gl, run_dir, tmp_path):
    pytest.importorskip("imageio_ffmpeg", reason="MP4 needs imageio-ffmpeg (pip install 'mjxrl[results]')")
    summary = render.render(str(run_dir), str(tmp_path / "v.mp4"), max_steps=6, width=64, height=48)
    assert summary["policy"] == "init" and summary["frames"] == 7 and summary["fps"] == pytest.approx(25.0)
    data = (tmp_path / "v.mp4").read_bytes()
    assert data[4:8] == b"ftyp" and len(data) > 500


def test_trained_policy_comes_from_the_runs_checkpoint(tmp_path):
    from mjxrl import checkpoint

    out = tmp_path / "trained"
    argv = ["train", "--env", "point", "--algo", "sac", "--steps", "1000", "--seeds", "2", "--quiet"]
    assert main([*argv, "--set", "algo.hidden_sizes=[16,16]", "--out", str(out)]) == 0
    cfg, learner = render.load_source(str(out))
    assert learner is not None
    assert render.choose_policy("auto", learner) == ("trained", None)
    # It is seed 0's learner of the saved state.
    import jax

    from mjxrl.trainer import compile_program, seed_keys

    state = checkpoint.restore(
        checkpoint.latest(str(out)), jax.eval_shape(compile_program(cfg).init, seed_keys(cfg))
    )
    saved = jax.tree.leaves(state.learner.actor)[0][0]
    np.testing.assert_array_equal(np.asarray(jax.tree.leaves(learner.actor)[0]), np.asarray(saved))
    roll = render.rollout(cfg, "trained", learner, episodes=1, max_steps=5)
    assert roll.lengths[0] == 5 and np.isfinite(roll.returns).all()
