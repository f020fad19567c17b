"""Pictures of episodes: a contact sheet and a video per episode, from the states the runner has.

:class:`EpisodeRenders` watches chosen episodes of a run (``run_episodes(render=N)``, ``jaxcloth
flatten --render N``) and writes, for each, to ``OUT/renders/<seed>/`` (``<seed>_<value>`` in a
sweep):

* ``sheet.png``, the contact sheet: **one row per perception** (every iteration of the loop
  perceives once, and the last perception is the one that halts or meets the cap, so an
  episode of ``k`` actions has ``k + 1`` rows; one that fails before its first perception has
  a single row of its start). Each row holds three panels of ``size`` pixels:

  1. the cell camera's view of the cloth as it was perceived (an oblique view of the table, the
     grippers and the garment);
  2. the perceived height map (0–4 cm, colour-mapped) with the chosen wrinkle's polynomial
     (red), the other wrinkles (white) and the grasp points of the planned action (orange rings);
  3. the planned pull on the perceived shape types: from each grasp point an arrow to where the
     gripper puts the cloth down, with the pull distance;

  and a label (iteration, wrinkles, maximum pull, the decision).
* ``episode.mp4``: the cell camera through the whole episode, one frame at the start, after
  every waypoint a gripper moves to and after every settle (a few frames per action), and one
  of the final state, at ``fps``;
* ``before_after.png``: the cell camera's first and last frames side by side; ``final.png`` the
  last alone, and ``final_vertices.npy`` the final cloth mesh's vertices ``(V, 3)`` m;
* ``render.json``: the rows, the frames and the seconds spent rendering the episode.

The renders read the simulator's state and change nothing in it, so the records are the same
with and without them (their time is kept out of ``wall_time_s``). Rendering uses MuJoCo's
off-screen renderer (``MUJOCO_GL=egl`` on a CPU). The files are written by the process that runs
the episode: with a Ray cluster, on that actor's node.
"""

from __future__ import annotations

import os
from pathlib import Path

import mujoco
import numpy as np

from envs.sensors import OwnsRenderer, pose_state
from jaxcloth.overlay import SHAPE_TYPE_COLOURS, wrinkle_curve

__all__ = [
    "CellCamera",
    "EpisodeRenders",
    "height_panel",
    "pull_panel",
    "contact_sheet",
    "write_video",
    "sensor_sheet",
    "video_frames",
]

# the overlay's shape-type colours (cup … cap, plane) in BGR for OpenCV
_TYPE_BGR = np.array(
    [[int(c[5:7], 16), int(c[3:5], 16), int(c[1:3], 16)] for c in SHAPE_TYPE_COLOURS], np.uint8
)


class CellCamera(OwnsRenderer):
    """An oblique free camera on the cell's table: RGB images of one world's state.

    Args:
      scene: the :class:`~envs.scene.Scene`.
      size: ``(height, width)`` pixels.
      distance, azimuth, elevation: the view (m, degrees), looking at the garment's rest place
        on the table.
    """

    def __init__(self, scene, size=(240, 320), *, distance=0.95, azimuth=90.0, elevation=-58.0):
        m = scene.model
        self.scene = scene
        self.size = tuple(int(s) for s in size)
        self._data = mujoco.MjData(m)
        self._renderer = mujoco.Renderer(m, self.size[0], self.size[1])
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        flat = scene.flat_positions
        self._cam.lookat[:] = [flat[:, 0].mean(), flat[:, 1].mean(), scene.table_z]
        self._cam.distance, self._cam.azimuth, self._cam.elevation = distance, azimuth, elevation
        self._opt = mujoco.MjvOption()
        self._opt.geomgroup[3] = 0

    def render(self, qpos: np.ndarray, grippers: np.ndarray | None = None) -> np.ndarray:
        """``(H, W, 3)`` uint8 RGB of one state: ``qpos`` (nq,), ``grippers`` (2, 3) mocap positions."""
        m, d = self.scene.model, self._data
        if grippers is not None:
            d.mocap_pos[self.scene.grip_mocap] = grippers
        pose_state(m, d, qpos)
        self._renderer.update_scene(d, camera=self._cam, scene_option=self._opt)
        return self._renderer.render().copy()

    def worlds(self, sim, ids) -> list[np.ndarray]:
        """RGB images of the worlds ``ids`` of a batched simulator."""
        ids = np.asarray(ids, int)
        return [self.render(q, g) for q, g in zip(sim.qpos_rows(ids), sim.grippers(ids))]


