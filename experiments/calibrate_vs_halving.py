"""Calibration by gradient against the successive-halving tuner, on one loss, per CPU-second.

    python experiments/calibrate_vs_halving.py --starts BANK [--sensor xtion] [--placed 12]
        [--states 5] [--iterations 15] [--candidates 16] [--json results/calibrate_vs_halving.jsonl]

Both search the same parameters in the same box (:data:`envs.calibrate.BOUNDS`, all of
:data:`~envs.calibrate.CALIBRATED`) for the lowest :func:`jaxcloth.geometry.calibration_loss` on
the same frames: ``jaxcloth calibrate``'s training set for one sensor (placed wrinkles and bank
starts drawn in, :mod:`envs.calibration_data`), its loss batch built once at the sensor's
defaults (one round: the hard pipeline's choices fixed, so both see the same smooth function).

* **gradient**: L-BFGS-B from the defaults on ``jax.value_and_grad`` of the whole batch's loss
  (what one round of ``jaxcloth calibrate`` does);
* **halving**: :func:`envs.halving.successive_halving` (Sobol candidates, paired differences
  from the defaults, response-surface proposals), whose "seeds" are the frames: a candidate is
  judged on one frame's loss per seed, more frames per round, for a budget of as many frame
  losses as the gradient's CPU time buys (a frame's loss timed on the spot).

Both are timed in CPU seconds of this process (``time.process_time``, compiles excluded by a
warm-up call each), and the best point each found is scored by the whole batch's loss. One
JSON row per run is appended to ``--json``.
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

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from _bench import append_row  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--starts", required=True, help="a bank of wrinkled towel starts")
    p.add_argument("--sensor", default="xtion", choices=("ideal", "xtion", "stereo"))
    p.add_argument("--placed", type=int, default=12)
    p.add_argument("--states", type=int, default=5)
    p.add_argument("--iterations", type=int, default=15, help="L-BFGS-B iterations")
    p.add_argument("--candidates", type=int, default=16, help="halving's Sobol candidates")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path, default=Path("results/calibrate_vs_halving.jsonl"))
    args = p.parse_args(argv)
    from scipy.optimize import minimize

    from envs import EpisodeConfig
    from envs.calibrate import CALIBRATED, SIGMA_MAX, unit_params, unit_vector
    from envs.calibration_data import concat, placed_frames, state_frames
    from envs.calibration_truth import FrameTruths, loss_batch
    from envs.halving import successive_halving
    from envs.loop import setup
    from envs.registry import perception_params
    from envs.starts import StartBank
    from jaxcloth.geometry import perceive_batch
    from jaxcloth.geometry.calibration_loss import calibration_loss

    bank = StartBank(args.starts)
    cfg = EpisodeConfig(sensor=args.sensor)
    wp = setup(EpisodeConfig(sensor=args.sensor, start="flat"), args.placed)
    placed = placed_frames(wp, args.placed, args.seed)
    wp.close()
    ws = setup(cfg, args.states)
    bank.check(cfg, ws.sim)
    data = concat([placed, state_frames(ws, bank, bank.seeds[: args.states])])
    params0, scene = ws.params.replace(sigma_max=SIGMA_MAX), ws.sim.scene
    ws.close()
    ref = float(perception_params(scene, "ideal").sigma)
    feats = perceive_batch(data.frames, params0)
    truth = FrameTruths(data, feats.height_map, scene, ref)
    batch = loss_batch(data, feats, params0, truth)
    spacing = truth.loss_spacing
    b = len(data)

    whole = jax.jit(
        jax.value_and_grad(lambda x: calibration_loss(unit_params(params0, x), batch, spacing)[0])
    )
    one = jax.jit(lambda x, fb: calibration_loss(unit_params(params0, x), fb, spacing)[0])
    x0 = unit_vector(params0)
    whole(jnp.asarray(x0, jnp.float32))  # compile both outside the timings
    frames = [jax.tree.map(lambda a, i=i: a[i : i + 1], batch) for i in range(b)]
    one(jnp.asarray(x0, jnp.float32), frames[0])

    # gradient
    trace = []
    t0 = time.process_time()

    def fun(x):
        v, g = whole(jnp.asarray(x, jnp.float32))
        trace.append((time.process_time() - t0, float(v)))
        return float(v), np.asarray(g, np.float64)

    res = minimize(
        fun, x0, jac=True, method="L-BFGS-B", bounds=[(0, 1)] * len(x0), options=dict(maxiter=args.iterations)
    )
    grad_cpu = time.process_time() - t0
    grad_best = float(res.fun)

    # halving over frames, in the unit box, given the gradient's CPU time: as many frame losses
    # as that buys (a frame's loss timed here, without gradient)
    t1 = time.process_time()
    for i in range(b):
        float(one(jnp.asarray(x0, jnp.float32), frames[i]))
    per_frame = (time.process_time() - t1) / b
    evaluations = max(int(grad_cpu / per_frame), 4 * args.candidates)

    def evaluate(values, seeds):
        out = []
        for v in values:
            x = jnp.asarray(v, jnp.float32)
            loss = np.array([float(one(x, frames[s % b])) for s in seeds])
            # the objective (rni_any: the per-seed value, unconstrained) reads "rni" only; the
            # tuner's bookkeeping also wants a coverage per seed, which a loss does not have
            out.append({"rni": loss, "final_coverage": np.full(len(seeds), np.nan)})
        return out

    t0 = time.process_time()
    halving = successive_halving(
        evaluate,
        list(CALIBRATED),
        [(0.0, 1.0)] * len(CALIBRATED),
        evaluations,
        baseline=list(x0),
        objective="rni_any",
        candidates=args.candidates,
        eta=2,
        seed=args.seed,
    )
    halv_cpu = time.process_time() - t0
    best_x = np.array([halving["best"]["values"][n] for n in CALIBRATED])
    halv_best = float(whole(jnp.asarray(best_x, jnp.float32))[0])
    start = float(whole(jnp.asarray(x0, jnp.float32))[0])

    def values(x):
        fitted = unit_params(params0, jnp.asarray(x, jnp.float32))
        return {n: float(getattr(fitted, n)) for n in CALIBRATED}

    row = dict(
        benchmark="calibrate_vs_halving",
        time=time.strftime("%Y-%m-%dT%H:%M:%S"),
        sensor=args.sensor,
        frames=b,
        start_loss=start,
        gradient=dict(loss=grad_best, cpu_s=round(grad_cpu, 2), evaluations=len(trace), values=values(res.x)),
        halving=dict(
            loss=halv_best, cpu_s=round(halv_cpu, 2), frame_losses=halving["episodes"], values=values(best_x)
        ),
    )
    print(f"{args.sensor}, {b} frames, the loss at the defaults {start:.4f}")
    print(f"{'method':10s} {'loss':>8s} {'CPU s':>8s} {'loss drop per CPU s':>20s}")
    for name, loss, cpu in (("gradient", grad_best, grad_cpu), ("halving", halv_best, halv_cpu)):
        print(f"{name:10s} {loss:8.4f} {cpu:8.1f} {(start - loss) / max(cpu, 1e-9):20.4f}")
    drop_g, drop_h = (start - grad_best) / max(grad_cpu, 1e-9), (start - halv_best) / max(halv_cpu, 1e-9)
    ratio = drop_g / drop_h if drop_h > 0 else float("inf")
    print(f"gradient / halving, loss drop per CPU-second: {ratio:.1f}x")
    append_row(args.json, row)
    return 0


if __name__ == "__main__":
    sys.exit(main())
