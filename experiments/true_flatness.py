"""The true flatness measure (:mod:`envs.flatness`) on garments a person would call flat, and on
the final states of flattening episodes ranked on a contact sheet: the data behind its thresholds.

    python experiments/true_flatness.py [--episodes 24] [--seed 0] [--drops 12] [--out DIR]
        [--figure experiments/figures/true_flatness_sheet.png]

Three sets of states, each measured by its wrinkle, fold and strain deficits:

* **laid**: each garment (towel, t-shirt, shorts) laid flat and settled for 2 s;
* **dropped**: each garment dropped flat from 2–5 cm, tilted by up to 5° about a random axis in
  the table plane and shifted by up to 2 cm, then settled (``--drops`` per garment); and, to
  size what an action must change to count (``EFFECT_TOLERANCE``), the change in their deficits
  over one more second of rest;
* **final**: the final states of ``--episodes`` flattening episodes (wrinkled towels, ideal depth,
  dual arm, the default settings), rendered by the cell camera and ranked by the wrinkle + fold
  deficit on a contact sheet, each labelled with its deficits and whether it counts as truly flat.

Writes DIR/true_flatness.txt (the table), DIR/true_flatness.json (every state's deficits),
DIR/true_flatness_sheet.png, and the episodes' records and renders under DIR (resumes).
"""

from __future__ import annotations

# isort: off
import jaxcloth  # noqa: F401 - first: it fixes the numerical libraries' code paths before they load
# isort: on

import json
import math
import shutil
import sys
from pathlib import Path

import numpy as np
from _common import executor, fmt, parser, print_table

from envs import CoverageGrid, EpisodeConfig, flat, flatness_measures, make_scene, make_simulator, truly_flat
from envs.flatness import EFFECT_TOLERANCE, FLAT_EXCESS_LENGTH, FLAT_FOLD_DEFICIT, MEASURES, shape_deficit

GARMENTS = ("towel", "tshirt", "shorts")


def _measure(grid, sim) -> list[dict]:
    d = flatness_measures(grid, sim.vertices())
    return [{k: float(d[k][i]) for k in MEASURES} for i in range(sim.nworld)]


def laid_and_dropped(drops: int, seed: int, threads: int) -> tuple[list[dict], list[dict], list[float]]:
    """The laid and dropped states' deficits (module docstring) and the dropped states' change
    in wrinkle + fold deficit over one more second of rest."""
    laid, dropped, rest = [], [], []
    rng = np.random.default_rng(seed)
    for g in GARMENTS:
        scene = make_scene(g)
        grid = CoverageGrid(scene)
        sim = make_simulator(scene, drops, nthread=threads)
        flat(sim, settle_steps=400)
        laid += [{"garment": g, **m} for m in _measure(grid, sim)[:1]]
        p = scene.flat_positions
        c = p.mean(0)
        q = np.empty((drops,) + p.shape)
        for i in range(drops):
            axis = np.r_[rng.normal(size=2), 0.0]
            axis /= np.linalg.norm(axis)
            tilt = math.radians(rng.uniform(0, 5))
            k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
            rot = np.eye(3) + math.sin(tilt) * k + (1 - math.cos(tilt)) * k @ k  # Rodrigues
            shift = np.r_[rng.uniform(-0.02, 0.02, 2), rng.uniform(0.02, 0.05)]
            q[i] = (p - c) @ rot.T + c + shift
            q[i, :, 2] = np.maximum(q[i, :, 2], scene.rest_z + 0.002)  # nothing starts in the table
        sim.reset()
        sim.set_vertices(q)
        sim.settle(600, speed=0.01, min_steps=100)
        before = _measure(grid, sim)
        sim.settle(200, speed=0.0, min_steps=200)
        after = _measure(grid, sim)
        for i, (b, a) in enumerate(zip(before, after)):
            if not sim.failed[i]:
                dropped.append({"garment": g, **b})
                rest.append(float(shape_deficit(a) - shape_deficit(b)))
    return laid, dropped, rest


