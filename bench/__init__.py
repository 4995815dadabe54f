"""Benchmarks of edgeform (``make bench`` = ``python -m bench``).

Sections (one run prints every table and writes ``build/bench/``):

1. :mod:`bench.alpha_dot` -- one agent's controller per order n = 2..10, ``taylor`` vs
   ``forward`` alpha-dot: symbolic build time, scalar operations, C size, gcc time, ns per call
   of the compiled C (in-process C loop), plus the SymPy baseline (:mod:`bench.sympy_worker`,
   in a subprocess with a hard time cap).
2. :mod:`bench.simulation` -- closed-loop integration with the C harness vs a Python baseline
   (same generated C called per agent from Python, same DOPRI5 stepping ported to Python,
   :mod:`bench.pydopri5`), and directed rings of N = 5, 50, 500 agents.

Only files under ``build/bench/`` are written.
"""
