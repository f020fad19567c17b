"""Episode starts: simulated from a seed, kept in memory, or restored from a bank on disk.

A start is the state of one world after its initial state was made (crumpling, a placed
wrinkle, a flat garment): the simulator's integration state (``NativeBatch.get_state``: qpos,
qvel, plastic strain, warm start, time, mocap poses, equality activity), the vertices the grippers
hold, and the steps it took. Restoring it with ``set_state`` continues bit-identically to
simulating the start again, so a record does not depend on where its start came from.

* :func:`simulate_starts` makes the starts of a config for given seeds (every random choice comes
  from the seed).
* :class:`StartCache`: starts kept in one process (a sweep reuses each seed's start for every
  value and parameter).
* :class:`StartBank`: starts written once to a folder of shards (``jaxcloth starts build``), in the
  spirit of SoftGym's cached initial states, shareable between runs, machines and users. Each
  shard ``shard-NNNNN.npz`` holds ``seeds (n,)``, ``states (n, S)`` float64, ``held (n, 2)`` and
  ``steps (n,)``; its manifest ``shard-NNNNN.json`` (written last: a shard without one is
  unfinished) gives the scene (readable fields and a hash of every physical field of the
  :class:`~envs.scene.SceneConfig` and of the start), the MuJoCo version, the state spec (the
  fields and their sizes), the numerical fingerprint of the machine that simulated the starts
  (:func:`jaxcloth.reproducibility.continuation`: package versions and code paths) and the seeds.
  A bank serves one scene and start: a run whose scene, MuJoCo or start fingerprint differs
  (:func:`~jaxcloth.reproducibility.start_items`: MuJoCo, NumPy and its dispatch, on which a
  simulated start depends, so that this machine would make other starts) is refused before any
  work with an error naming the difference. A shard that cannot be read (truncated, not a zip,
  arrays of the wrong shape) or a manifest that is not JSON is named in a :class:`DamagedBank`
  error when the bank is opened, before any work.
"""

from __future__ import annotations

import collections
import dataclasses
import hashlib
import json
import math
import os
import time
import zipfile
from pathlib import Path

import mujoco
import numpy as np

from envs.config import STARTS
from envs.flatness import FLAT_FOLD_DEFICIT
from envs.initial_states import flat, highly_wrinkled, single_wrinkle
from jaxcloth.reproducibility import continuation, differences, start_items

__all__ = [
    "BankMismatch",
    "DamagedBank",
    "StartBank",
    "StartCache",
    "bank_manifest",
    "build_bank",
    "simulate_starts",
    "wrinkle_draws",
]

#: 2: manifests carry the builder's numerical fingerprint (format 1 banks have none: rebuild them)
BANK_FORMAT = 2
#: the arrays of a shard that a run reads (``held``, the held vertices, is written beside them)
SHARD_ARRAYS = ("seeds", "states", "steps")
#: the cell's fields (name prefixes) that place cameras: no part of a start's physics
CAMERA_CELL_FIELDS = ("stereo_", "xtion_", "top_camera_")
#: SceneConfig fields that change the physics of a start (the rest only change rendering)
PHYSICAL_FIELDS = (
    "garment",
    "resolution",
    "selfcollide",
    "table_contact",
    "plasticity",
    "timestep",
    "iterations",
    "air_drag",
    "garment_pos",
    "garment_yaw",
    "cell",
)


def wrinkle_draws(config, seeds, scene):
    """Per-seed repeats of the single-wrinkle start: the nominal wrinkle with its crest moved up
    to ±2 cm, its height and width scaled by 0.85–1.15 and its angle turned by up to ±2°, as
    repeated placements by hand would differ (seed 0 of the jitter stream is not special).

    Returns ``(angle (n,) rad, height (n,) m, width (n,) m, centre (n, 2) m)``."""
    a0, h0, w0 = config.wrinkle
    centre = scene.flat_positions[:, :2].mean(0)
    out = []
    for s in seeds:
        rng = np.random.default_rng([int(s), 7])
        if config.wrinkle_jitter:
            out.append(
                (
                    a0 + math.radians(rng.uniform(-2, 2)),
                    h0 * rng.uniform(0.85, 1.15),
                    w0 * rng.uniform(0.85, 1.15),
                    centre + rng.uniform(-0.02, 0.02, 2),
                )
            )
        else:
            out.append((a0, h0, w0, centre))
    a, h, w, c = zip(*out)
    return np.array(a), np.array(h), np.array(w), np.array(c)