def _to_cells(hm, points):
    """Grid ``(col, row)`` of world points ``(n, 3)`` on a height map's plane (numpy fields)."""
    d = np.asarray(points, float) - np.asarray(hm.origin, float)
    dy, dx = hm.spacing
    return np.stack([d @ np.asarray(hm.u_axis, float) / dx, d @ np.asarray(hm.v_axis, float) / dy], -1)


def _fit(img, size):
    import cv2

    h, w = size
    return cv2.resize(
        img, (w, h), interpolation=cv2.INTER_NEAREST if img.dtype == np.uint8 else cv2.INTER_LINEAR
    )


def height_panel(features, size, *, chosen: int | None = None, grasp=None, top_cm: float = 4.0) -> np.ndarray:
    """The height map of one frame's :class:`~jaxcloth.geometry.Features` (numpy leaves) as an
    ``size = (H, W)`` BGR image: 0–``top_cm`` cm colour-mapped, the wrinkles' polynomials (the
    ``chosen`` rank in red, the others white) and the ``grasp`` points ``(k, 3)`` (world, NaN rows
    skipped) as orange rings."""
    import cv2

    hm = features.height_map
    h = np.clip(np.asarray(hm.height, float) / (top_cm / 100.0), 0, 1)
    img = cv2.applyColorMap((h * 255).astype(np.uint8), cv2.COLORMAP_VIRIDIS)
    img[~np.asarray(hm.valid)] = (60, 60, 60)
    scale = np.array([size[1] / img.shape[1], size[0] / img.shape[0]])
    img = _fit(img, size)
    wr = features.wrinkles
    for i in np.nonzero(np.asarray(wr.valid))[0]:
        pts = (wrinkle_curve(wr, i, hm.spacing) * scale).astype(np.int32)
        mine = chosen is not None and i == chosen
        colour, width = ((40, 40, 230), 3) if mine else ((255, 255, 255), 1)
        cv2.polylines(img, [pts], False, colour, width, cv2.LINE_AA)
    if grasp is not None:
        for c in _to_cells(hm, np.asarray(grasp)[~np.isnan(np.asarray(grasp)[:, 0])]) * scale:
            cv2.circle(img, tuple(int(x) for x in c), 7, (0, 140, 255), 2, cv2.LINE_AA)
    return img


def pull_panel(features, size, *, grasp=None, put_down=None) -> np.ndarray:
    """The perceived shape types of one frame (``size`` BGR) with the planned pull: an arrow from
    each grasp point ``(k, 3)`` to its put-down point ``(k, 3)`` (world, NaN rows skipped) and
    the pull distance in cm."""
    import cv2

    types = np.asarray(features.types).astype(int)
    img = _TYPE_BGR[np.clip(types, 0, 9)]
    scale = np.array([size[1] / img.shape[1], size[0] / img.shape[0]])
    img = _fit(img, size)
    img[_fit(np.asarray(features.ridges).astype(np.uint8), size) > 0] = (0, 0, 0)
    if grasp is not None and put_down is not None:
        grasp, put_down = np.asarray(grasp, float), np.asarray(put_down, float)
        ok = ~np.isnan(grasp[:, 0]) & ~np.isnan(put_down[:, 0])
        hm = features.height_map
        a = _to_cells(hm, grasp[ok]) * scale
        b = _to_cells(hm, put_down[ok]) * scale
        for p, q, g, e in zip(a, b, grasp[ok], put_down[ok]):
            p, q = tuple(int(x) for x in p), tuple(int(x) for x in q)
            cv2.arrowedLine(img, p, q, (255, 0, 255), 2, cv2.LINE_AA, tipLength=0.25)
            d = np.linalg.norm((e - g)[:2])
            cv2.putText(img, f"{100 * d:.1f} cm", (q[0] + 4, q[1]), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                        (0, 0, 0), 1, cv2.LINE_AA)  # fmt: skip
    return img