def final_states(args) -> list[dict]:
    """The episodes' final measures, one per record, measured again on the final mesh that the
    renders keep (and checked against the record), with the paths of the renders."""
    from envs.episode import run_episodes

    cfg = EpisodeConfig(garment="towel", sensor="ideal", arms="dual")  # the default, wrinkled start
    seeds = list(range(args.seed, args.seed + args.episodes))
    renders = args.out / "renders"
    recs = run_episodes(
        cfg,
        seeds,
        batch=args.batch,
        out_dir=args.out,
        render=len(seeds),
        render_dir=renders,
        **executor(args),
    )
    scene = make_scene(cfg.scene_name)
    grid = CoverageGrid(scene)
    out = []
    for r in sorted(recs, key=lambda r: r["seed"]):
        folder = renders / str(r["seed"])
        path = folder / "final_vertices.npy"
        if not path.exists():
            raise SystemExit(f"error: {path} is missing: rerun into a new --out")
        v = np.load(path)
        m = {k: float(x[0]) for k, x in flatness_measures(grid, v[None]).items()}
        for k in MEASURES:
            if abs(m[k] - r[f"final_{k}"]) > 1e-5:
                raise SystemExit(f"error: seed {r['seed']}: its record's final_{k} is not its final mesh's")
        out.append(
            {
                "seed": r["seed"],
                "actions": r["rni"],
                "halt_reason": r["halt_reason"],
                **m,
                "final_coverage": r["final_coverage"],
                "max_wrinkle_height": r["final_max_wrinkle_height"],
                "render": str(folder / "final.png"),
                "vertices": str(path),
            }
        )
    return out


