"""The simulated plant's extras (``[plant]``): what the simulation injects and the controller
never sees, handed to sim/csrc/loop.c as run-time data (one compiled library serves runs with
and without them; the generated controller C never changes).

The disturbance on agent i, axis a is bias + amplitude sin(2 pi f t) + n(t), where the
band-limited noise n is a sum of :data:`NOISE_COMPONENTS` sinusoids at evenly spaced
frequencies on (0, bandwidth] with seeded random phases and equal weights
noise sqrt(2 / K): its variance over time is noise^2, its spectrum flat on the band, and it is
bounded by noise sqrt(2 K). The actuator lag (sampled runs) is solved exactly between samples
in the C (the held u is constant there).
"""

from __future__ import annotations

import ctypes
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from codegen.errors import ScenarioError
from codegen.scenario import Scenario

NOISE_COMPONENTS = 32  # sinusoids of the band-limited noise: a flat band, cheap per RHS call


class _Disturbance(ctypes.Structure):
    """ef_disturbance of loop.h."""

    _fields_ = [("bias", ctypes.c_void_p), ("amplitude", ctypes.c_void_p),
                ("frequency", ctypes.c_double), ("components", ctypes.c_int),
                ("noise_frequency", ctypes.c_void_p), ("weight", ctypes.c_void_p),
                ("phase", ctypes.c_void_p)]


@dataclass(frozen=True, eq=False)
class Disturbance:
    """One scenario's disturbance, as numbers (:meth:`values`) and as the C struct; the
    arrays are kept here so the struct's pointers stay valid while this object lives."""

    bias: NDArray[np.float64]  # (N, d)
    amplitude: NDArray[np.float64]  # (N, d)
    frequency: float
    noise_frequency: NDArray[np.float64]  # (K,)
    weight: NDArray[np.float64]  # (K,)
    phase: NDArray[np.float64]  # (N, d, K)
    struct: _Disturbance

    def pointer(self) -> ctypes.c_void_p:
        """The address of the ef_disturbance struct, for ef_context and the loop's options."""
        return ctypes.c_void_p(ctypes.addressof(self.struct))

    def values(self, t: NDArray[np.float64]) -> NDArray[np.float64]:
        """The disturbance at times t: (len(t), N, d), the formula loop.c evaluates."""
        t = np.asarray(t, dtype=float)[:, None, None]
        out = self.bias + self.amplitude * np.sin(2 * np.pi * self.frequency * t)
        for k in range(len(self.weight)):
            out = out + self.weight[k] * np.sin(2 * np.pi * self.noise_frequency[k] * t
                                                + self.phase[..., k])
        return out


def _c(a: NDArray[np.float64]) -> ctypes.c_void_p:
    return ctypes.c_void_p(a.ctypes.data) if a.size else ctypes.c_void_p(None)


def disturbance(scn: Scenario) -> Disturbance | None:
    """The scenario's plant disturbance, or None when it has none."""
    p = scn.plant
    if p is None or not (any(any(r) for r in p.bias) or any(any(r) for r in p.amplitude)
                         or p.noise > 0):
        return None
    k = NOISE_COMPONENTS if p.noise > 0 else 0
    rng = np.random.default_rng(p.seed)
    bias = np.ascontiguousarray(p.bias, dtype=float)
    amplitude = np.ascontiguousarray(p.amplitude, dtype=float)
    frequencies = np.ascontiguousarray(p.bandwidth * (np.arange(k) + 0.5) / k)
    weight = np.full(k, p.noise * np.sqrt(2.0 / k)) if k else np.zeros(0)
    phase = np.ascontiguousarray(rng.uniform(0.0, 2 * np.pi, (scn.agents, scn.dim, k)))
    struct = _Disturbance(_c(bias), _c(amplitude), float(p.frequency), k, _c(frequencies),
                          _c(weight), _c(phase))
    return Disturbance(bias, amplitude, float(p.frequency), frequencies, weight, phase, struct)


def actuator_lag(scn: Scenario) -> float:
    """The actuator's time constant (s), 0 without one."""
    return scn.plant.actuator_lag if scn.plant is not None else 0.0


def check_continuous(scn: Scenario) -> None:
    """A continuous run has no held u for the lag to act on: refuse it (exit 2)."""
    if actuator_lag(scn) > 0:
        raise ScenarioError(scn.path, "plant.actuator_lag", "applies to sampled runs (give "
                            "--rate or a [deployment] table); continuous time has no actuator "
                            "model")
