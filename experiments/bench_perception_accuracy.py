"""Perception accuracy against ground truth: wrinkle recall, precision, direction, size, pull.

    python experiments/bench_perception_accuracy.py [--sources synthetic,reference,faceted,towel]
        [--conditions ideal,xtion,stereo] [--cases 24] [--seed 0] [--sigma M]
        [--json results/bench_perception_accuracy.jsonl]

Sources and their truth (world frame, metres, radians):

* ``synthetic``: garments of :func:`jaxcloth.synthetic.separated_wrinkles` (1–4 raised-cosine
  wrinkles, 1–4 cm high crests, 2–6 cm wide, footprints 2 cm apart), seen top-down at 1 m on a
  480 × 640 grid of 1.7 mm; ``xtion`` passes the ideal depth through the Xtion model
  (:func:`envs.sensors.sensor_model`). Sigma: the CLI's default (noise and creases, chosen
  inside the perception: ``sigma_auto``).
* ``reference``: the ``synthetic`` garments with ideal depth perceived by the NumPy reference
  (``experiments/reference_numpy.py``) at the same sigma: which of the two is right where they
  disagree.
* ``faceted``: one 3 cm high, 10 cm wide cosine wrinkle on a cloth of 2 cm flat facets
  (:func:`jaxcloth.synthetic.faceted`, rising and falling diagonals) at every 15°, ideal depth,
  the CLI's defaults (issue 24: direction within 5° at any angle).
* ``towel``: the MuJoCo towel (25 × 25, 2.1 cm facets, rising and falling triangulations) with a
  wrinkle placed by :func:`envs.initial_states.single_wrinkle` (3 cm crest, 10 cm footprint) at every
  15° and settled, rendered by the episode sensors (``ideal``, ``xtion``, ``stereo``) and perceived
  with the episodes' parameters (:func:`envs.registry.perception_params`, or ``--params``
  files, each used for the sensor it was calibrated for). The truth is the
  placement: direction and crest line as placed, width (inflection to inflection) half
  the footprint, height half the crest height the settled vertices keep, the excess length
  ``G − E`` of the placed profile between its inflection lines, and the true excess length
  across the settled crest from the mesh (:func:`envs.frame_truth.cross_excess`), what a pull
  must remove.

A found wrinkle matches a true one when its centroid lies within max(true width, 2 cm) of the
true crest segment and its direction within 15°; each truth takes its nearest match, other
found wrinkles count against precision. Per condition: recall, precision, median and 90th
percentile direction error (matched), median and 90th percentile absolute height and width
errors (mm), the relative pull error ``pull50`` = ``|pull − e| / e`` against the true excess
``e`` (towel only) with the median ratio ``pull/e``, and the relative length error ``ge50`` =
``|pull / coeff_spring − (G − E)| / (G − E)`` against the placed profile
(:mod:`envs.perception_scores`). Targets
(issue 24): recall ≥ 0.95 with median direction error ≤ 3° on ideal depth; recall ≥ 0.85 on
the Xtion model. One JSON row per run is appended to ``--json``.
"""

from __future__ import annotations

# isort: off
import jaxcloth  # noqa: F401 - first: it fixes the numerical libraries' code paths before they load
# isort: on

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
from _bench import append_row  # noqa: E402

from envs.perception_scores import found_wrinkles, summarise  # noqa: E402

# --------------------------------------------------------------------------- sources


def _synthetic_truth(wr) -> dict:
    """World truth of a :class:`jaxcloth.synthetic.Wrinkle` seen by ``top_down_frame`` (world
    x = grid x, world y = −grid y)."""
    from jaxcloth import synthetic

    ends = wr.endpoints() * np.array([1.0, -1.0])
    return dict(
        ends=ends, direction=-wr.angle, height=wr.height, width=wr.width, excess=synthetic.excess_length(wr)
    )


def _perceive_cli(frame, sigma=None):
    """The CLI's defaults: sigma from the frame's noise and creases, chosen inside the compiled
    perception (``PerceptionParams(sigma_auto=True)``: :func:`suggest_sigma`'s rule), unless
    given. Returns the features, the params and the sigma used."""
    from jaxcloth.geometry import PerceptionParams, perceive

    params = PerceptionParams(sigma_auto=True) if sigma is None else PerceptionParams().replace(sigma=sigma)
    features = perceive(frame, params)
    return features, params, float(features.sigma)