def height_map(scene, vertices: np.ndarray, size: tuple[int, int], top_mm: float = 20.0) -> np.ndarray:
    """``(H, W, 3)`` uint8 BGR: the cloth's height above the resting cloth, mm, seen from above
    (the mesh's triangles coloured by their vertices' heights, 0 to ``top_mm``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h, w = size
    fig = plt.figure(figsize=(w / 100, h / 100), dpi=100)
    ax = fig.add_axes([0, 0, 1, 1])
    z = 1e3 * (vertices[:, 2] - scene.rest_z)
    ax.tripcolor(vertices[:, 0], vertices[:, 1], scene.mesh.triangles, z, shading="gouraud",
                 cmap="viridis", vmin=0.0, vmax=top_mm)  # fmt: skip
    c = scene.flat_positions[:, :2].mean(0)
    ax.set_xlim(c[0] - 0.33, c[0] + 0.33)
    ax.set_ylim(c[1] - 0.25, c[1] + 0.25)
    ax.set_axis_off()
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[..., :3][..., ::-1].copy()
    plt.close(fig)
    return img


def sheet(finals: list[dict], path: Path, columns: int = 6) -> None:
    """The final states ranked by wrinkle + fold deficit, flattest first: each the cell camera's
    view above the height map of the cloth (0–20 mm)."""
    import cv2

    from envs.render import contact_sheet

    scene = make_scene(EpisodeConfig().scene_name)
    ranked = sorted(finals, key=lambda f: shape_deficit(f))
    panels = []
    for n, f in enumerate(ranked):
        img = cv2.imread(f["render"])
        if img is None:
            raise SystemExit(f"error: no render at {f['render']}; rerun into a new --out")
        img = img[20:-20, 30:-30].copy()
        ok = bool(truly_flat(f))
        heights = height_map(scene, np.load(f["vertices"]), img.shape[:2])
        img = np.concatenate([img, heights], 0)
        colour = (0, 140, 0) if ok else (0, 0, 200)
        cv2.rectangle(img, (0, 0), (img.shape[1] - 1, img.shape[0] - 1), colour, 3)
        for line, text in enumerate(
            (
                f"#{n + 1} seed {f['seed']}: {'truly flat' if ok else 'not flat'}",
                f"excess {1e3 * f['max_excess_length']:.1f} mm  fold {f['fold_deficit']:.4f}",
                f"wrinkle deficit {f['wrinkle_deficit']:.4f}",
                f"{f['actions']} actions, max height {1e3 * f['max_wrinkle_height']:.0f} mm",
            )
        ):
            cv2.putText(img, text, (6, 16 + 15 * line), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 255), 1,
                        cv2.LINE_AA)  # fmt: skip
        panels.append(img)
    blank = np.full_like(panels[0], 255)
    rows, labels = [], []
    for i in range(0, len(panels), columns):
        row = panels[i : i + columns]
        rows.append(row + [blank] * (columns - len(row)))
        labels.append(
            f"ranks {i + 1}-{i + len(row)} by wrinkle + fold deficit, each view above its height map "
            f"(0-20 mm); truly flat (green): largest excess length <= {1e3 * FLAT_EXCESS_LENGTH:g} mm, "
            f"fold <= {FLAT_FOLD_DEFICIT}"
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), contact_sheet(rows, labels))


def _row(name: str, states: list[dict]) -> list[str]:
    m = {k: np.array([s[k] for s in states]) for k in MEASURES}
    flat_ = float(np.mean(truly_flat(m)))

    def q(x, scale=1.0, spec=".4f"):
        x = scale * x
        return " / ".join(f"{v:{spec}}" for v in (np.min(x), np.median(x), np.percentile(x, 90), np.max(x)))

    return [name, str(len(states)), q(m["max_excess_length"], 1e3, ".1f"), q(m["wrinkle_deficit"]),
            q(m["fold_deficit"]), fmt(flat_, ".0f", pct=True)]  # fmt: skip


def main(argv=None) -> int:
    p = parser(__doc__, episodes=24, out="results/true_flatness")
    p.add_argument("--drops", type=int, default=12, help="dropped states per garment (12)")
    p.add_argument("--figure", type=Path, default=None, help="also write the contact sheet here")
    args = p.parse_args(argv)
    if args.episodes < 1 or args.drops < 1:
        raise SystemExit("error: --episodes and --drops must be at least 1")
    args.out.mkdir(parents=True, exist_ok=True)
    laid, dropped, rest = laid_and_dropped(args.drops, args.seed, args.threads or 2)
    finals = final_states(args)
    rows = [_row(f"laid flat ({g})", [s for s in laid if s["garment"] == g]) for g in GARMENTS]
    rows += [_row(f"dropped flat ({g})", [s for s in dropped if s["garment"] == g]) for g in GARMENTS]
    rows.append(_row("final states (wrinkled towel, ideal, dual)", finals))
    text = print_table(
        "True flatness measures (min / median / p90 / max)",
        ["states", "n", "largest excess length mm", "wrinkle deficit", "fold deficit", "truly flat"],
        rows,
    )
    rest = np.abs(rest)
    extra = (
        "\nchange in wrinkle + fold deficit over 1 s more rest (dropped states): "
        f"median {np.median(rest):.5f}, p95 {np.percentile(rest, 95):.5f}, max {np.max(rest):.5f} "
        f"(EFFECT_TOLERANCE {EFFECT_TOLERANCE})"
    )
    print(extra)
    (args.out / "true_flatness.txt").write_text(text + extra + "\n")
    (args.out / "true_flatness.json").write_text(
        json.dumps(
            {"laid": laid, "dropped": dropped, "rest_change": rest.tolist(), "final": finals}, indent=1
        )
    )
    sheet(finals, args.out / "true_flatness_sheet.png")
    if args.figure is not None:
        args.figure.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(args.out / "true_flatness_sheet.png", args.figure)
    print(f"contact sheet: {args.out / 'true_flatness_sheet.png'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
