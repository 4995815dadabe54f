"""edgeform from Python, as in a notebook: load a preset, design a formation of your own,
check it, simulate it in continuous time and as firmware runs it, find the sample rate it
needs, and look at the results. Run with `python examples/quickstart.py [OUT]` (OUT: where
the results go; default: the project's results/)."""

# %% setup
import sys
from pathlib import Path

import numpy as np

from sim import api

root = Path(__file__).resolve().parents[1]
out = Path(sys.argv[1]) if len(sys.argv) > 1 else None

# %% a preset, checked as `python -m codegen --check` does
scn = api.load(root / "scenarios" / "paper_tree_global.toml")
report = api.check(scn)
print(report.text)

# %% a formation of your own: a square of four robots on a directed cycle, built in code
square = api.from_dict({
    "name": "square_cycle",
    "system": {"agents": 4, "order": 2, "dim": 2},
    "graph": {"directed": True, "edges": [[2, 1], [3, 2], [4, 3], [1, 4]]},
    "formation": {"positions": [[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]]},
    "performance": {"function": "sqrt", "delta_lower": 1.0, "delta_upper": 1.0,
                    "beta0": 1.0, "beta_inf": 0.1, "decay": 1.0},
    "control": {"gains": [2.0, 5.0], "adaptation": 1.0},
    "model": {"regressor": "friction", "theta": [0.25, 0.25]},
    "initial": {"positions": [[1.5, 0.2], [0.1, 1.4], [-1.2, -0.3], [0.2, -1.1]]},
    "simulation": {"duration": 8.0},
})
# change it: a validated copy (a bad value raises ScenarioError naming the field)
square = square.replace(gains=(3.0, 6.0))

# %% continuous time
result = api.simulate(square)
print("continuous:", result.outcome, "min normalized margin",
      round(result.summary["min_normalized_margin"], 4))
for check in result.checks:
    print(f"  {'ok  ' if check.passed else 'FAIL'} {check.name}: {check.detail}")

# %% as the firmware runs it: 100 Hz, float32, 1 cm / 1 cm/s noise, one sample late
sampled = api.simulate(square, rate=100.0, real="float", noise=(0.01, 0.01), delay=1)
print("100 Hz float, noisy, late:", sampled.outcome, sampled.summary["first_violation"])

# %% the sample rate it needs
search = api.find_rate(square, real="float", noise=(0.01, 0.01), delay=1)
print(f"minimum safe rate {search.min_rate_hz:.4g} Hz (bracket {search.bracket})")

# %% the time series, for your own plots
at_rate = api.simulate(square, rate=2 * search.min_rate_hz, real="float",
                       noise=(0.01, 0.01), delay=1)
series = at_rate.series()
worst = np.min(series.normalized)
print(f"at {2 * search.min_rate_hz:.4g} Hz: {at_rate.outcome}, {len(series.t)} samples, "
      f"smallest normalized margin {worst:.3f}, peak |u| {np.max(np.abs(series.u)):.3g}")

# %% the report and figures, as `python -m sim` writes them
folder = api.save(at_rate, out)
print("wrote", folder, sorted(p.name for p in folder.iterdir()))
