"""Tables (text and markdown), target verdicts and the alpha-dot plot."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from .alpha_dot import Row, SympyRow
from .simulation import PYTHON_VARIANTS, PaperRow, RingRow


@dataclass
class Table:
    title: str
    head: list[str]
    rows: list[list[str]]
    notes: list[str]

    def text(self) -> str:
        widths = [max(len(r[i]) for r in [self.head, *self.rows]) for i in range(len(self.head))]

        def line(cells: list[str]) -> str:
            return "  ".join(c.rjust(w) if k else c.ljust(w)
                             for k, (c, w) in enumerate(zip(cells, widths, strict=True))).rstrip()
        out = [self.title, line(self.head), line(["-" * w for w in widths])]
        out += [line(r) for r in self.rows]
        out += [f"  {n}" for n in self.notes]
        return "\n".join(out)

    def markdown(self) -> str:
        out = [f"**{self.title}**", "", "| " + " | ".join(self.head) + " |",
               "|" + "|".join("---" if k == 0 else "---:" for k in range(len(self.head))) + "|"]
        out += ["| " + " | ".join(r) + " |" for r in self.rows]
        if self.notes:
            out.append("")
            out += [f"- {n}" for n in self.notes]
        return "\n".join(out)


@dataclass
class Target:
    name: str
    verdict: str  # PASS | FAIL | n/a
    value: str

    def text(self) -> str:
        return f"[{self.verdict}] {self.name}: {self.value}"


def _f(v: float | None, fmt: str, none: str = "-") -> str:
    return none if v is None else format(v, fmt)


def _ns(v: float | None) -> str:
    if v is None:
        return "-"
    return f"{v:.0f}" if v < 1e5 else f"{v:.3g}"


def _status(row: Row | SympyRow, value: str) -> str:
    if row.status == "ok":
        return value
    return "cap" if row.status == "cap" else "error"


def _gcc_cell(r: Row) -> str:
    if r.status == "ok":
        return _f(r.compile_s, ".2f")
    if r.status == "cap":
        return f">{r.compile_s:.0f} (cap)" if r.compile_s is not None else "cap"
    return "error"


def table1(rows: list[Row], sym: list[SympyRow]) -> list[Table]:
    by = {(r.method, r.n): r for r in rows}
    orders = sorted({r.n for r in rows})
    head = ["n"]
    for m in ("taylor", "forward"):
        head += [f"{m} build [ms]", f"{m} ops", f"{m} C [kB]", f"{m} gcc [s]", f"{m} ns/call"]
    head += ["taylor div (distinct)", "fwd/taylor per call", "taylor ns/call native+FMA"]
    out_rows = []
    for n in orders:
        cells = [str(n)]
        for m in ("taylor", "forward"):
            r = by.get((m, n))
            if r is None:
                cells += ["-"] * 5
                continue
            built = r.build_s is not None
            cells += [_f(r.build_s * 1e3 if built else None, ".0f"),
                      _f(r.ops, "d"), _f(r.c_bytes / 1e3 if r.c_bytes else None, ".0f"),
                      _gcc_cell(r),
                      _status(r, _ns(r.ns))]
        t, f = by.get(("taylor", n)), by.get(("forward", n))
        g = t.ops_groups if t else {}
        cells.append(f"{g['div/inv']} ({g['distinct denominators']})" if g else "-")
        ratio = f.ns / t.ns if t and f and t.ns and f.ns else None
        cells.append(_f(ratio, ".1f") if ratio else ("cap" if f and f.status == "cap" else "-"))
        cells.append(_ns(t.ns_native) if t else "-")
        out_rows.append(cells)
    errors = [f"{r.method} n={r.n}: {r.status}" for r in rows if r.status.startswith("error")]
    notes = [
        "build: codegen.backstepping.build_agent (CasADi SX, CSE, Function); ops: instructions of "
        ".function minus OP_INPUT/OP_OUTPUT/OP_CONST (= assignments with an operator in the C); "
        "div: divisions (distinct denominators: reciprocals that could replace them); "
        "C: bytes of agent_1.c; gcc: gcc -std=c99 -O2 -Wall -Wextra -Werror -pedantic -c; "
        "ns/call: in-process C loop (bench/cdriver.py), all drivers round-robin, median over 15 "
        "pooled rounds of the thread CPU "
        "time per call (immune to other processes taking the core; wall medians in "
        "results.json).",
        "forward is capped once build + C gen + gcc of one n exceeds the cap; larger n are not "
        "attempted.",
        "taylor ns/call native+FMA (diagnostic, not used by the targets): the same agent_1.c "
        "compiled with -march=native -ffp-contract=fast added.",
        *errors,
    ]
    t1a = Table("Table 1a: one agent (2 neighbours, d = 2, sqrt, friction) vs order n: "
                "CasADi taylor vs forward alpha-dot", head, out_rows, notes)
    taylor = {r.n: r for r in rows if r.method == "taylor"}
    srows = []
    for s in sym:
        t = taylor.get(s.n)
        ratio = s.ns / t.ns if t and t.ns and s.ns else None
        build = (_f(s.build_s, ".2f") if s.status == "ok" else
                 (">cap" if s.status == "cap" else "error"))
        srows.append([str(s.n), build, _f(s.derive_s, ".2f"), _f(s.lambdify_s, ".2f"),
                      _f(s.ops, "d"), _status(s, _f(s.ns / 1e3 if s.ns else None, ".1f")),
                      _f(t.build_s if t else None, ".3f"), _f(t.ns if t else None, ".0f"),
                      _f(ratio, ".0f") if ratio else ("cap" if s.status == "cap" else "-"),
                      _f(s.vs_c, ".1e")])
    sym_errors = [f"sympy n={s.n}: {s.status}" for s in sym if s.status.startswith("error")]
    t1b = Table("Table 1b: SymPy baseline (tests/oracle_sympy.py derivation + lambdify(math)) "
                "vs the taylor C",
                ["n", "SymPy build [s]", "derive [s]", "lambdify [s]", "SymPy ops",
                 "SymPy us/call", "taylor build [s]", "taylor C ns/call", "SymPy/C per call",
                 "max abs(SymPy - C)"], srows,
                ["SymPy runs in a subprocess killed at the cap (build = derivation + lambdify, "
                 "from process start); ops: sympy.count_ops after sympy.cse (lambdify's own "
                 "cse); us/call: Python call of the lambdified function with float arguments, "
                 "median over 15 rounds of the thread CPU time.",
                 "max abs(SymPy - C): u and theta_hat_dot at the same input.", *sym_errors])
    return [t1a, t1b]


def targets1(rows: list[Row], sym: list[SympyRow], sympy_cap: float) -> list[Target]:
    by = {(r.method, r.n): r for r in rows}

    def ns(m: str, n: int) -> float | None:
        r = by.get((m, n))
        return r.ns if r and r.status == "ok" else None

    out = []
    t2, t8 = ns("taylor", 2), ns("taylor", 8)
    if t2 and t8:
        out.append(Target("taylor n=8 per call <= 12x its n=2 cost", _pf(t8 / t2 <= 12),
                          f"{t8 / t2:.1f}x ({t8:.0f} ns / {t2:.0f} ns)"))
    f8 = ns("forward", 8)
    if t8 and f8:
        out.append(Target("taylor >= 5x faster than forward at n=8", _pf(f8 / t8 >= 5),
                          f"{f8 / t8:.1f}x ({f8:.0f} ns / {t8:.0f} ns)"))
    elif t8:
        out.append(Target("taylor >= 5x faster than forward at n=8", "n/a",
                          "forward n=8 not measured (cap or error)"))
    if t2:
        out.append(Target("one agent call <= 100 ns at n=2 (taylor)", _pf(t2 <= 100),
                          f"{t2:.0f} ns"))
    if t8:
        out.append(Target("one agent call <= 1.5 us at n=8 (taylor)", _pf(t8 <= 1500),
                          f"{t8:.0f} ns"))
    s = {r.n: r for r in sym}
    t5 = ns("taylor", 5)
    name = ">= 1000x faster than the SymPy baseline at n=5 (per call)"
    if 5 in s and s[5].ns and t5:
        r = s[5].ns / t5
        out.append(Target(name, _pf(r >= 1000), f"{r:.0f}x ({s[5].ns / 1e3:.0f} us / {t5:.0f} ns)"))
    elif t5:
        lower = [(n, r) for n, r in s.items() if r.ns and n < 5]
        if lower:
            n, r = max(lower)
            bound = r.ns / t5
            out.append(Target(name, _pf(bound >= 1000) + " (by bound)",
                              f"SymPy n=5 not built within {sympy_cap:g} s (cap); its call "
                              f"costs at least the n={n} one ({r.ns / 1e3:.0f} us), so the "
                              f"ratio is >= {bound:.0f}x (SymPy n={n} / taylor n=5 {t5:.0f} ns)"))
        else:
            out.append(Target(name, "n/a", "no SymPy timing"))
    return out


def _pf(ok: bool) -> str:
    return "PASS" if ok else "FAIL"


def _variant_cell(row: PaperRow, label: str) -> str:
    r = row.python.get(label)
    if r is None:
        return "-"
    sp = row.speedup(label)
    if r.ms is not None:
        same = "" if r.rhs == row.harness_rhs else f", {r.rhs} rhs"
        return f"{r.ms:.0f} ({sp:.0f}x{same})"
    if r.projected_ms is not None:
        return f"cap; ~{r.projected_ms:.0f} proj. ({sp:.0f}x)"
    return r.status


def table2(paper: list[PaperRow], rings: list[RingRow]) -> list[Table]:
    head = ["scenario", "N", "n", "codegen+compile [s]", "harness [ms]", "rhs", "steps (rej.)",
            "checks", "Py port + C rhs [ms]", "Py buffer [ms]", "Py call [ms]",
            "same steps & y(tf)"]
    rows = []
    for r in paper:
        if r.status != "ok":
            rows.append([r.scenario, str(r.agents), str(r.order)] + ["-"] * 8 +
                        [r.status.split(" (")[0]])
            continue
        same = all(p.rhs == r.harness_rhs and p.max_state_diff == 0.0
                   for p in r.python.values() if p.ms is not None)
        rows.append([r.scenario, str(r.agents), str(r.order),
                     f"{r.build_s:.2f} ({r.codegen_s:.2f})", f"{r.harness_ms:.1f}",
                     str(r.harness_rhs), f"{r.harness_steps} ({r.harness_rejected})",
                     "passed" if r.passed else "FAILED",
                     _variant_cell(r, "port"), _variant_cell(r, "buffer"),
                     _variant_cell(r, "call"), "yes" if same else "NO"])
    t2a = Table("Table 2a: paper scenarios, closed-loop integration (DOPRI5, rtol 1e-8, atol "
                "1e-10): C harness vs Python", head, rows, [
                    "codegen+compile: sim.harness.build with an empty generated root and a fresh "
                    "build folder (in parentheses: codegen.export.generate alone); harness: "
                    "sim.simulate.run(...).wall_time_s, median of the runs; checks: its "
                    "verification.",
                    *[f"Py {k}: {v}; ms (x = its time / harness time)" for k, v in
                      PYTHON_VARIANTS.items()],
                    "All Python variants use bench.pydopri5, a line-by-line port of "
                    "sim/csrc/dopri5.c; 'same steps & y(tf)': same rhs count and bitwise equal "
                    "final state as the harness. 'cap; ~X proj.': the run hit its cap, X = "
                    "elapsed time scaled to the harness's rhs count.",
                ])
    rrows = []
    for r in rings:
        py = r.python
        rrows.append([str(r.agents), _f(r.codegen_s, ".2f"), _f(r.build_s, ".2f"),
                      _f(r.wall_ms, ".1f"), _f(r.rhs, "d"),
                      f"{r.steps} ({r.rejected})" if r.steps is not None else "-",
                      r.integration or r.status, _f(r.min_node_margin, ".3g"),
                      _f(r.final_error, ".2g"),
                      (f"{py.ms:.0f} ({py.ms / r.wall_ms:.0f}x)" if py and py.ms else
                       (f"cap; ~{py.projected_ms:.0f} proj." if py and py.projected_ms else "-"))])
    t2b = Table("Table 2b: directed ring of N agents (n = 2, d = 2, global sqrt performance, "
                "regular polygon, 5 s)",
                ["N", "codegen [s]", "codegen+compile [s]", "integration [ms]", "rhs",
                 "steps (rej.)", "status", "min margin (nodes)", "final max |e~|",
                 "Py buffer [ms]"], rrows,
                ["codegen: codegen.export.generate alone; codegen+compile: sim.harness.build "
                 "fresh; integration: sim.integrate.integrate with the arguments "
                 "sim.simulate.run uses, median of the runs; min margin: min over accepted "
                 "nodes, edges, axes of the distance of e~ to its bounds."])
    return [t2a, t2b]


def targets2(paper: list[PaperRow]) -> list[Target]:
    out = []
    main = next((r for r in paper if r.scenario == "paper_tree_global" and r.status == "ok"),
                None)
    if main is not None:
        out.append(Target("paper_tree_global integration <= 100 ms wall",
                          _pf(main.harness_ms <= 100), f"{main.harness_ms:.1f} ms"))
        out.append(Target("paper_tree_global codegen + compile <= 3 s",
                          _pf(main.build_s <= 3), f"{main.build_s:.2f} s"))
    ok = [r for r in paper if r.status == "ok"]
    if ok:
        slow = [f"{r.scenario} {r.harness_ms:.0f} ms" for r in ok if r.harness_ms > 100]
        out.append(Target("every paper scenario integration <= 100 ms wall",
                          _pf(not slow), ", ".join(slow) + " over" if slow else
                          f"max {max(r.harness_ms for r in ok):.1f} ms"))
        worst = max(r.build_s for r in ok)
        out.append(Target("every paper scenario codegen + compile <= 3 s", _pf(worst <= 3),
                          f"max {worst:.2f} s"))
        for label in ("call", "buffer"):
            sp = [(r.speedup(label), r.scenario) for r in ok if r.speedup(label)]
            if sp:
                lo = min(sp)
                out.append(Target(f"harness >= 20x faster than the Python baseline ({label})",
                                  _pf(lo[0] >= 20), f"min {lo[0]:.0f}x ({lo[1]}), max "
                                                   f"{max(sp)[0]:.0f}x"))
    return out


def plot(rows: list[Row], sym: list[SympyRow], path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.4))
    styles = {"taylor": ("tab:blue", "o"), "forward": ("tab:orange", "s"),
              "SymPy": ("tab:green", "^")}
    series = {}
    for m in ("taylor", "forward"):
        rs = sorted((r for r in rows if r.method == m), key=lambda r: r.n)
        series[m] = ([r.n for r in rs if r.ns], [r.ns for r in rs if r.ns],
                     [r.n for r in rs if r.ops], [r.ops for r in rs if r.ops],
                     [r.n for r in rs if r.status == "cap"])
    series["SymPy"] = ([s.n for s in sym if s.ns], [s.ns for s in sym if s.ns],
                       [s.n for s in sym if s.ops], [s.ops for s in sym if s.ops],
                       [s.n for s in sym if s.status == "cap"])
    for name, (n_ns, ns, n_ops, ops, capped) in series.items():
        color, marker = styles[name]
        cap = f"; cap from n={min(capped)}" if capped else ""
        kind = "C" if name != "SymPy" else "lambdify, Python"
        if ns:
            ax1.plot(n_ns, ns, marker=marker, color=color, label=f"{name} ({kind}{cap})")
        if ops:
            ax2.plot(n_ops, ops, marker=marker, color=color, label=f"{name}{cap}")
    for y, text, ls, x, ha in ((100, "100 ns", "--", 10.2, "right"),
                               (1500, "1.5 us", ":", 1.8, "left")):
        ax1.axhline(y, color="grey", lw=0.8, ls=ls)
        ax1.text(x, y * 1.1, text, color="grey", fontsize=8, ha=ha)
    ax1.set_title("time per call of one agent's controller")
    ax1.set_ylabel("ns per call")
    ax2.set_title("scalar operations (after CSE)")
    ax2.set_ylabel("operations")
    for ax in (ax1, ax2):
        ax.set_yscale("log")
        ax.set_xlabel("order n")
        ax.set_xticks(range(2, 11))
        ax.grid(True, which="both", alpha=0.3)
        ax.set_xlim(1.7, 10.3)
    ax1.legend(fontsize=8, loc="upper right")
    ax2.legend(fontsize=8, loc="lower right")
    fig.suptitle("alpha-dot: taylor vs forward (CasADi, compiled C) vs SymPy baseline; "
                 "2-neighbour agent, d = 2", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def table3(loop, rates) -> list[Table]:
    """The sampled-data loop: C vs the tests' Python loop, and --find-rate per preset."""
    tables = []
    if loop is not None:
        ratio = (f"{loop.python_s * 1e3 / loop.c_ms:.0f}x" if loop.python_s else "-")
        tables.append(Table(
            "Table 3a: sampled loop, one run (DOPRI5 between samples, rtol 1e-8, atol 1e-10)",
            ["scenario", "rate [Hz]", "samples", "plant rhs", "C loop [ms]",
             "C loop, every sample recorded [ms]", "Python loop [s]", "Python / C",
             "max |x_C - x_Py|"],
            [[loop.scenario, f"{loop.rate_hz:g}", str(loop.samples), str(loop.rhs),
              f"{loop.c_ms:.1f}", f"{loop.c_record_ms:.1f}", _f(loop.python_s, ".1f"), ratio,
              _f(loop.max_state_diff, ".1e")]],
            ["C loop: sim.sampled.run_sampled, median of the runs (record=False, as "
             "--find-rate and campaigns run it); Python loop: tests.test_sampled.PythonLoop "
             "(casadi.external per agent, scipy DOP853 between samples), one run"]))
    if rates:
        tables.append(Table(
            "Table 3b: --find-rate on the paper presets (double, no noise)",
            ["scenario", "min rate [Hz]", "highest failing [Hz]", "runs", "search [s]"],
            [[r.scenario, _f(r.min_rate_hz, ".4g"), _f(r.bracket[0] if r.bracket else None,
                                                        ".4g"), str(r.runs), f"{r.seconds:.2f}"]
             for r in rates],
            ["sim.rate.find_rate: 10 Hz, then 1 kHz, 10 kHz, 100 kHz until one passes, geometric "
             "bisection to a 5% bracket, then 1.5x and 2x the found rate"]))
    return tables


def targets3(loop, rates) -> list[Target]:
    out = []
    if loop is not None:
        out.append(Target("sampled run of paper_tree_global at 1 kHz over 10 s <= 15 ms",
                          _pf(loop.c_ms <= 15.0), f"{loop.c_ms:.1f} ms"))
        if loop.python_s:
            ratio = loop.python_s * 1e3 / loop.c_ms
            out.append(Target("sampled C loop >= 20x faster than the Python loop of the tests",
                              _pf(ratio >= 20), f"{ratio:.0f}x"))
    if rates:
        worst = max(rates, key=lambda r: r.seconds)
        out.append(Target("--find-rate on every paper preset <= 5 s", _pf(worst.seconds <= 5.0),
                          f"max {worst.seconds:.2f} s ({worst.scenario})"))
    return out
