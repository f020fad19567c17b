"""Simulated depth sensors returning :class:`jaxcloth.geometry.DepthFrame` batches.

* :class:`DepthSensor` with ``XtionConfig(noise=False)``: the ideal rendered depth (MuJoCo's
  off-screen renderer, ``MUJOCO_GL=egl`` on a CPU) of the top camera, straight above the
  table. Depth is along the optical axis, metres; pixels that see no geometry are invalid.
* the same with ``XtionConfig()`` (the default): an ASUS Xtion / Kinect-v1-like structured-light
  sensor, seen from where an arm holds it (:func:`envs.scene.xtion_camera_pose`: 1.10 m from
  the table centre, tilted 10° towards the robot, as the CloPeMa project's own depth maps see
  their table; the paper gives no pose). The parameters and their sources:

  - 640 × 480 px, 45° vertical field of view (Xtion Pro Live data sheet: 58° × 45°), so
    f = 580 px; range 0.8–3.5 m (data sheet);
  - **axial noise** (Nguyen, Izadi & Lovell 2012, "Modeling Kinect sensor noise for improved 3D
    reconstruction and tracking", eq. for σ_z, fitted for 10° < θ < 60°):
    ``σ_z(z, θ) = 0.0012 + 0.0019 (z − 0.4)² + 0.0001/√z · θ² / (π/2 − θ)²`` m, with ``θ`` the
    angle between the surface normal and the camera ray (from the ideal depth's normals,
    clipped at 80°). It grows with the square of the distance, as Khoshelham & Elberink 2012
    ("Accuracy and resolution of Kinect depth data") found (1.5 mm at 1 m rising to 4 cm at
    5 m). The measured spread includes the quantisation below, so the random part is drawn
    with ``√(σ_z² − step²/12)``; half of it is spatially correlated over ``corr_px`` pixels
    (the sensor correlates 9 × 9 windows of the speckle pattern; this split is our assumption,
    not a published figure);
  - **lateral noise** (Nguyen et al. 2012): ``σ_L(θ) = 0.8 + 0.035 θ / (π/2 − θ)`` px: each
    pixel reads the ideal depth at a position jittered by that much (it moves depth edges);
  - **disparity quantisation** (Khoshelham & Elberink 2012): the sensor measures the disparity
    ``f b / z`` of the 580 px, 7.5 cm baseline projector–camera pair in 1/8 px steps, so depth
    takes the levels ``f b / (k / 8)``, steps of about ``z² / (580 · 0.075) / 8`` (2.9 mm at 1 m,
    7 cm at 5 m as they report; the CTU CloPeMa depth maps in ``shared/data/real`` show 3–4 mm
    steps at 1.1 m);
  - **projector shadow**: the projector sits ``quant_baseline`` to the camera's +x (Kinect v1:
    the IR emitter beside the IR camera); a surface the projector cannot light, behind a nearer
    one, has no pattern and no depth (the band left of a raised edge in the image);
  - dropouts: pixels at depth discontinuities (a neighbour more than ``edge_jump`` away) are lost
    with probability ``edge_dropout``, others with ``random_dropout`` (our figures).

  :meth:`XtionConfig.axial_sigma` is the formula; ``tests/test_envs.py`` measures the model's
  noise on flat planes at 0.8, 1.0 and 1.5 m against it (within 10 %). At the arm's 1.10 m it
  gives about 2.1 mm of noise and 3.5 mm steps: less than the 0.5–1.0 cm the paper gives for
  its robot's Xtion (§II footnote; §VI-B: "usually more than 0.5 cm"), which this model reaches
  only at about 1.8–2.5 m. Every random draw comes from
  ``(seed, world, frame counter)``, so a run is reproducible.

Worlds are rendered one by one into a spare ``MjData`` (state copied from the batch,
kinematics and flex recomputed); the arms and gripper markers (geom group 3) are hidden.
"""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np

from envs.scene import Scene
from jaxcloth.geometry import DepthFrame

__all__ = [
    "XtionConfig",
    "IDEAL",
    "DepthSensor",
    "sensor_model",
    "incidence",
    "projector_shadow",
    "OwnsRenderer",
    "camera_pose_cv",
    "pose_state",
]


