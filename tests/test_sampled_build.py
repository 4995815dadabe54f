"""The closed-loop library's loop files are optimized together at the link (issue 21, part
H: ``sim.harness.LOOP_LTO``, ``sim.integrate.LTO_FLAGS``): the model's sizes and calls become
constants inside the loops. That changes no bit: the sampled run (records, minima, first
violation, max |u|, counters) and the continuous streaming run of a library compiled with
link-time optimization equal those of the same sources compiled without it."""

from __future__ import annotations

import ctypes
import dataclasses
from pathlib import Path

import numpy as np
import pytest

from sim import harness, integrate
from sim.sampled import run_sampled
from sim.simulate import Settings, stream_continuous
from tests.deployments import harness_of, preset, sampled

# the bench's run, and one with noise, delay and saturation that leaves its funnel inside a
# step (bisected on the dense output)
CASES = [("paper_tree_global", {"rate": 1000.0}),
         ("paper_undirected_asymmetric", {"rate": 1000.0, "noise": (1e-3, 1e-3), "delay": 1,
                                          "u_max": 50.0, "seed": 3})]


def _same(a, b) -> bool:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return a.shape == b.shape and bool(np.all((a == b) | (np.isnan(a) & np.isnan(b))))


def _library(h: harness.Harness, folder: Path, lto: bool) -> ctypes.CDLL:
    """h's sources compiled into folder, with or without link-time optimization."""
    scn = h.scenario
    manifest = harness._read_manifest(h.source_dir)
    files = harness.library_sources(scn, manifest, h.source_dir)
    folder.mkdir(parents=True)
    for name, data in files.items():
        (folder / name).write_bytes(data)
    sources = [folder / name for name in harness.link_order(manifest, files)]
    out = integrate.build_shared_library(
        sources, folder / "lib.so", include_dirs=(folder,),
        lto=[folder / name for name in harness.LOOP_LTO] if lto else ())
    return ctypes.CDLL(str(out))


@pytest.mark.parametrize(("name", "deployment"), CASES)
def test_link_time_optimization_keeps_every_bit(name: str, deployment: dict,
                                                tmp_path: Path) -> None:
    scn = sampled(preset(name), **deployment)
    h = harness_of(scn, tmp_path / "build")
    runs = {}
    for lto in (False, True):
        lib = _library(h, tmp_path / f"lto-{lto}", lto)
        hl = dataclasses.replace(h, library=lib)
        s = Settings()
        runs[lto] = (run_sampled(hl, scn, scn.deployment, rtol=s.rtol, atol=s.atol,
                                 max_steps=s.max_steps),
                     stream_continuous(hl, s, preset(name)))
    (plain, plain_c), (lto, lto_c) = runs[False], runs[True]
    assert plain.status == lto.status
    assert plain.stats["checked_points"] > 1000
    for field in ("t", "y", "u", "margin"):
        assert _same(getattr(plain, field), getattr(lto, field)), field
    for key, value in plain.stats.items():
        assert _same(value, lto.stats[key]), key
    assert _same(plain_c.t, lto_c.t) and _same(plain_c.y, lto_c.y)
    for key, value in plain_c.stats.items():
        if not isinstance(value, str):
            assert _same(value, lto_c.stats[key]), key