def simulate_starts(config, sim, slots, seeds) -> None:
    """Make the initial states of the worlds ``slots`` (n,) for the episodes ``seeds`` (n,)."""
    if callable(config.start):
        config.start(sim, np.asarray(seeds), slots)
    elif config.start == "crumpled":
        highly_wrinkled(sim, seeds=seeds, ids=slots)
    elif config.start == "wrinkled":
        highly_wrinkled(sim, seeds=seeds, ids=slots, max_fold=FLAT_FOLD_DEFICIT)
    elif config.start == "single_wrinkle":
        a, h, w, c = wrinkle_draws(config, seeds, sim.scene)
        single_wrinkle(sim, a, h, w, ids=slots, center=c)
    elif config.start == "flat":
        flat(sim, slots)
    else:
        raise ValueError(f"start must be one of {', '.join(STARTS)}, got {config.start!r}")


class StartCache:
    """Starts kept in one process: ``(config.start_key(), seed)`` → ``(state (S,), steps)``.

    A sweep passes one cache to the :func:`~envs.episode.run_episodes` call of every parameter, so
    each seed's crumpled start is simulated once for the whole sweep. A state is ``S`` float64
    numbers (``sim.state_size``: tens of kB for a 25 × 25 towel)."""

    def __init__(self):
        self._states: dict[tuple, tuple[np.ndarray, int]] = {}

    def __len__(self) -> int:
        return len(self._states)

    def get(self, config, seed: int) -> tuple[np.ndarray, int] | None:
        return self._states.get((config.start_key(), int(seed)))

    def put(self, config, seed: int, state: np.ndarray, steps: int) -> None:
        self._states[(config.start_key(), int(seed))] = (np.array(state, copy=True), int(steps))

    def drop(self, config, seed: int) -> None:
        self._states.pop((config.start_key(), int(seed)), None)


class BankMismatch(ValueError):
    """A bank of starts built for another scene, start, MuJoCo or numerical fingerprint than the
    run's."""


class DamagedBank(ValueError):
    """A bank of starts with a shard or manifest that cannot be read (the message names it)."""


def bank_manifest(config, sim) -> dict:
    """The manifest fields a start of ``config`` in ``sim`` depends on (without its seeds)."""
    scene = config.scene_config()
    physical = {f: getattr(scene, f) for f in PHYSICAL_FIELDS}
    physical["cell"] = {  # the cameras' placement does not touch the physics
        f.name: getattr(scene.cell, f.name)
        for f in dataclasses.fields(scene.cell)
        if not f.name.startswith(CAMERA_CELL_FIELDS)
    }
    start = {"start": config.start_name}
    if config.start == "single_wrinkle":
        start |= {
            "wrinkle": [float(x) for x in config.wrinkle],
            "wrinkle_jitter": bool(config.wrinkle_jitter),
        }
    text = json.dumps({"scene": physical, "start": start}, sort_keys=True, default=repr)
    return {
        "format": BANK_FORMAT,
        "scene": {
            "garment": scene.garment,
            "resolution": scene.resolution,
            "table_contact": scene.table_contact,
            "selfcollide": scene.selfcollide,
            **start,
        },
        "scene_hash": hashlib.sha256(text.encode()).hexdigest(),
        "mujoco": mujoco.__version__,
        "state_spec": {"fields": list(sim.state_fields), "sizes": [int(s) for s in sim.state_sizes]},
        "state_size": int(sim.state_size),
        "fingerprint": continuation(),
    }


def _mismatch(want: dict, have: dict, where: str) -> str | None:
    """A one-line description of how the manifest ``have`` differs from ``want``, or None."""
    for k in want["scene"]:
        if have["scene"].get(k) != want["scene"][k]:
            return (
                f"the bank of starts {where} was built for {k} {have['scene'].get(k)!r}, "
                f"this run has {k} {want['scene'][k]!r}"
            )
    if have.get("scene_hash") != want["scene_hash"]:
        return f"the bank of starts {where} was built for another scene configuration (its physics differ)"
    if have.get("mujoco") != want["mujoco"]:
        return (
            f"the bank of starts {where} was built with MuJoCo {have.get('mujoco')}, this is {want['mujoco']}"
        )
    if have.get("state_spec") != want["state_spec"] or have.get("state_size") != want["state_size"]:
        return f"the bank of starts {where} holds another state layout ({have.get('state_spec')})"
    if have.get("format", 1) < 2 or "fingerprint" not in have:
        return (
            f"the bank of starts {where} has no numerical fingerprint (format {have.get('format', 1)}): "
            "rebuild it with this version (jaxcloth starts build)"
        )
    diff = differences(start_items(have["fingerprint"]), start_items(want["fingerprint"]))
    if diff:
        return (
            f"the bank of starts {where} was simulated with another numerical fingerprint, so its "
            f"starts are not the ones this machine makes: {'; '.join(diff[:3])} (builder -> here)"
        )
    return None


