"""The ``photosoil`` command line. Each subcommand lives in its own module and registers here."""
from __future__ import annotations

import argparse
import importlib
import os
import sys

# Small dense solves (bundle blocks, surface fits) run many times per second; BLAS thread pools
# only oversubscribe the two cores that our own process pools already use. Set before numpy loads.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

# module path → it must define add_parser(subparsers) and set args.func
SUBCOMMANDS = (
    "photosoil_lab.cmd_demo",
    "photosoil_lab.cmd_calibrate",
    "photosoil_lab.cmd_reconstruct",
    "photosoil_lab.cmd_strain",
    "photosoil_lab.cmd_devices",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="photosoil", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    for name in SUBCOMMANDS:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:
                continue  # subcommand not built yet
            raise
        module.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from photosoil_lab.config import ConfigError

    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ConfigError as exc:
        print(f"photosoil: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("photosoil: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
