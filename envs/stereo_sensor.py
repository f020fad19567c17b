"""The robot head's stereo sensor: a textured pair rendered from the cell's two verged cameras,
its exact calibration, and depth by the JAX matcher.

:class:`StereoPair` renders the left and right RGB images of a state (the garment carries a
procedural fabric texture, the table a wood grain) and gives the pair's calibration as a
:class:`~jaxcloth.stereo.StereoCalibration` built from the MuJoCo cameras (pinhole, no
distortion; ``X_right = R · X_left + T``). The real head's cameras are 16 MP DSLRs (4928 × 3264,
f = 7,300 px); the simulated ones render at ``SceneConfig.stereo_scale`` of that (by default 1/2:
2464 × 1632, f = 3,650 px, about 0.4 mm per pixel on the table).

:class:`StereoHeadSensor` rectifies the pair (OpenCV), matches it with
:func:`jaxcloth.stereo.match` over the disparity range of the working volume (the table top up
to 0.35 m above it), triangulates and returns a :class:`~jaxcloth.geometry.DepthFrame` of the
rectified left camera (its ``K`` and world pose), with ``valid`` from the matcher.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import math

import mujoco
import numpy as np

from envs.scene import Scene
from envs.sensors import OwnsRenderer, camera_pose_cv, pinhole_intrinsics, pose_state, stack_frames
from jaxcloth.geometry import DepthFrame

__all__ = ["StereoPair", "StereoHeadSensor"]


class StereoPair(OwnsRenderer):
    """Renders the head's left and right images of a state and knows their calibration."""

    def __init__(self, scene: Scene, *, scale: float | None = None):
        self.scene = scene
        m = scene.model
        cell = scene.config.cell
        scale = scene.config.stereo_scale if scale is None else scale
        self.size = (
            int(round(cell.stereo_resolution[1] * scale)),
            int(round(cell.stereo_resolution[0] * scale)),
        )
        if self.size[0] > m.vis.global_.offheight or self.size[1] > m.vis.global_.offwidth:
            raise ValueError(f"stereo size {self.size} exceeds the model's offscreen buffer")
        self._data = mujoco.MjData(m)
        self._renderer = mujoco.Renderer(m, self.size[0], self.size[1])
        self._opt = mujoco.MjvOption()
        self._opt.geomgroup[3] = 0
        mujoco.mj_kinematics(m, self._data)
        mujoco.mj_camlight(m, self._data)
        self.T_world_left = camera_pose_cv(m, self._data, "stereo_left")
        self.T_world_right = camera_pose_cv(m, self._data, "stereo_right")
        self.K = pinhole_intrinsics(self.size, m.cam_fovy[m.camera("stereo_left").id])

    def calibration(self):
        from jaxcloth.stereo import StereoCalibration

        Rl, tl = self.T_world_left[:3, :3], self.T_world_left[:3, 3]
        Rr, tr = self.T_world_right[:3, :3], self.T_world_right[:3, 3]
        R = Rr.T @ Rl
        T = Rr.T @ (tl - tr)
        z = np.zeros(5)
        return StereoCalibration(self.K, z, self.K.copy(), z.copy(), R, T, (self.size[1], self.size[0]), 0.0)

    def render(self, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(H, W, 3)`` uint8 RGB left and right images of one state."""
        m, d = self.scene.model, self._data
        pose_state(m, d, qpos)
        out = []
        for cam in ("stereo_left", "stereo_right"):
            self._renderer.update_scene(d, camera=cam, scene_option=self._opt)
            out.append(self._renderer.render().copy())
        return out[0], out[1]


class StereoHeadSensor:
    """Depth frames of a batch's worlds from the stereo head (module docstring).

    Args:
      scene: the :class:`Scene`.
      params: :class:`~jaxcloth.stereo.MatchParams` (the disparity range is set from the
        working volume; other fields as given; default ``levels=4, window=7, refine=1``).
      scale: render scale of the real head's resolution (default the scene's).
      fill_window, fill_fraction: pinhole filling (see ``_fill_holes``; 1: off).
    """

    def __init__(
        self,
        scene: Scene,
        params=None,
        *,
        scale: float | None = None,
        fill_window: int = 7,
        fill_fraction: float = 0.5,
    ):
        import cv2

        from jaxcloth.stereo import MatchParams, rectify

        self.pair = StereoPair(scene, scale=scale)
        self.calib = self.pair.calibration()
        self.rect = rectify(self.calib)
        P1 = self.rect["P1"]
        self.K = P1[:3, :3].copy()
        self.baseline = self.calib.baseline
        R1 = self.rect["R1"]
        T_left_rect = np.eye(4)
        T_left_rect[:3, :3] = R1.T  # X_rect = R1 · X_left
        self.T_world_cam = self.pair.T_world_left @ T_left_rect
        # disparity range of the working volume: the table top and 0.35 m above it
        cell = scene.config.cell
        cx, cy = cell.table_centre
        sx, sy = cell.table_size
        pts = np.array(
            [
                [cx + a * sx / 2, cy + b * sy / 2, cell.table_top + h]
                for a in (-1, 0, 1)
                for b in (-1, 0, 1)
                for h in (0.0, 0.35)
            ]
        )
        T_cam_world = np.linalg.inv(self.T_world_cam)
        z = (pts @ T_cam_world[:3, :3].T + T_cam_world[:3, 3])[:, 2]
        f = self.K[0, 0]
        dmin = int(math.floor(f * self.baseline / z.max())) - 4
        dmax = int(math.ceil(f * self.baseline / z.min())) + 4
        # one Gauss-Newton step on the images after the cost fit, which alone locks sub-pixel
        # disparities towards whole pixels (terraced depth; experiments/sensor_depth_quality.py)
        base = params or MatchParams(levels=4, window=7, refine=1)
        self.params = dataclasses.replace(base, min_disparity=dmin, max_disparity=dmax, max_vertical=0)
        self._cv2 = cv2
        self.fill_window = fill_window
        self.fill_fraction = fill_fraction
        # the matcher's searches run on this sensor's own two threads, for every frame
        self._pool = concurrent.futures.ThreadPoolExecutor(2, thread_name_prefix="stereo-head")

    def match_pair(self, left_rgb, right_rgb):
        """Rectify and match one rendered pair: ``(depth (H, W) m, valid (H, W))``."""
        from jaxcloth.stereo import depth_from_disparity, match, to_gray

        cv2 = self._cv2
        ml, mr = self.rect["maps_left"], self.rect["maps_right"]
        left = cv2.remap(to_gray(left_rgb), ml[0], ml[1], cv2.INTER_LINEAR)
        right = cv2.remap(to_gray(right_rgb), mr[0], mr[1], cv2.INTER_LINEAR)
        disp = match(left, right, self.params, executor=self._pool)
        d = np.asarray(disp.dx)
        depth = depth_from_disparity(d, self.K[0, 0], self.baseline)
        valid = np.asarray(disp.valid) & np.isfinite(depth)
        return self._fill_holes(depth, valid)

    def _fill_holes(self, depth, valid):
        """Fill pinholes: an invalid pixel with at least ``fill_fraction`` valid pixels in its
        ``fill_window`` square takes their mean depth (normalised box filter) and becomes valid;
        large holes (occlusions, the dark background) stay invalid."""
        cv2 = self._cv2
        if self.fill_window <= 1:
            return depth, valid
        w = (self.fill_window, self.fill_window)
        v = valid.astype(np.float32)
        num = cv2.boxFilter(np.where(valid, depth, 0.0).astype(np.float32), -1, w, normalize=False)
        den = cv2.boxFilter(v, -1, w, normalize=False)
        frac = den / float(w[0] * w[1])
        fill = ~valid & (frac >= self.fill_fraction)
        out = np.where(fill, num / np.maximum(den, 1.0), depth)
        return out.astype(np.float32), valid | fill

    def frames(self, sim, ids=None, *, keys=None, frame_index=None) -> DepthFrame:
        """A batched :class:`DepthFrame` of worlds ``ids`` (``keys``/``frame_index`` are accepted
        for the sensors' common interface; rendering and matching are deterministic)."""
        ids = np.arange(sim.nworld) if ids is None else np.asarray(ids, int)
        depths, valids = [], []
        for q in sim.qpos_rows(ids):
            depth, valid = self.match_pair(*self.pair.render(q))
            depths.append(np.where(valid, depth, 0.0).astype(np.float32))
            valids.append(valid)
        return stack_frames(depths, valids, self.K, self.T_world_cam)

    def close(self):
        self.pair.close()
        self._pool.shutdown(wait=True)