def reference_wrinkles(frame, sigma: float, spacing: float) -> list[dict]:
    """The NumPy reference's wrinkles (``experiments/reference_numpy.py``) of a synthetic frame
    (table plane z = 0, grid ``spacing`` m), in the form of :func:`found_wrinkles`."""
    import reference_numpy as ref

    out, _ = ref.perceive(
        np.asarray(frame.depth, np.float64),
        np.asarray(frame.valid),
        np.asarray(frame.K, np.float64),
        np.asarray(frame.T_world_cam, np.float64),
        np.array([0.0, 0.0, 1.0, 0.0]),
        spacing,
        sigma=sigma,
    )
    return [
        dict(
            xy=w["world"][:2],
            direction=float(np.arctan2(w["world_axis"][1], w["world_axis"][0])),
            height=float(w["height"]),
            width=float(w["width"]),
            excess=float(w["pull"]) / 1.1,
        )
        for w in out
    ]


def synthetic_cases(condition: str, n: int, seed: int, sigma=None, reference=False):
    from envs.sensors import IDEAL, XtionConfig, sensor_model
    from jaxcloth import synthetic
    from jaxcloth.geometry import DepthFrame

    if condition == "stereo" or (reference and condition != "ideal"):
        return None
    spacing, shape = 0.0017, (480, 640)
    cases, sigmas = [], []
    for i in range(n):
        rng = np.random.default_rng([seed, i])
        wrs = synthetic.separated_wrinkles(int(rng.integers(1, 5)), seed * 1000 + i, extent=0.45)
        z = synthetic.wrinkled_surface(shape, spacing, wrs, garment=(0.6, 0.6))
        frame = synthetic.top_down_frame(z, spacing)
        cfg = IDEAL if condition == "ideal" else XtionConfig()
        depth, ok = sensor_model(
            np.asarray(frame.depth), cfg, np.random.default_rng([seed, i, 1]), np.asarray(frame.K)
        )
        frame = DepthFrame.from_depth(depth, np.asarray(frame.K), np.asarray(frame.T_world_cam), valid=ok)
        feats, params, s = _perceive_cli(frame, sigma)
        sigmas.append(s)
        found = (
            reference_wrinkles(frame, s, spacing)
            if reference
            else found_wrinkles(feats, float(params.coeff_spring))
        )
        cases.append(([_synthetic_truth(w) for w in wrs], found))
    return cases, sigmas


def reference_cases(condition: str, n: int, seed: int, sigma=None):
    """The synthetic garments (ideal depth) perceived by the NumPy reference, at the CLI's sigma."""
    return synthetic_cases(condition, n, seed, sigma, reference=True)


def faceted_cases(condition: str, n: int, seed: int, sigma=None):
    from jaxcloth import synthetic

    if condition != "ideal":
        return None
    spacing, shape = 0.0015, (400, 400)
    cases, sigmas = [], []
    for diagonal in ("rising", "falling"):
        for k in range(12):
            a = np.deg2rad(15.0 * k)
            c = tuple(np.random.default_rng([seed, k]).uniform(-0.01, 0.01, 2))
            wr = synthetic.Wrinkle(center=c, angle=a, height=0.015, width=0.05, length=0.35)
            z = synthetic.faceted(
                np.zeros(shape),
                spacing,
                diagonal=diagonal,
                sample=lambda x, y, wr=wr: synthetic.wrinkle_height(x, y, wr),
            )
            frame = synthetic.top_down_frame(z + 0.002, spacing)
            feats, params, s = _perceive_cli(frame, sigma)
            sigmas.append(s)
            cases.append(([_synthetic_truth(wr)], found_wrinkles(feats, float(params.coeff_spring))))
    return cases, sigmas


