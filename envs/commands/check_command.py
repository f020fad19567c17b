"""``jaxcloth check``: reproduce the golden records on this machine (:mod:`envs.golden`)."""

from __future__ import annotations

from pathlib import Path

from envs import golden
from jaxcloth.cli.options import Command, int_at_least
from jaxcloth.reproducibility import fingerprint

__all__ = ["CHECK"]


def _build(p) -> None:
    p.add_argument("--golden", default=None,
                   help="the golden records (default: the package's, envs/golden_records.json)")  # fmt: skip
    p.add_argument("--data", default=None, help="the shared real data folder: checks real_frames too")
    p.add_argument("--cases", default=None, help="comma-separated subset of the cases")
    p.add_argument("--write", default=None, metavar="FILE",
                   help="write this machine's records as golden to FILE")  # fmt: skip
    p.add_argument("--workers", type=int_at_least(1, 64), default=2,
                   help="processes running the cases at once (default 2: both cores of 2)")  # fmt: skip


def _run(args) -> int:
    """Reproduce the golden records here; 0 when every record agrees, 1 when one differs."""
    cases = [c.strip() for c in args.cases.split(",") if c.strip()] if args.cases else list(golden.CASES)
    unknown = sorted(set(cases) - set(golden.CASES))
    if unknown:
        raise ValueError(f"--cases: unknown {unknown}; the cases are {', '.join(golden.CASES)}")
    data = Path(args.data) if args.data else None
    if data is not None and not data.is_dir():
        raise FileNotFoundError(f"--data {data}: no such folder (the shared real data, shared/data/real)")
    args.golden = args.golden or str(golden.GOLDEN_PATH)
    want = None if args.write else golden.load(args.golden)
    if want is not None:
        cases = [c for c in cases if c in want["records"]]
    fp = fingerprint()
    print(f"jaxcloth check: {fp['cpu']} ({', '.join(fp['cpu_flags'])}); XLA {fp['xla_isa']}, "
          f"NumPy {fp['numpy_dispatch']}, torch {fp['torch_capability']}, "
          f"OpenBLAS {fp['openblas_core']}")  # fmt: skip
    late = [f"{k} ({how})" for k, (_, how) in fp["pins"].items() if how.startswith("not pinned")]
    if late:
        print(f"note: {'; '.join(late)}: import jaxcloth first")
    have = golden.make_golden(cases, data=data, workers=args.workers)
    if args.write:
        golden.write(have, args.write)
        print(f"golden records of {', '.join(have['records'])} -> {args.write}")
        return 0
    if "real_frames" in want["records"] and "real_frames" not in have["records"]:
        print("note: real_frames not checked (give --data shared/data/real)")
    lines = golden.compare(want, have)
    n = sum(len(v) for k, v in want["records"].items() if k in have["records"])
    if lines:
        for line in lines:
            print(f"DIFFERS {line}")
        fp_diff = golden.fingerprint_differences(want, have)
        print(f"jaxcloth check: {len(lines)} of {n} records differ from {args.golden}"
              + (f" (this process differs in: {'; '.join(fp_diff)})" if fp_diff else ""))  # fmt: skip
        return 1
    print(f"jaxcloth check: all {n} records of {', '.join(have['records'])} agree with {args.golden}")
    return 0


CHECK = Command(
    "check",
    "reproduce the golden records on this machine",
    _build,
    _run,
    (
        "jaxcloth check",
        "jaxcloth check --data ../shared/data/real",
        "jaxcloth check --cases flatten_ideal,grasp",
    ),
)
