"""Shared by the ``bench_*.py`` scripts: results are appended as one JSON line per run."""

from __future__ import annotations

import collections
import json
import time
from pathlib import Path


def append_row(path: Path, record: dict) -> None:
    """Append ``record`` as a JSON line to ``path`` (its folder is created) and say so."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a") as f:
        f.write(json.dumps(record) + "\n")
    print(f"  appended a row to {path}")


class StageProfile:
    """Wall time of each stage of a run, by wrapping the functions that stage calls.

    Exclusive times: a wrapped call made inside another (MuJoCo steps inside a settle, inside an
    execution) counts only for the inner stage. ``wrap(owner, name, stage)`` replaces
    ``owner.name`` (a class's method or a module's function) until :meth:`restore`; with
    ``block`` the result is waited for (JAX dispatches asynchronously: the wait is the stage's).
    """

    def __init__(self):
        self.seconds = collections.defaultdict(float)
        self.calls = collections.defaultdict(int)
        self._open: list[float] = []  # per open call: the time its nested wrapped calls took
        self._undo: list = []

    def wrap(self, owner, name: str, stage: str, *, block: bool = False) -> None:
        inner = getattr(owner, name)

        def timed(*args, **kwargs):
            t0 = time.perf_counter()
            self._open.append(0.0)
            try:
                out = inner(*args, **kwargs)
                if block:
                    import jax

                    jax.block_until_ready(out)
                return out
            finally:
                dt = time.perf_counter() - t0
                nested = self._open.pop()
                self.seconds[stage] += dt - nested
                self.calls[stage] += 1
                if self._open:
                    self._open[-1] += dt

        self._undo.append((owner, name, inner))
        setattr(owner, name, timed)

    def restore(self) -> None:
        while self._undo:
            owner, name, inner = self._undo.pop()
            setattr(owner, name, inner)

    def table(self, wall: float, episodes: int, actions: int, world_steps: int) -> tuple[list[str], dict]:
        """Lines of a table (per episode, per action, per world-step, share of the wall time) and
        the same as a dict; ``other`` is the wall time no wrapped stage took."""
        rows = dict(sorted(self.seconds.items(), key=lambda kv: -kv[1]))
        rows["other (loop, driver)"] = wall - sum(self.seconds.values())
        lines = [f"  {'stage':<24} {'s/episode':>10} {'ms/action':>10} {'us/world-step':>14} {'share':>7}"]
        out = {}
        for stage, s in rows.items():
            out[stage] = {"s": s, "s_per_episode": s / episodes, "ms_per_action": 1e3 * s / max(actions, 1),
                          "us_per_world_step": 1e6 * s / max(world_steps, 1), "share": s / wall}  # fmt: skip
            lines.append(
                f"  {stage:<24} {s / episodes:10.3f} {1e3 * s / max(actions, 1):10.1f} "
                f"{1e6 * s / max(world_steps, 1):14.1f} {100 * s / wall:6.1f}%"
            )
        return lines, out