def towel_cases(condition: str, n: int, seed: int, sigma=None, params_file=None):
    import dataclasses

    import jax

    from envs import EpisodeConfig
    from envs.calibration_data import placed_at
    from envs.calibration_scores import placed_truth
    from envs.calibration_truth import frame_truths
    from envs.initial_states import ridge_profile
    from envs.loop import setup
    from envs.registry import perception_params
    from jaxcloth.geometry import perceive_batch

    height, footprint = 0.03, 0.10
    s_tab, _, arc = ridge_profile(height, footprint)
    excess = 2 * (np.interp(footprint / 4, s_tab, arc) - footprint / 4)
    config = EpisodeConfig(sensor=condition, start="flat")
    cases, sigmas = [], []
    angles = np.deg2rad(15.0 * np.arange(12))
    for diagonal in ("rising", "falling"):
        world = setup(
            config,
            len(angles),
            scene_config=dataclasses.replace(config.scene_config(), mesh_diagonal=diagonal),
        )
        params = world.params
        if params_file is not None:
            params = params.replace(**params_file)
        if sigma is not None:
            params = params.replace(sigma=sigma)
        data = placed_at(world, angles, height, footprint, key_base=100 * seed)
        feats = perceive_batch(data.frames, params)
        scene = world.sim.scene
        truth = frame_truths(data, params, scene, float(perception_params(scene, "ideal").sigma))
        for i in range(len(angles)):
            f = jax.tree.map(lambda x, i=i: x[i], feats)
            t = placed_truth(data, truth, i, width=footprint / 4 * 2, excess=float(excess))
            t["height"] = float(data.vertices[i][:, 2].max() - scene.rest_z) / 2
            cases.append(([t], found_wrinkles(f, float(params.coeff_spring))))
            sigmas.append(float(params.sigma))
        world.close()
    return cases, sigmas


SOURCES = {
    "synthetic": synthetic_cases,
    "reference": reference_cases,
    "faceted": faceted_cases,
    "towel": towel_cases,
}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sources", default="synthetic,reference,faceted,towel")
    p.add_argument("--conditions", default="ideal,xtion,stereo")
    p.add_argument("--cases", type=int, default=24, help="synthetic garments per condition")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--sigma", type=float, default=None, help="smoothing sigma (m) instead of the defaults")
    p.add_argument(
        "--params",
        default=None,
        metavar="PARAMS.json[,...]",
        help="towel source: parameter files (jaxcloth calibrate), each used for its sensor",
    )
    p.add_argument("--json", type=Path, default=Path("results/bench_perception_accuracy.jsonl"))
    args = p.parse_args(argv)

    row = {"benchmark": "perception_accuracy", "time": time.strftime("%Y-%m-%dT%H:%M:%S"), "seed": args.seed}
    head = f"{'source':10s} {'condition':9s} {'truth':>5s} {'recall':>6s} {'prec':>5s}"
    head += f" {'dir50':>6s} {'dir90':>6s}"
    head += f" {'h50mm':>6s} {'w50mm':>6s} {'pull50':>6s} {'pull/e':>6s} {'ge50':>6s} {'sigma mm':>9s}"
    lines = [head]
    for source in args.sources.split(","):
        for cond in args.conditions.split(","):
            t0 = time.perf_counter()
            extra = {}
            if source == "towel" and args.params:
                from _common import params_for

                extra["params_file"] = dict(params_for(cond, args.params)) or None
            got = SOURCES[source](cond, args.cases, args.seed, args.sigma, **extra)
            if got is None:
                continue
            cases, sigmas = got
            s = summarise(cases)
            s["sigma_m"] = [float(np.min(sigmas)), float(np.max(sigmas))]
            s["seconds"] = round(time.perf_counter() - t0, 1)
            row[f"{source}/{cond}"] = s

            def fmt(v, scale=1.0, spec="6.2f"):
                return f"{v * scale:{spec}}" if v is not None else f"{'-':>6s}"

            line = f"{source:10s} {cond:9s} {s['truths']:5d} {s['recall']:6.2f} {s['precision']:5.2f}"
            line += f" {fmt(s['direction_deg_median'], 1, '6.1f')} {fmt(s['direction_deg_p90'], 1, '6.1f')}"
            line += f" {fmt(s['height_mm_median'])} {fmt(s['width_mm_median'])} {fmt(s['pull_rel_median'])}"
            line += f" {fmt(s['pull_ratio_median'])} {fmt(s['ge_rel_median'])}"
            line += f" {s['sigma_m'][0] * 1e3:4.1f}-{s['sigma_m'][1] * 1e3:4.1f}"
            print(line, flush=True)
            lines.append(line)
    print("\n".join(lines))
    print(
        "targets: recall >= 0.95 and median direction error <= 3 deg on ideal depth; recall >= 0.85 (Xtion)"
    )
    append_row(args.json, row)
    return 0


if __name__ == "__main__":
    sys.exit(main())
