"""Helpers of the sampled-loop tests: a preset by name, its compiled harness (fresh C in a
build folder of the test's own), and the preset with a [deployment]."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from codegen import export
from codegen.scenario import Deployment, Scenario, load
from sim.harness import Harness, build

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"


def preset(name: str) -> Scenario:
    """scenarios/<name>.toml."""
    return load(SCENARIOS / f"{name}.toml")


def harness_of(scn: Scenario, build_root: Path, real: str = "double") -> Harness:
    """scn's closed-loop library, exported fresh into build_root (no generated/)."""
    return build(scn, build_root / "no-generated", build_root, export.ExportOptions(real=real))


def sampled(scn: Scenario, **deployment) -> Scenario:
    """scn deployed with these [deployment] settings (noise 0 unless given)."""
    deployment.setdefault("noise", (0.0,) * scn.order)
    return dataclasses.replace(scn, deployment=Deployment(**deployment))
