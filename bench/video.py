"""`bench eval --video DIR`: the first few evaluation episodes of an exported policy, rendered
offscreen with MuJoCo (`MUJOCO_GL=osmesa` unless set; EGL works where a GPU driver is present) and
written as MP4 (H.264 through imageio-ffmpeg's bundled ffmpeg), one frame per executed action chunk
(the policy's decision points). Written under <results>/videos/, `bench report` links them."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from bench.errors import UserError
from bench.names import safe_name

CAMERAS = ("frontview", "agentview", "track")  # preferred camera names, else camera 0 / free camera
SIZE = (240, 320)  # height, width


def select_gl() -> None:
    """Headless rendering: choose an offscreen GL backend before MuJoCo is first imported."""
    os.environ.setdefault("MUJOCO_GL", "osmesa")
    if os.environ["MUJOCO_GL"] in ("osmesa", "egl"):
        os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])


def mujoco_handles(env) -> tuple:
    """(MjModel, MjData) of one simulator: gymnasium MuJoCo and Meta-World envs, or robosuite's sim."""
    u = getattr(env, "unwrapped", env)
    if hasattr(u, "model") and hasattr(u, "data"):
        return u.model, u.data
    sim = getattr(getattr(env, "env", None), "sim", None)
    if sim is not None:
        return sim.model._model, sim.data._data
    raise UserError(f"cannot render {type(env).__name__}: no MuJoCo model and data found")


def camera(model, suite) -> tuple[int | str, bool]:
    """(camera, flip upside down): the suite's `video_camera` if it names one, else a preferred name."""
    import mujoco

    if suite.video_camera:
        return suite.video_camera
    names = {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)}
    return next((c for c in CAMERAS if c in names), 0 if model.ncam else -1), False


FPS = 10


def write_mp4(frames: list[np.ndarray], path: Path, fps: float = FPS) -> None:
    import imageio.v2 as imageio

    with imageio.get_writer(path, fps=fps, codec="libx264", quality=8, macro_block_size=16) as w:
        for f in frames:
            w.append_data(f)


def count_frames(path: Path) -> int:
    import imageio.v2 as imageio

    with imageio.get_reader(path) as r:
        return sum(1 for _ in r)


def record(policy, suite, task: str, state_ids: np.ndarray, out_dir: Path, seed: int) -> list[tuple[Path, int]]:
    """One MP4 per state id: the episode the harness would evaluate from it (ending at the first
    success on success-scored suites) -> [(path, frames written)]."""
    import mujoco

    from bench.seeding import derive_seed
    from bench.suite import ObsHistory, wrap_env

    out_dir.mkdir(parents=True, exist_ok=True)
    env = wrap_env(suite.make_eval_env(task, 1, derive_seed(suite.name, task, "video-env")), policy.env_spec)
    base = env.env if isinstance(env, ObsHistory) else env
    if not hasattr(base, "envs"):
        raise UserError(f"suite {suite.name!r} does not expose its simulators; no video")
    model, data = mujoco_handles(base.envs[0])
    renderer = mujoco.Renderer(model, *SIZE)
    cam, flip = camera(model, suite)
    policy.seed(derive_seed(suite.name, task, seed, "video-noise"))
    end_on_success, act_steps = policy.env_spec.score == "success", policy.env_spec.act_steps
    paths = []
    try:
        for k, sid in enumerate(state_ids):
            obs = env.reset(np.array([sid]))
            frames = []
            while True:
                renderer.update_scene(data, camera=cam)
                frame = renderer.render()
                frames.append((frame[::-1] if flip else frame).copy())
                norm = policy.normalizer.obs(torch.as_tensor(obs, dtype=torch.float32))
                chunk = policy.normalizer.unact(policy.act_chunk(norm)[:, :act_steps]).double().numpy()
                res = env.step_chunk(chunk)
                if res.terminated[0] or res.truncated[0] or (end_on_success and res.success[0]):
                    break
                obs = res.obs
            path = out_dir / f"{safe_name(f'{suite.name}_{task}_episode{k}')}.mp4"
            write_mp4(frames, path)
            paths.append((path, len(frames)))
    finally:
        renderer.close()
        env.close()
    return paths
