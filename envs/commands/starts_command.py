"""``jaxcloth starts build``: banks of episode starts, simulated once and shared."""

from __future__ import annotations

import argparse

from envs.commands.episode_options import SCENE, add_episode_options
from envs.config import EpisodeConfig
from envs.starts import build_bank
from jaxcloth.cli.options import COUNT, Command, Parser, examples

__all__ = ["STARTS"]


def _build(p) -> None:
    actions = p.add_subparsers(dest="action", required=True, parser_class=Parser)
    b = actions.add_parser(
        "build",
        help="simulate starts and write them to a bank (resumes)",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=examples(
            "jaxcloth starts build --garment towel --count 8 --seed 4242 --out banks/towel",
            "jaxcloth starts build --garment tshirt --count 500 --batch 16 --out banks/tshirt",
        ),
    )
    add_episode_options(
        b, (*SCENE, "seed", "batch", "threads", "out"), seed=dict(help="first seed"),
        batch=dict(help="worlds simulated together; one shard each"),
        out=dict(default=None, required=True, metavar="BANK", help="the bank's folder"),
    )  # fmt: skip
    b.add_argument("--count", type=COUNT, required=True, help="starts (seeds S .. S + count - 1)")


def _run(args) -> int:
    config = EpisodeConfig(
        garment=args.garment, start=args.start, resolution=args.resolution, table_contact=args.table_contact
    )
    bank = build_bank(
        config, range(args.seed, args.seed + args.count), args.out, batch=args.batch, threads=args.threads
    )
    man = bank.manifest
    print(
        f"{len(bank)} {args.start} {args.garment} starts (seeds {min(bank.seeds)}-{max(bank.seeds)}, "
        f"{len(bank.manifests)} shards, MuJoCo {man['mujoco']}) -> {args.out}"
    )
    return 0


STARTS = Command(
    "starts",
    "banks of episode starts, simulated once and shared",
    _build,
    _run,
    (
        "jaxcloth starts build --garment towel --count 1000 --seed 0 --out banks/towel",
        "jaxcloth starts build --garment shorts --start crumpled --count 64 --out banks/shorts",
    ),
)
