"""The one place that builds a simulated rig from ``tests/fakes`` (for ``photosoil demo``).

Nothing else in the product imports the simulation.
"""
from __future__ import annotations

from pathlib import Path


def simulated_world(world_toml: str | Path | None = None, targets_toml: str | Path | None = None,
                    clock=None):
    try:
        from tests.fakes.world import load_world
    except ImportError as exc:   # installed without the tests package
        raise SystemExit("photosoil demo needs the simulated world (tests/fakes): run it from a "
                         f"source checkout ({exc})") from exc
    return load_world(world_toml, targets_toml, clock=clock)
