"""The results of runs in an output folder: records written as episodes end, read back by key.

:class:`ResultStore` owns a folder (``OUT``) for as long as it is open:

* an exclusive lock (``OUT/.lock``): a second run on the same folder, which would redo the first
  one's unfinished episodes, is refused;
* ``OUT/episodes.jsonl``: one JSON line per finished episode of every task, appended and synced
  the moment it ends (an interrupted run loses only what was under way); a line that is not a
  JSON record (torn by a kill, damaged by hand) is moved to ``OUT/episodes.jsonl.torn`` with a
  :class:`TornRecords` warning naming its line when the folder is opened, so its episode runs
  again and nothing is lost;
* ``OUT/<task>.csv`` (``episodes.csv`` for flattening, ``grasping.csv`` for grasp trials): the
  same records as CSV rows with every field of the task's schema (lists as JSON); a record field
  outside the schema is an error, never silently dropped; a CSV whose header is not the schema
  (written by another version) is rewritten from the JSON lines;
* resume and filtering: a record belongs to a run when every field of the run's key (its task's
  config, :meth:`~envs.config.EpisodeConfig.key`) matches; the job it answers is its seed and, in
  a sweep, its swept value (:func:`job_key`); :meth:`ResultStore.records` streams the matching
  records from disk (nothing is held in memory), :meth:`ResultStore.done` gives their jobs.
"""

from __future__ import annotations

import contextlib
import csv
import fcntl
import json
import os
import warnings
from collections.abc import Iterable, Iterator
from pathlib import Path

from jaxcloth.errors import OutputBusy

__all__ = [
    "ResultStore",
    "Records",
    "FolderBusy",
    "TornRecords",
    "folder_lock",
    "job_key",
    "read_records",
    "matches",
]

JSONL = "episodes.jsonl"
#: where lines of ``episodes.jsonl`` that are not records are moved (appended, as they were)
TORN = "episodes.jsonl.torn"


class TornRecords(UserWarning):
    """Lines of a results file that were not JSON records were moved aside (the message names
    them); their episodes run again."""


class FolderBusy(OutputBusy):
    """Another process holds the output folder's lock."""


@contextlib.contextmanager
def folder_lock(folder: Path, what: str = "a run"):
    """Hold the exclusive lock on ``folder`` (``folder/.lock``) or raise :class:`FolderBusy` at
    once if another process holds it. The lock goes with the process, so a killed run frees it."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    f = (folder / ".lock").open("w")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.close()
        raise FolderBusy(f"another run is writing to {folder}; wait for it or use another folder") from None
    try:
        yield
    finally:
        f.close()


def read_records(path: str | os.PathLike) -> list[dict]:
    """All records of a JSONL results file (empty if it does not exist); a torn line (an
    interrupted write) is skipped."""
    return list(_iter_jsonl(Path(path)))


def _iter_jsonl(path: Path) -> Iterator[dict]:
    if not path.exists():
        return
    with path.open() as f:
        for line in f:
            line = line.strip()
            if not line:
                continue
            try:
                yield json.loads(line)
            except json.JSONDecodeError:
                continue


def matches(record: dict, key: dict) -> bool:
    """Whether every field of ``key`` has its value in ``record``."""
    return all(record.get(k) == v for k, v in key.items())


def job_key(record: dict) -> tuple:
    """The job a record answers: ``(seed, swept value or None)``."""
    v = record.get("sweep_value")
    return (int(record["seed"]), tuple(v) if isinstance(v, list) else v)


class ResultStore:
    """The records of one output folder (module docstring). Use it as a context manager, or call
    :meth:`close`; opening it takes the folder's lock.

    Args:
      out_dir: the folder (made if missing).
    """

    def __init__(self, out_dir: str | os.PathLike):
        self.out_dir = Path(out_dir)
        if self.out_dir.exists() and not self.out_dir.is_dir():
            raise NotADirectoryError(f"the output folder {self.out_dir} is a file")
        self.jsonl = self.out_dir / JSONL
        if self.jsonl.exists() and not self.jsonl.is_file():
            raise IsADirectoryError(f"{self.jsonl} is not a file: the results folder is damaged")
        self._stack = contextlib.ExitStack()
        self._stack.enter_context(folder_lock(self.out_dir))
        try:
            self._move_torn_lines()
        except BaseException:
            self._stack.close()  # a store that failed to open holds no lock
            raise
        self._csv_checked: set[str] = set()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self) -> None:
        """Release the folder's lock."""
        self._stack.close()

    def _move_torn_lines(self) -> None:
        """Move every line of the JSON lines that is not a JSON object (a write torn by a kill,
        a line damaged by hand) to :data:`TORN`, warn naming the lines, and end a whole last
        line that lost only its newline. The file is rewritten atomically."""
        if not self.jsonl.exists():
            return
        data = self.jsonl.read_bytes()
        lines = data.split(b"\n")
        if lines and lines[-1] == b"":
            lines.pop()
        keep, torn = [], []
        for number, line in enumerate(lines, 1):
            if not line.strip():
                continue
            try:
                ok = isinstance(json.loads(line), dict)
            except (json.JSONDecodeError, UnicodeDecodeError):
                ok = False
            (keep if ok else torn).append((number, line))
        if not torn:
            if data and not data.endswith(b"\n"):
                with self.jsonl.open("ab") as f:
                    f.write(b"\n")
            return
        aside = self.out_dir / TORN
        with aside.open("ab") as f:
            f.write(b"".join(line + b"\n" for _, line in torn))
            f.flush()
            os.fsync(f.fileno())
        tmp = self.jsonl.with_name(f".{JSONL}.tmp")
        with tmp.open("wb") as f:
            f.write(b"".join(line + b"\n" for _, line in keep))
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.jsonl)
        numbers = ", ".join(str(n) for n, _ in torn[:10]) + (" ..." if len(torn) > 10 else "")
        warnings.warn(
            f"{self.jsonl}: {len(torn)} line(s) not a JSON record (line {numbers}) moved to {aside}; "
            "their episodes run again",
            TornRecords,
            stacklevel=3,
        )

    # ------------------------------------------------------------------ writing
    def write(self, record: dict, schema: tuple[str, ...], csv_name: str = "episodes.csv") -> None:
        """Append ``record`` to the JSON lines (synced) and as a row of ``schema`` to the CSV."""
        extra = set(record) - set(schema)
        if extra:
            raise ValueError(f"record fields {sorted(extra)} are not in the task's schema {csv_name}")
        with self.jsonl.open("a") as f:
            f.write(json.dumps(record) + "\n")
            f.flush()
            os.fsync(f.fileno())
        path = self.out_dir / csv_name
        if csv_name not in self._csv_checked:
            self._check_csv(path, schema, record)
            self._csv_checked.add(csv_name)
        new = not path.exists()
        with path.open("a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(schema))
            if new:
                w.writeheader()
            w.writerow(_csv_row(record))

    def _check_csv(self, path: Path, schema, record) -> None:
        """Rewrite the CSV from the JSON lines if its header is not ``schema``."""
        if not path.exists():
            return
        with path.open(newline="") as f:
            header = next(csv.reader(f), None)
        if header == list(schema):
            return
        task = record.get("task")
        tmp = path.with_suffix(".csv.tmp")
        with tmp.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(schema), extrasaction="ignore")
            w.writeheader()
            for r in _iter_jsonl(self.jsonl):
                if r.get("task") == task and set(r) <= set(schema):
                    w.writerow(_csv_row(r))
        os.replace(tmp, path)

    # ------------------------------------------------------------------ reading
    def records(self, key: dict | None = None, jobs: Iterable[tuple] | None = None) -> Iterator[dict]:
        """Stream the records that match ``key`` (all if None) and, if given, answer one of
        ``jobs`` (``(seed, value)`` pairs; the first record of a job only)."""
        want = None if jobs is None else set(jobs)
        seen = set()
        for r in _iter_jsonl(self.jsonl):
            if key is not None and not matches(r, key):
                continue
            if want is not None:
                j = job_key(r)
                if j not in want or j in seen:
                    continue
                seen.add(j)
            yield r

    def done(self, key: dict) -> set[tuple]:
        """The jobs (``(seed, value)``) that have a record matching ``key``."""
        return {job_key(r) for r in self.records(key)}