def contact_sheet(rows, labels, *, label_height: int = 18) -> np.ndarray:
    """Stack rows of equal-sized BGR panels (each row a list of panels) into one image, each row
    under a one-line label."""
    import cv2

    out = []
    for panels, text in zip(rows, labels):
        row = np.concatenate(panels, 1)
        bar = np.full((label_height, row.shape[1], 3), 255, np.uint8)
        cv2.putText(
            bar, text, (4, label_height - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA
        )
        out.append(np.concatenate([bar, row], 0))
    return np.concatenate(out, 0)


def write_video(frames, path, fps: float = 4.0) -> None:
    """Write RGB frames ``(H, W, 3)`` uint8 as an MP4 (OpenCV's ``mp4v``)."""
    import cv2

    if not frames:
        raise ValueError("no frames to write")
    h, w = frames[0].shape[:2]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    if not vw.isOpened():
        raise RuntimeError(f"OpenCV cannot write an MP4 to {path}")
    for f in frames:
        vw.write(np.ascontiguousarray(f[..., ::-1]))
    vw.release()


class _Watched:
    def __init__(self):
        self.rows, self.labels, self.frames = [], [], []
        self.seconds = 0.0  # spent rendering this episode


def _timed(method):
    """Charge a render method's time to the watched worlds it served (split evenly)."""
    import functools
    import time

    @functools.wraps(method)
    def wrapper(self, sim, worlds, *args):
        t = time.perf_counter()
        served = self.watching(worlds)
        out = method(self, sim, worlds, *args)
        dt = (time.perf_counter() - t) / max(len(served), 1)
        for w in served:
            self._on[w].seconds += dt
        self.seconds += dt * max(len(served), 1)
        return out

    return wrapper


class EpisodeRenders:
    """Renders chosen episodes of a run (module docstring); the runner's loop calls it.

    Args:
      out_dir: the folder of the renders (``OUT/renders``).
      seeds: the seeds to render.
      size: ``(height, width)`` of each panel and video frame, pixels.
      fps: the video's frames per second.
    """

    def __init__(self, out_dir, seeds, *, size=(240, 320), fps: float = 4.0):
        self.out_dir = Path(out_dir)
        self.seeds = {int(s) for s in seeds}
        self.size = tuple(size)
        self.fps = fps
        self._camera = None
        self._on: dict = {}  # world -> _Watched
        self.seconds = 0.0  # time spent rendering in this process

    def __getstate__(self):  # sent to worker processes and actors without the renderer
        state = dict(self.__dict__)
        state["_camera"], state["_on"] = None, {}
        return state

    def wants(self, seed) -> bool:
        return int(seed) in self.seeds

    def watching(self, worlds) -> list[int]:
        return [int(w) for w in worlds if int(w) in self._on]

    def _cam(self, sim):
        if self._camera is None:
            self._camera = CellCamera(sim.scene, self.size)
        return self._camera

    def begin(self, sim, w) -> None:
        self._on[int(w)] = _Watched()
        self.frames(sim, [w])

    @_timed
    def frames(self, sim, worlds) -> None:
        """A video frame of each watched world among ``worlds``."""
        worlds = self.watching(worlds)
        if worlds:
            for w, img in zip(worlds, self._cam(sim).worlds(sim, worlds)):
                self._on[w].frames.append(img)

    @_timed
    def perceived(self, sim, eps: dict, features, decision) -> None:
        """A sheet row for every watched running world: its view, perception and decision."""
        import jax

        worlds = self.watching(eps)
        if not worlds:
            return
        views = self._cam(sim).worlds(sim, worlds)
        acting = {int(w): r for r, w in enumerate(decision.worlds)}
        info = decision.info
        for w, view in zip(worlds, views):
            f = jax.tree.map(lambda x, w=w: np.asarray(x[w]), features)
            grasp = put_down = chosen = None
            what = decision.ended.get(w, ("", ""))[0] or ("acts" if w in acting else "no action")
            if w in acting:
                r = acting[w]
                sched = decision.schedule
                at, off = sched.grasp_at[r], sched.release_at[r]
                wp = sched.waypoints[r]
                grasp = np.array([wp[g, at[g]] if at[g] >= 0 else np.full(3, np.nan) for g in range(2)])
                put_down = np.array([wp[g, off[g]] if off[g] >= 0 else np.full(3, np.nan) for g in range(2)])
                choice = getattr(info, "choice", None)
                outline = getattr(info, "outline", None)
                if outline is not None and outline[r]:
                    what = "pulls the raised edge"
                elif choice is not None:
                    chosen = int(choice[r][0])
                    what = f"pulls wrinkle {chosen + 1}" + (" from its far side" if choice[r][1] else "")
                arms = getattr(info, "arms", None)
                if arms is not None:
                    what += " with " + (
                        "both arms" if arms[r].all() else ("the right arm" if arms[r][0] else "the left arm")
                    )
            n = int(np.sum(np.asarray(f.wrinkles.valid)))
            label = (
                f"iteration {eps[w].it + 1}: {n} wrinkles, max pull {100 * float(f.max_pull):.1f} cm; {what}"
            )
            panels = [view[..., ::-1], height_panel(f, self.size, chosen=chosen, grasp=grasp),
                      pull_panel(f, self.size, grasp=grasp, put_down=put_down)]  # fmt: skip
            self._on[w].rows.append(panels)
            self._on[w].labels.append(label)

    def end(self, sim, ep, w) -> Path | None:
        """Write the sheet and the video of the episode in world ``w`` (and ``render.json``: the
        seconds spent rendering it, the rows and frames); returns their folder."""
        import json
        import time

        import cv2

        t0 = time.perf_counter()
        got = self._on.pop(int(w), None)
        if got is None:
            return None
        self._on[int(w)] = got
        self.frames(sim, [w])  # the final state
        self._on.pop(int(w))
        values = () if ep.value is None else np.atleast_1d(ep.value)
        name = "_".join([str(ep.seed)] + [f"{v:g}" for v in values])
        folder = self.out_dir / name
        folder.mkdir(parents=True, exist_ok=True)
        rows, labels = got.rows, got.labels
        if not rows:  # ended before its first perception
            first = got.frames[0][..., ::-1]
            blank = np.full_like(first, 255)
            rows, labels = [[first, blank, blank]], [f"start; ended {ep.reason}"]
        else:
            labels = labels[:-1] + [labels[-1] + f" -> ended {ep.reason}"]
        cv2.imwrite(str(folder / "sheet.png"), contact_sheet(rows, labels))
        write_video(got.frames, folder / "episode.mp4", self.fps)
        first, final = got.frames[0][..., ::-1], got.frames[-1][..., ::-1]
        cv2.imwrite(str(folder / "final.png"), final)
        np.save(folder / "final_vertices.npy", sim.vertices([w])[0])
        cv2.imwrite(
            str(folder / "before_after.png"),
            contact_sheet(
                [[first, final]], [f"seed {ep.seed}: the start | after {ep.it} actions ({ep.reason})"]
            ),
        )
        seconds = got.seconds + time.perf_counter() - t0
        self.seconds += time.perf_counter() - t0
        stats = {
            "seed": int(ep.seed),
            "rows": len(rows),
            "frames": len(got.frames),
            "render_seconds": round(seconds, 3),
        }
        (folder / "render.json").write_text(json.dumps(stats) + "\n")
        return folder


def video_frames(path) -> int:
    """The frame count of a video, as OpenCV reads it (decoding every frame)."""
    import cv2

    cap = cv2.VideoCapture(os.fspath(path))
    n = 0
    while cap.isOpened():
        ok, _ = cap.read()
        if not ok:
            break
        n += 1
    cap.release()
    return n


def sensor_sheet(config, seed: int, path, *, sensors=("ideal", "xtion", "stereo"), size=(240, 320)) -> Path:
    """One start seen by several sensors, side by side: the cell camera, then each sensor's
    perceived height map (as :func:`height_panel`, with its wrinkles), written as a PNG.

    Args:
      config: an :class:`~envs.config.EpisodeConfig` (its sensor is replaced by each of ``sensors``).
      seed: the episode seed whose start (``config.start``) is shown; every sensor sees the same
        state (simulated once, restored bit-exactly into each sensor's simulator), in its first
        frame (the frame an episode of this seed perceives first).
      path: the PNG to write.
    """
    import dataclasses

    import cv2
    import jax

    from envs.loop import setup
    from envs.starts import simulate_starts
    from jaxcloth.geometry import perceive_batch

    state = view = None
    panels, names = [], []
    for kind in sensors:
        cfg = dataclasses.replace(config, sensor=kind)
        world = setup(cfg, 1, threads=1)
        try:
            sim = world.sim
            if state is None:
                simulate_starts(cfg, sim, np.arange(1), [int(seed)])
                state, steps = sim.get_state([0]), int(sim.steps[0])
                view = CellCamera(sim.scene, size)
                panels.append(view.worlds(sim, [0])[0][..., ::-1])
                view.close()
                names.append("cell camera")
            else:
                sim.set_state(state, [0])
                sim.set_steps([steps], [0])
            frames = world.sensor.frames(sim, [0], keys=np.array([int(seed)]), frame_index=np.array([0]))
            f = jax.tree.map(lambda x: np.asarray(x[0]), perceive_batch(frames, world.params))
            panels.append(height_panel(f, size))
            names.append(
                f"{kind}: {int(np.sum(f.wrinkles.valid))} wrinkles, max pull {100 * float(f.max_pull):.1f} cm"
            )
        finally:
            world.close()
    label = f"seed {seed} ({config.garment}, {config.start_name}), height 0-4 cm: " + " | ".join(names)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), contact_sheet([panels], [label]))
    return path
