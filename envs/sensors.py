"""Simulated depth sensors returning :class:`jaxcloth.geometry.DepthFrame` batches.

* :class:`DepthSensor` with ``XtionConfig(noise=False)``: the ideal rendered depth (MuJoCo's
  off-screen renderer, ``MUJOCO_GL=egl`` on a CPU) of the Xtion-like camera straight above the
  table. Depth is along the optical axis, metres; pixels that see no geometry are invalid.
* the same with ``XtionConfig()`` (the default): an ASUS Xtion / Kinect-v1-like sensor. The
  parameters and their sources:

  - 640 × 480 px, 45° vertical field of view (Xtion Pro Live data sheet: 58° × 45°);
  - random depth noise ``σ(z) = sigma_1m · z²`` (quadratic growth: Khoshelham & Elberink 2012,
    "Accuracy and resolution of Kinect depth data"), with ``sigma_1m`` = 2.5 mm of which a part is
    spatially correlated over ``corr_px`` pixels (the sensor's block-matching window); with the
    quantisation this gives the "high-frequency noise usually more than 0.5 cm" the paper reports
    for its Xtion;
  - disparity quantisation: 1/8 px steps of a 580 px, 7.5 cm baseline structured-light pair give
    depth steps ``z² / (580 · 0.075) / 8`` (2.9 mm at 1 m; the CTU CloPeMa depth maps in
    ``shared/data/real`` show 3–4 mm steps at 1.1 m);
  - dropouts: pixels at depth discontinuities (a neighbour more than ``edge_jump`` away) are lost
    with probability ``edge_dropout``, others with ``random_dropout``.

  Every random draw comes from ``(seed, world, frame counter)``, so a run is reproducible.

Worlds are rendered one by one into a spare ``MjData`` (state copied from the batch,
kinematics and flex recomputed); the arms and gripper markers (geom group 3) are hidden.
"""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np

from envs.scene import Scene, xtion_intrinsics
from jaxcloth.geometry import DepthFrame

__all__ = [
    "XtionConfig",
    "IDEAL",
    "DepthSensor",
    "sensor_model",
    "OwnsRenderer",
    "camera_pose_cv",
    "pose_state",
]


@dataclasses.dataclass(frozen=True)
class XtionConfig:
    """Depth-sensor model (see the module docstring for the sources). Lengths in metres."""

    noise: bool = True
    sigma_1m: float = 0.0025
    correlated_fraction: float = 0.5
    corr_px: float = 3.0
    quant_focal_px: float = 580.0
    quant_baseline: float = 0.075
    quant_subpixel: float = 1.0 / 8.0
    edge_jump: float = 0.02
    edge_dropout: float = 0.6
    random_dropout: float = 0.002
    max_range: float = 3.5


#: no noise, no quantisation, no dropouts
IDEAL = XtionConfig(noise=False)


def camera_pose_cv(model: mujoco.MjModel, data: mujoco.MjData, camera: str) -> np.ndarray:
    """World pose ``(4, 4)`` of a camera in OpenCV axes (x right, y down, z forward)."""
    cid = model.camera(camera).id
    T = np.eye(4)
    T[:3, :3] = data.cam_xmat[cid].reshape(3, 3) @ np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = data.cam_xpos[cid]
    return T


def pinhole_intrinsics(size: tuple[int, int], fovy_deg: float) -> np.ndarray:
    """``(3, 3)`` K of a MuJoCo camera rendering ``size = (height, width)`` px at vertical field of
    view ``fovy_deg`` (square pixels, principal point at the image centre)."""
    h, w = size
    f = (h / 2) / math.tan(math.radians(fovy_deg) / 2)
    return np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])


def pose_state(model: mujoco.MjModel, data: mujoco.MjData, qpos: np.ndarray) -> None:
    """Put one world's ``qpos`` into ``data`` with what rendering needs (kinematics, cameras and
    lights, flex vertices)."""
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    mujoco.mj_camlight(model, data)
    mujoco.mj_flex(model, data)


def stack_frames(depths, valids, K: np.ndarray, T_world_cam: np.ndarray) -> DepthFrame:
    """A batched :class:`DepthFrame` of per-world depth and validity images of one camera."""
    n = len(depths)
    return DepthFrame(
        depth=np.stack(depths),
        valid=np.stack(valids),
        K=np.broadcast_to(K.astype(np.float32), (n, 3, 3)).copy(),
        T_world_cam=np.broadcast_to(T_world_cam.astype(np.float32), (n, 4, 4)).copy(),
    )


class OwnsRenderer:
    """Releases ``self._renderer`` on :meth:`close` and on garbage collection."""

    _renderer = None
    _seg = None

    def close(self):
        """Release the renderers (also done when the sensor is garbage collected)."""
        for name in ("_renderer", "_seg"):
            r = getattr(self, name, None)
            if r is not None:
                r.close()
                setattr(self, name, None)

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass


class DepthSensor(OwnsRenderer):
    """Renders depth frames of a batch's worlds from the scene's Xtion-like camera.

    Args:
      scene: the :class:`Scene`.
      config: :class:`XtionConfig` (``IDEAL`` for the ideal sensor).
      size: ``(height, width)`` pixels (default the scene's camera size).
      camera: the camera name.
      seed: seed of the noise.
    """

    def __init__(
        self, scene: Scene, config: XtionConfig = XtionConfig(), *, size=None, camera="xtion", seed=0
    ):
        self.scene = scene
        self.config = config
        self.camera = camera
        self.size = tuple(size or scene.config.camera_size)
        self.seed = seed
        m = scene.model
        self._data = mujoco.MjData(m)
        self._renderer = mujoco.Renderer(m, self.size[0], self.size[1])
        self._renderer.enable_depth_rendering()
        self._opt = mujoco.MjvOption()
        self._opt.geomgroup[3] = 0
        cfg = dataclasses.replace(scene.config, camera_size=self.size)
        self.K = xtion_intrinsics(cfg)
        if camera != "xtion":
            self.K = pinhole_intrinsics(self.size, m.cam_fovy[m.camera(camera).id])
        mujoco.mj_kinematics(m, self._data)
        mujoco.mj_camlight(m, self._data)
        self.T_world_cam = camera_pose_cv(m, self._data, camera)
        self._frames = 0

    def render_depth(self, qpos: np.ndarray) -> np.ndarray:
        """Ideal depth ``(H, W)`` (metres along the optical axis, inf where nothing) of one state."""
        m, d = self.scene.model, self._data
        pose_state(m, d, qpos)
        self._renderer.update_scene(d, camera=self.camera, scene_option=self._opt)
        depth = self._renderer.render().astype(np.float64)
        far = m.stat.extent * m.vis.map.zfar
        return np.where(depth < 0.99 * far, depth, np.inf)

    def render_silhouette(self, qpos: np.ndarray) -> np.ndarray:
        """``(H, W)`` bool: the pixels where the garment (the scene's flex) is the nearest surface
        in one state, from MuJoCo's segmentation render (ground truth for garment masks)."""
        m, d = self.scene.model, self._data
        if self._seg is None:
            self._seg = mujoco.Renderer(m, self.size[0], self.size[1])
            self._seg.enable_segmentation_rendering()
        pose_state(m, d, qpos)
        self._seg.update_scene(d, camera=self.camera, scene_option=self._opt)
        seg = self._seg.render()
        return seg[..., 1] == int(mujoco.mjtObj.mjOBJ_FLEX)

    def frames(self, sim, ids=None, *, keys=None, frame_index=None) -> DepthFrame:
        """A batched :class:`DepthFrame` (leading axis = worlds) of worlds ``ids``.

        The noise of each image is drawn from ``(seed, key, frame)``: ``keys`` (one per world,
        default the world index) and ``frame_index`` (an int, or one per world; default a call
        counter). Pass episode seeds and iteration numbers to make every image depend on its
        episode alone.
        """
        ids = np.arange(sim.nworld) if ids is None else np.asarray(ids, int)
        keys = ids if keys is None else np.asarray(keys, int)
        frame = self._frames if frame_index is None else frame_index
        frames = np.broadcast_to(np.asarray(frame, int), ids.shape)
        qpos = sim.qpos_rows(ids)
        depths, valids = [], []
        for key, q, f in zip(keys, qpos, frames):
            z = self.render_depth(q)
            z, ok = self._sensor_model(z, int(key), int(f))
            depths.append(np.where(ok, z, 0.0).astype(np.float32))
            valids.append(ok)
        self._frames += 1
        return stack_frames(depths, valids, self.K, self.T_world_cam)

    def _sensor_model(self, z: np.ndarray, key: int, frame: int):
        return sensor_model(z, self.config, np.random.default_rng([self.seed, key, frame]))


def sensor_model(
    z: np.ndarray, config: XtionConfig, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """The :class:`XtionConfig` model applied to an ideal depth image.

    Args:
      z: ``(H, W)`` ideal depth along the optical axis, metres (inf or NaN where nothing).
      config: the model (``IDEAL``: the depth unchanged, only the range limit).
      rng: the noise's generator.

    Returns:
      ``(depth, valid)``: ``(H, W)`` metres (0 where invalid) and bool.
    """
    cfg = config
    z = np.asarray(z, np.float64)
    ok = np.isfinite(z) & (z > 0) & (z < cfg.max_range)
    if not cfg.noise:
        return np.where(ok, z, 0.0), ok
    zc = np.where(ok, z, 0.0)
    sigma = cfg.sigma_1m * zc**2
    white = rng.normal(size=z.shape) * math.sqrt(1 - cfg.correlated_fraction)
    corr = rng.normal(size=z.shape)
    if cfg.corr_px > 0:
        import cv2

        k = int(2 * math.ceil(2 * cfg.corr_px) + 1)
        corr = cv2.GaussianBlur(corr, (k, k), cfg.corr_px)
        corr /= max(corr.std(), 1e-12)
    noisy = zc + sigma * (white + math.sqrt(cfg.correlated_fraction) * corr)
    step = zc**2 / (cfg.quant_focal_px * cfg.quant_baseline) * cfg.quant_subpixel
    step = np.where(step > 0, step, 1.0)
    noisy = np.round(noisy / step) * step
    # dropouts at depth discontinuities and at random
    pad = np.pad(np.where(ok, z, 1e6), 1, mode="edge")
    jump = np.zeros(z.shape, bool)
    for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        nb = pad[1 + dy : 1 + dy + z.shape[0], 1 + dx : 1 + dx + z.shape[1]]
        jump |= np.abs(nb - np.where(ok, z, 1e6)) > cfg.edge_jump
    drop = (jump & (rng.random(z.shape) < cfg.edge_dropout)) | (rng.random(z.shape) < cfg.random_dropout)
    ok = ok & ~drop
    return np.where(ok, noisy, 0.0), ok