@dataclasses.dataclass(frozen=True)
class XtionConfig:
    """Depth-sensor model (see the module docstring for the sources). Lengths in metres, angles
    in radians.

    Attributes:
      noise: False: the ideal depth (only the range limit).
      axial_base, axial_quadratic, axial_offset, axial_angle: Nguyen et al.'s σ_z coefficients
        (0.0012 m, 0.0019 m⁻¹, 0.4 m, 0.0001 m^1.5).
      max_angle: θ is clipped here in σ_z and σ_L (the fit holds to about 60–70°).
      lateral_px, lateral_angle_px: Nguyen et al.'s σ_L = 0.8 + 0.035 θ / (π/2 − θ) px.
      correlated_fraction, corr_px: the variance share of the random part correlated over a
        Gaussian of ``corr_px`` pixels.
      quant_focal_px, quant_baseline, quant_subpixel: the disparity quantisation (f, b, 1/8 px).
      shadow: the projector's shadow on (the projector ``quant_baseline`` along camera +x).
      edge_jump, edge_dropout, random_dropout: dropouts.
      min_range, max_range: the data sheet's working range.
    """

    noise: bool = True
    axial_base: float = 0.0012
    axial_quadratic: float = 0.0019
    axial_offset: float = 0.4
    axial_angle: float = 0.0001
    max_angle: float = math.radians(80.0)
    lateral_px: float = 0.8
    lateral_angle_px: float = 0.035
    correlated_fraction: float = 0.5
    corr_px: float = 3.0
    quant_focal_px: float = 580.0
    quant_baseline: float = 0.075
    quant_subpixel: float = 1.0 / 8.0
    shadow: bool = True
    edge_jump: float = 0.02
    edge_dropout: float = 0.6
    random_dropout: float = 0.002
    min_range: float = 0.8
    max_range: float = 3.5

    def axial_sigma(self, z, theta=0.0):
        """Nguyen et al.'s axial noise σ_z (m) at depth ``z`` (m) and incidence ``theta`` (rad)."""
        z = np.asarray(z, np.float64)
        t = np.minimum(np.abs(np.asarray(theta, np.float64)), self.max_angle)
        angle = self.axial_angle / np.sqrt(np.maximum(z, 1e-6)) * t**2 / (np.pi / 2 - t) ** 2
        return self.axial_base + self.axial_quadratic * (z - self.axial_offset) ** 2 + angle

    def lateral_sigma_px(self, theta=0.0):
        """Nguyen et al.'s lateral noise σ_L (px) at incidence ``theta`` (rad)."""
        t = np.minimum(np.abs(np.asarray(theta, np.float64)), self.max_angle)
        return self.lateral_px + self.lateral_angle_px * t / (np.pi / 2 - t)

    def step(self, z):
        """The depth quantisation step (m) at depth ``z`` (m)."""
        z = np.asarray(z, np.float64)
        return z**2 / (self.quant_focal_px * self.quant_baseline) * self.quant_subpixel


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
      camera: the camera name. Default: ``"xtion"`` (the Xtion where an arm holds it,
        :func:`envs.scene.xtion_camera_pose`) for a noisy ``config``, ``"top"`` (straight down
        at the table centre) for the ideal one. Give ``camera="xtion"`` to render the ideal
        depth of the Xtion's own view.
      seed: seed of the noise.
    """

    def __init__(self, scene: Scene, config: XtionConfig = XtionConfig(), *, size=None, camera=None, seed=0):
        self.scene = scene
        self.config = config
        if camera is None:
            camera = "xtion" if config.noise else "top"
        self.camera = camera
        self.size = tuple(size or scene.config.camera_size)
        self.seed = seed
        m = scene.model
        self._data = mujoco.MjData(m)
        self._renderer = mujoco.Renderer(m, self.size[0], self.size[1])
        self._renderer.enable_depth_rendering()
        self._opt = mujoco.MjvOption()
        self._opt.geomgroup[3] = 0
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
            z, ok = self.measure(z, int(key), int(f))
            depths.append(np.where(ok, z, 0.0).astype(np.float32))
            valids.append(ok)
        self._frames += 1
        return stack_frames(depths, valids, self.K, self.T_world_cam)

    def measure(self, z: np.ndarray, key: int, frame: int):
        """This sensor's reading ``(depth, valid)`` of the ideal depth image ``z`` (m): the
        :func:`sensor_model`, its noise drawn from ``(seed, key, frame)`` as in :meth:`frames`."""
        return sensor_model(z, self.config, np.random.default_rng([self.seed, key, frame]), self.K)


def incidence(z: np.ndarray, K: np.ndarray) -> np.ndarray:
    """``(H, W)`` angle (rad) between each pixel's ray and the surface normal of the depth
    image ``z`` (m along the optical axis, non-finite where nothing) with intrinsics ``K``;
    0 where a neighbour is missing."""
    h, w = z.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    p = rays * np.where(np.isfinite(z), z, np.nan)[..., None]
    du = np.gradient(p, axis=1)
    dv = np.gradient(p, axis=0)
    n = np.cross(du, dv)
    cos = np.abs((n * rays).sum(-1)) / (np.linalg.norm(n, axis=-1) * np.linalg.norm(rays, axis=-1))
    return np.where(np.isfinite(cos), np.arccos(np.clip(cos, 0.0, 1.0)), 0.0)


def projector_shadow(z: np.ndarray, K: np.ndarray, baseline: float, tolerance_px: float = 0.25) -> np.ndarray:
    """``(H, W)`` bool: pixels of the depth image ``z`` (m) that a projector ``baseline`` m along
    the camera's +x (image rows are its epipolar lines) cannot light, because a nearer surface
    to their right in the image takes its ray. A pixel at column ``u`` with depth ``z`` lies on
    the projector's column ``u − f·b/z``; visible pixels keep that increasing along the row, so a
    pixel is in shadow where some pixel to its right has a projector column further left (by
    more than ``tolerance_px``)."""
    h, w = z.shape
    u = np.arange(w, dtype=np.float64)[None, :]
    col = np.where(np.isfinite(z) & (z > 0), u - K[0, 0] * baseline / np.where(z > 0, z, 1.0), np.inf)
    right = np.minimum.accumulate(col[:, ::-1], axis=1)[:, ::-1]  # min over columns >= u
    right = np.concatenate([right[:, 1:], np.full((h, 1), np.inf)], axis=1)  # > u
    return np.isfinite(col) & (col > right + tolerance_px)


def sensor_model(
    z: np.ndarray, config: XtionConfig, rng: np.random.Generator, K: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The :class:`XtionConfig` model applied to an ideal depth image.

    Args:
      z: ``(H, W)`` ideal depth along the optical axis, metres (inf or NaN where nothing).
      config: the model (``IDEAL``: the depth unchanged, only the range limit).
      rng: the noise's generator.
      K: ``(3, 3)`` intrinsics of ``z`` (pixels); default: the Xtion's (f = 580 px, principal
        point at the image centre).

    Returns:
      ``(depth, valid)``: ``(H, W)`` metres (0 where invalid) and bool.
    """
    cfg = config
    z = np.asarray(z, np.float64)
    h, w = z.shape
    if K is None:
        K = np.array(
            [[cfg.quant_focal_px, 0, (w - 1) / 2], [0, cfg.quant_focal_px, (h - 1) / 2], [0, 0, 1.0]]
        )
    if not cfg.noise:
        ok = np.isfinite(z) & (z > 0) & (z < cfg.max_range)
        return np.where(ok, z, 0.0), ok
    theta = incidence(z, K)
    # lateral noise: each pixel reads the ideal image at a jittered position (nearest pixel)
    sl = cfg.lateral_sigma_px(theta)
    v, u = np.mgrid[0:h, 0:w]
    uj = np.clip(np.rint(u + sl * rng.normal(size=z.shape)), 0, w - 1).astype(int)
    vj = np.clip(np.rint(v + sl * rng.normal(size=z.shape)), 0, h - 1).astype(int)
    shadow = projector_shadow(z, K, cfg.quant_baseline) if cfg.shadow else np.zeros(z.shape, bool)
    z, theta, shadow = z[vj, uj], theta[vj, uj], shadow[vj, uj]
    ok = np.isfinite(z) & (z >= cfg.min_range) & (z < cfg.max_range) & ~shadow
    zc = np.where(ok, z, 1.0)
    step = cfg.step(zc)
    sigma = np.sqrt(np.maximum(cfg.axial_sigma(zc, theta) ** 2 - step**2 / 12, 0.0))
    white = rng.normal(size=z.shape) * math.sqrt(1 - cfg.correlated_fraction)
    corr = rng.normal(size=z.shape)
    if cfg.corr_px > 0:
        import cv2

        k = int(2 * math.ceil(2 * cfg.corr_px) + 1)
        corr = cv2.GaussianBlur(corr, (k, k), cfg.corr_px)
        corr /= max(corr.std(), 1e-12)
    noisy = zc + sigma * (white + math.sqrt(cfg.correlated_fraction) * corr)
    # disparity quantisation: the sensor measures disparity d = f b / z in 1/8 px steps
    fb = cfg.quant_focal_px * cfg.quant_baseline
    levels = np.maximum(np.round(fb / np.maximum(noisy, 1e-6) / cfg.quant_subpixel), 1.0)
    noisy = fb / (levels * cfg.quant_subpixel)
    # dropouts at depth discontinuities and at random
    big = np.where(ok, z, 1e6)
    pad = np.pad(big, 1, mode="edge")
    jump = np.zeros(z.shape, bool)
    for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        nb = pad[1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w]
        jump |= np.abs(nb - big) > cfg.edge_jump
    drop = (jump & (rng.random(z.shape) < cfg.edge_dropout)) | (rng.random(z.shape) < cfg.random_dropout)
    ok = ok & ~drop
    return np.where(ok, noisy, 0.0), ok