def _csv_row(record: dict) -> dict:
    return {k: (json.dumps(v) if isinstance(v, (list, dict)) else v) for k, v in record.items()}


class Records:
    """The records of a run's jobs, in job order (a sequence; see :func:`envs.episode.run_episodes`).

    With an output folder they are read from its JSON lines when asked for: one pass indexes the
    byte offset of each job's first record, and iterating reads them one at a time in job order,
    so a run of any size keeps none in memory (``list(records)`` does, of course). Without a
    folder they are the records the run made. ``ran`` is the number of episodes this call ran
    (the others were already in the folder)."""

    def __init__(
        self,
        jobs: list[tuple],
        *,
        key: dict | None = None,
        path: Path | None = None,
        made: dict | None = None,
        ran: int = 0,
    ):
        self._jobs = jobs
        self._key = key
        self._path = path
        self._made = made
        self.ran = ran

    def _offsets(self) -> list[int]:
        """Byte offsets of the jobs' records in the JSON lines, in job order (jobs without one
        left out)."""
        want = set(self._jobs)
        at: dict = {}
        path = self._path / JSONL
        if path.exists():
            with path.open("rb") as f:
                pos = 0
                for line in f:
                    here, pos = pos, pos + len(line)
                    try:
                        r = json.loads(line)
                    except json.JSONDecodeError:
                        continue
                    if matches(r, self._key):
                        j = job_key(r)
                        if j in want and j not in at:
                            at[j] = here
        return [at[j] for j in self._jobs if j in at]

    def _read(self, offsets):
        with (self._path / JSONL).open("rb") as f:
            for off in offsets:
                f.seek(off)
                yield json.loads(f.readline())

    def __iter__(self):
        if self._made is not None:
            return iter([self._made[j] for j in self._jobs if j in self._made])
        return self._read(self._offsets())

    def __len__(self) -> int:
        if self._made is not None:
            return sum(j in self._made for j in self._jobs)
        return len(self._offsets())

    def __getitem__(self, i):
        if self._made is not None:
            return [self._made[j] for j in self._jobs if j in self._made][i]
        offsets = self._offsets()[i]
        if isinstance(i, slice):
            return list(self._read(offsets))
        return next(self._read([offsets]))

    def __eq__(self, other):
        return list(self) == list(other)

    def __repr__(self) -> str:
        return f"Records({len(self)} records, {self.ran} run now)"