class StartBank:
    """A folder of start shards (module docstring), read lazily (a few shards in memory).

    Args:
      path: the bank's folder.
      cache_shards: shards kept in memory at once.

    Raises:
      FileNotFoundError: no such folder, or no finished shard in it.
    """

    def __init__(self, path: str | os.PathLike, *, cache_shards: int = 4):
        self.path = Path(path)
        if not self.path.is_dir():
            raise FileNotFoundError(f"no bank of starts at {self.path}")
        self.manifests: dict[str, dict] = {}
        self._where: dict[int, tuple[str, int]] = {}  # seed -> (shard, row)
        for mf in sorted(self.path.glob("shard-*.json")):
            name = mf.stem
            if not (self.path / f"{name}.npz").exists():
                continue
            man = _read_manifest(mf)
            _check_shard(self.path / f"{name}.npz", man)
            self.manifests[name] = man
            for row, seed in enumerate(man["seeds"]):
                self._where.setdefault(int(seed), (name, row))
        if not self.manifests:
            raise FileNotFoundError(
                f"{self.path} holds no finished shard of starts (shard-*.npz with its .json)"
            )
        self._cache: collections.OrderedDict = collections.OrderedDict()
        self._cache_shards = cache_shards

    def __len__(self) -> int:
        return len(self._where)

    def __contains__(self, seed) -> bool:
        return int(seed) in self._where

    @property
    def seeds(self) -> list[int]:
        return sorted(self._where)

    @property
    def manifest(self) -> dict:
        """The first shard's manifest (all shards of a bank share everything but their seeds)."""
        return next(iter(self.manifests.values()))

    def check(self, config, sim) -> None:
        """Raise :class:`BankMismatch` (naming the difference) unless every shard was built for
        ``config``'s scene and start with this MuJoCo and state layout."""
        if callable(config.start):
            raise BankMismatch(f"a bank of starts cannot serve a callable start ({config.start_name})")
        want = bank_manifest(config, sim)
        for name, man in self.manifests.items():
            why = _mismatch(want, man, f"{self.path} ({name})")
            if why:
                raise BankMismatch(why)

    def shard(self, name: str) -> dict[str, np.ndarray]:
        """The arrays of one shard (loaded once, kept among the ``cache_shards`` last used).
        Raises :class:`DamagedBank` if its data fails the zip's checksums."""
        if name not in self._cache:
            path = self.path / f"{name}.npz"
            try:
                with np.load(path) as z:
                    self._cache[name] = {k: z[k] for k in SHARD_ARRAYS}
            except (zipfile.BadZipFile, ValueError, OSError, EOFError) as e:
                raise DamagedBank(f"{_damaged(path)} ({e})") from None
            while len(self._cache) > self._cache_shards:
                self._cache.popitem(last=False)
        self._cache.move_to_end(name)
        return self._cache[name]

    def locate(self, seed: int) -> tuple[str, int] | None:
        """``(shard, row)`` of a seed's start, or None if the bank lacks it."""
        return self._where.get(int(seed))

    def start(self, seed: int) -> tuple[np.ndarray, int] | None:
        """``(state (S,), steps)`` of a seed's start, or None if the bank lacks it (a run's config
        must have passed :meth:`check`)."""
        loc = self.locate(seed)
        if loc is None:
            return None
        arrays = self.shard(loc[0])
        return arrays["states"][loc[1]], int(arrays["steps"][loc[1]])


def _damaged(path: Path) -> str:
    return (
        f"the bank of starts {path.parent} has a damaged shard {path.name}: delete {path.stem}.npz and "
        f"{path.stem}.json and run the same 'jaxcloth starts build' again to remake its seeds"
    )


def _read_manifest(path: Path) -> dict:
    """A shard's manifest, or :class:`DamagedBank` naming it."""
    try:
        man = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError, OSError) as e:
        raise DamagedBank(f"{_damaged(path.with_suffix('.npz'))} (its manifest is not JSON: {e})") from None
    need = ("scene", "scene_hash", "seeds", "state_size")
    lacks = [k for k in need if k not in man] if isinstance(man, dict) else list(need)
    if lacks or not isinstance(man["seeds"], list):
        what = f"lacks {', '.join(lacks)}" if lacks else "has no seed list"
        raise DamagedBank(f"{_damaged(path.with_suffix('.npz'))} (its manifest {what})")
    return man


def _check_shard(path: Path, man: dict) -> None:
    """Check that the shard ``path`` is a whole ``.npz`` whose arrays have the shapes its manifest
    says (their headers only: opening a bank reads no state), else :class:`DamagedBank`."""
    n = len(man["seeds"])
    want = {"seeds": (n,), "states": (n, int(man["state_size"])), "steps": (n,)}
    try:
        with zipfile.ZipFile(path) as z:
            names = set(z.namelist())
            for key, shape in want.items():
                if f"{key}.npy" not in names:
                    raise ValueError(f"no {key} array")
                with z.open(f"{key}.npy") as f:
                    major, _ = np.lib.format.read_magic(f)
                    fmt = np.lib.format
                    read = fmt.read_array_header_1_0 if major == 1 else fmt.read_array_header_2_0
                    got, _, _ = read(f)
                if tuple(got) != shape:
                    raise ValueError(f"{key} has shape {tuple(got)}, the manifest says {shape}")
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as e:
        raise DamagedBank(f"{_damaged(path)} ({e})") from None


def _write_shard(path: Path, index: int, manifest: dict, seeds, states, steps) -> None:
    """Write shard ``index`` atomically: arrays first, then its manifest (which marks it done)."""
    name = f"shard-{index:05d}"
    tmp = path / f".{name}.npz.tmp"
    with tmp.open("wb") as f:
        np.savez(
            f,
            seeds=np.asarray(seeds, np.int64),
            states=np.asarray(states, np.float64),
            steps=np.asarray(steps, np.int64),
            held=np.asarray(states, np.float64)[:, -2:].astype(np.int64),
        )
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path / f"{name}.npz")
    man = dict(manifest, seeds=[int(s) for s in seeds], created=time.strftime("%Y-%m-%dT%H:%M:%S"))
    tmp = path / f".{name}.json.tmp"
    tmp.write_text(json.dumps(man, indent=1))
    os.replace(tmp, path / f"{name}.json")


def build_bank(
    config,
    seeds,
    out: str | os.PathLike,
    *,
    batch: int = 16,
    threads: int | None = None,
    progress: bool = True,
) -> StartBank:
    """Simulate the starts of ``config`` for ``seeds`` and write them to the bank ``out``.

    The starts are made ``batch`` worlds at a time, each batch written as one shard when it is
    done: an interrupted build loses at most the batch under way, and the same call again makes
    only the seeds the bank lacks (it resumes). A bank serves one scene and start: adding to a
    bank built for another is refused (:class:`BankMismatch`) before any work. A start that goes
    unstable is not written (a run simulates that seed, and its record says so).

    Returns the :class:`StartBank`.
    """
    from tqdm.auto import tqdm

    from envs.batch import make_simulator
    from envs.results import folder_lock
    from envs.scene import build_scene

    if callable(config.start):
        raise BankMismatch(f"a bank of starts cannot hold a callable start ({config.start_name})")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    seeds = [int(s) for s in dict.fromkeys(int(s) for s in seeds)]
    with folder_lock(out, "a bank build"):
        have = StartBank(out) if any(out.glob("shard-*.json")) else None
        todo = [s for s in seeds if have is None or s not in have]
        n = max(1, min(batch, len(todo)))
        sim = make_simulator(build_scene(config.scene_config()), n, nthread=threads)
        if have is not None:
            have.check(config, sim)
        manifest = bank_manifest(config, sim)
        index = 1 + max((int(p.stem.split("-")[1]) for p in out.glob("shard-*.json")), default=-1)
        bar = tqdm(total=len(todo), desc=f"starts {config.garment}/{config.start_name}", disable=not progress)
        try:
            for c in range(0, len(todo), n):
                chunk = todo[c : c + n]
                ids = np.arange(len(chunk))
                sim.reset(ids)
                simulate_starts(config, sim, ids, chunk)
                ok = ~sim.failed[ids]
                if ok.any():
                    _write_shard(
                        out,
                        index,
                        manifest,
                        np.asarray(chunk)[ok],
                        sim.get_state(ids[ok]),
                        sim.steps[ids[ok]],
                    )
                    index += 1
                bar.update(len(chunk))
        finally:
            bar.close()
    return StartBank(out)
