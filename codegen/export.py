"""Per-agent C export (SPEC section 2): build the files in memory, then write them atomically.

:func:`generate` returns the text of every file; :func:`write` is the only function here that
touches the disk. The C comes from CasADi's code generator and is post-processed so that
each file compiles with ``gcc -std=c99 -Wall -Wextra -Werror -pedantic``, every symbol carries
the agent's name (all agents link into one binary) and ``--real float`` is single precision
throughout (literals and math functions included).
"""

from __future__ import annotations

import functools
import hashlib
import json
import re
import tempfile
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from . import __version__, consensus, kernels
from .atomic import replace_directory
from .backstepping import INPUTS, OUTPUTS, AgentController, build_all
from .derivatives import METHODS
from .errors import ScenarioError
from .scenario import Scenario
from .signals import deferred
from .templating import render

REALS = ("double", "float")
#: "agent": one self-contained agent_<i>.c per agent; "shared": one kernel per agent
#: structure, a table of each agent's numbers and thin agent_<i> wrappers (codegen.kernels,
#: docs/c-interface.md), the same bits
LAYOUTS = ("agent", "shared")
#: the controller designs that export through this module: name -> build_all(scn, method)
CONTROLLERS: dict[str, Callable[[Scenario, str], tuple[AgentController, ...]]] = {
    "edge": build_all,
    "consensus": consensus.build_all,
}
# CasADi's function names: a letter first, no two underscores in a row; short enough that
# lib<prefix><name>_cortex-m4f.a and every symbol stay far below file-name limits
_PREFIX_PATTERN = re.compile(r"(?:[A-Za-z](?:[A-Za-z0-9]|_(?!_))*)?")
MAX_PREFIX = 32
CFLAGS = "-std=c99 -O2 -Wall -Wextra -Werror -pedantic"
#: SPEC section 7: the Arm Cortex-M4F target (single-precision FPU, hard-float ABI), plus the
#: strict C99 warnings of CFLAGS.
ARM_TARGET_FLAGS = "-mcpu=cortex-m4 -mthumb -mfloat-abi=hard -mfpu=fpv4-sp-d16"
ARM_CFLAGS = f"{ARM_TARGET_FLAGS} {CFLAGS}"
#: every C99 <math.h> function CasADi may emit; --real float calls the f-suffixed variant.
FLOAT_FUNCTIONS = ("sqrt", "cbrt", "exp", "exp2", "expm1", "log", "log2", "log10", "log1p",
                   "pow", "sin", "cos", "tan", "asin", "acos", "atan", "atan2", "sinh", "cosh",
                   "tanh", "asinh", "acosh", "atanh", "erf", "erfc", "tgamma", "lgamma",
                   "fabs", "fmin", "fmax", "fmod", "remainder", "copysign", "hypot", "floor",
                   "ceil", "round", "trunc", "nearbyint", "rint")
FLT_MAX = float(np.finfo(np.float32).max)
_LITERAL = re.compile(r"(?<![\w.])(\d+\.\d*(?:[eE][+-]?\d+)?|\d+[eE][+-]?\d+)(?![\w.])")
_FUNCTION_START = re.compile(
    r"^(?:static )?(?:const )?[A-Za-z_][\w ]*?\**\s*\**(\w+)\(([^)]*)\)\s*\{", re.M)
_PREFIX_BLOCK = re.compile(r"/\* How to prefix internal symbols \*/.*?\n#endif\n", re.S)


@dataclass(frozen=True)
class ExportOptions:
    """Everything besides the scenario that the generated C depends on, validated once.

    ``alpha_dot``: time-derivative method (:data:`codegen.derivatives.METHODS`); ``real``: the
    C floating-point type; ``prefix``: prepended to every symbol (``<prefix>agent_<i>``), so
    two scenarios link into one binary; ``controller``: the design (:data:`CONTROLLERS`);
    ``layout``: the files (:data:`LAYOUTS`), not part of the controller's identity (both
    compute the same bits).
    """

    alpha_dot: str = "taylor"
    real: str = "double"
    prefix: str = ""
    controller: str = "edge"
    layout: str = "agent"

    def __post_init__(self) -> None:
        if self.alpha_dot not in METHODS:
            raise ValueError(f"alpha_dot must be one of {METHODS}, got {self.alpha_dot!r}")
        if self.real not in REALS:
            raise ValueError(f"real must be one of {REALS}, got {self.real!r}")
        if (not isinstance(self.prefix, str) or not _PREFIX_PATTERN.fullmatch(self.prefix)
                or len(self.prefix) > MAX_PREFIX):
            raise ValueError(f"prefix must be up to {MAX_PREFIX} letters, digits and single "
                             f"underscores, starting with a letter, got {self.prefix!r}")
        if self.controller not in CONTROLLERS:
            raise ValueError(f"controller must be one of {tuple(CONTROLLERS)}, "
                             f"got {self.controller!r}")
        if self.layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {LAYOUTS}, got {self.layout!r}")
        if self.layout == "shared" and self.controller != "edge":
            raise ValueError("layout 'shared' exports the paper's controller (edge) only")

    def folder(self, scn: Scenario) -> str:
        """The output folder's name: <name>, or <name>_<controller> for a baseline design."""
        return scn.name if self.controller == "edge" else f"{scn.name}_{self.controller}"


def controller_identity(scn: Scenario, options: ExportOptions) -> dict:
    """What the agent C depends on, as plain data: the scenario content that enters the
    controller, the export options, and the generator's and CasADi's versions."""
    chosen = {k: v for k, v in asdict(options).items() if k != "layout"}  # same bits
    return {"generator": f"edgeform {__version__}", "casadi_version": ca.__version__,
            "options": chosen, "controller": scn.controller_content()}


def source_digest(root: Path) -> str:
    """SHA-256 of every file under root (names and contents; caches of compiled Python
    left out)."""
    digest = hashlib.sha256()
    for path in sorted(root.rglob("*")):
        if path.is_file() and "__pycache__" not in path.parts and path.suffix != ".pyc":
            digest.update(path.relative_to(root).as_posix().encode() + b"\0")
            digest.update(path.read_bytes() + b"\0")
    return digest.hexdigest()


@functools.cache
def generator_digest() -> str:
    """The digest of the generator itself: every Python file and template of the ``codegen``
    package. Not part of the controller's key (the committed C of a preset would change
    with every edit of a comment); a build cache keyed by it is never reused by a newer
    generator that writes other C for the same scenario."""
    return source_digest(Path(__file__).resolve().parent)


def controller_key(scn: Scenario, options: ExportOptions) -> str:
    """The reuse key of generated C: SHA-256 of :func:`controller_identity`."""
    text = json.dumps(controller_identity(scn, options), sort_keys=True, allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


@dataclass(frozen=True)
class GeneratedSet:
    """The files of one scenario's C export, by file name (text), plus the controllers."""

    name: str  # the output folder's name
    files: dict[str, str]
    controllers: tuple[AgentController, ...]
    options: ExportOptions
    key: str  # controller_key of the set
    # layout "shared": the kernels (controllers then holds only the agents exported per agent)
    kernels: kernels.KernelSet | None = None


@dataclass(frozen=True)
class Written:
    """What :func:`write` put on disk."""

    directory: Path
    files: tuple[Path, ...]


def banner(scn: Scenario) -> str:
    """The first line of every generated file."""
    return f"generated by edgeform {__version__} from {scn.name} — do not edit"


def _silence_unused(code: str) -> str:
    """Add ``(void)p;`` for every parameter a function body does not use (-Wunused-parameter)."""
    out, pos = [], 0
    for match in _FUNCTION_START.finditer(code):
        body_start = match.end()
        body_end = code.find("\n}\n", body_start)
        body = code[body_start:body_end]
        casts = []
        for param in match.group(2).split(","):
            words = re.findall(r"\w+", param)
            if not words or words == ["void"]:
                continue
            pname = words[-1]
            if not re.search(rf"\b{pname}\b", body):
                casts.append(f"  (void){pname};")
        out.append(code[pos:body_start])
        if casts:
            out.append("\n" + "\n".join(casts))
        pos = body_start
    out.append(code[pos:])
    return "".join(out)


class FloatRangeError(ValueError):
    """A constant of the generated code is beyond float's range (|x| > FLT_MAX)."""

    def __init__(self, value: float) -> None:
        self.value = value
        super().__init__(f"constant {value!r} exceeds float's range")


def _float_literal(text: str) -> str:
    """A double literal as the float literal of its float rounding: what the compiler would
    make of ``text`` + "f", but written so that it compiles with -Werror (a value that
    rounds to 0 in float is written as 0, subnormals as themselves); FloatRangeError when
    the value has no float (|x| > FLT_MAX)."""
    value = float(text)
    with np.errstate(over="ignore"):
        rounded = float(np.float32(value))
    if not np.isfinite(rounded):
        raise FloatRangeError(value)
    out = f"{rounded:.9g}"  # 9 significant digits round-trip every float
    if not any(c in out for c in ".en"):
        out += ".0"
    return out + "f"


def _single_precision(code: str) -> str:
    """Float literals and the float variants of the C99 math functions, so that no double
    arithmetic remains (no literal, libm call or promotion in double)."""
    lines = []
    for line in code.split("\n"):
        if line.lstrip().startswith(("#", "/*", "*")):
            lines.append(line)
            continue
        line = _LITERAL.sub(lambda m: _float_literal(m.group(1)), line)
        for fn in FLOAT_FUNCTIONS:
            line = re.sub(rf"(?<![\w.]){fn}\(", f"{fn}f(", line)
        lines.append(line)
    return "\n".join(lines)


def _scenario_constants(scn: Scenario) -> list[tuple[str, float]]:
    """(key, value) of every scenario number that enters the controller's C; list indices
    count from 1, as the loader's keys do."""
    if scn.agent_gains:
        out = [(f"control.gains[{a}][{i}]", g) for a in range(1, scn.agents + 1)
               for i, g in enumerate(scn.gains_of(a), start=1)]
    else:
        out = [(f"control.gains[{i}]", g) for i, g in enumerate(scn.gains, start=1)]
    if scn.agent_adaptation:
        out += [(f"control.adaptation[{a}][{i}]", g) for a in range(1, scn.agents + 1)
                for i, g in enumerate(scn.adaptation_of(a), start=1)]
    else:
        out += [(f"control.adaptation[{i}]", g) for i, g in enumerate(scn.adaptation,
                                                                      start=1)]
    out += [(f"model.{k}", v) for k, v in scn.regressor_parameters]
    out += [(f"formation (edge {k + 1} axis {a + 1} offset)", v)
            for k, row in enumerate(scn.offsets) for a, v in enumerate(row)]
    out += [(f"performance (edge {k + 1}).{name}", getattr(p, name))
            for k, p in enumerate(scn.performance)
            for name in ("delta_lower", "delta_upper", "beta0", "beta_inf", "decay")]
    return out


def check_float_range(scn: Scenario) -> None:
    """--real float: refuse (ScenarioError, exit 2) a scenario value that float cannot hold,
    naming its key: beyond float's range, or a gain or adaptation rate (which must be > 0)
    that rounds to 0 in float; derived constants are checked when the C is written."""
    for key, value in _scenario_constants(scn):
        if abs(value) > FLT_MAX:
            raise ScenarioError(scn.path, key, f"{value!r} is beyond float's range "
                                f"(|x| <= {FLT_MAX:.8g}) and cannot be exported with --real "
                                "float; use --real double")
        if key.startswith(("control.gains", "control.adaptation")) and float(
                np.float32(value)) == 0.0:
            raise ScenarioError(scn.path, key, f"{value!r} rounds to 0 in float, and must be "
                                "> 0; use a larger value or --real double")


def _codegen(function: ca.Function, real: str) -> tuple[str, str]:
    """CasADi's C and header for one function."""
    options = {
        "with_header": True, "with_export": False, "casadi_real": real,
        "real_min": "1.17549435e-38" if real == "float" else "2.2250738585072014e-308",
    }
    gen = ca.CodeGenerator(function.name(), options)
    gen.add(function)
    with tempfile.TemporaryDirectory() as tmp:
        gen.generate(tmp + "/")
        return (Path(tmp, function.name() + ".c").read_text(encoding="utf-8"),
                Path(tmp, function.name() + ".h").read_text(encoding="utf-8"))


def c_source(function: ca.Function, real: str, first_line: str) -> tuple[str, str]:
    """Embedded-clean C and CasADi's header for one function, its symbols prefixed by its name."""
    fname = function.name()
    code, header = _codegen(function, real)
    code = _PREFIX_BLOCK.sub(f"#define CASADI_PREFIX(ID) {fname}_ ## ID\n", code)
    code = re.sub(r"^(casadi_real casadi_\w+\()", r"static \1", code, flags=re.M)
    code = _silence_unused(code)
    if real == "float":
        code = _single_precision(code)
    return f"/* {first_line} */\n{code}", header


def link_symbol(fname: str, key: str) -> str:
    """The symbol that ties an agent's header to its own object file: named by the
    controller's reuse key, defined beside ``fname`` in its .c, referenced by every file that
    includes its .h (see docs/c-integration-notes.md)."""
    return f"{fname}_controller_{key[:LINK_KEY_CHARS]}"


LINK_KEY_CHARS = 16  # hex digits of the controller key in the link-check symbol (64 bits)


def _link_check_definition(fname: str, key: str) -> str:
    sym = link_symbol(fname, key)
    return "\n".join([
        "",
        f"/* Link-time identity of this controller: {fname}.h references this symbol, so a",
        f"   program compiled with another controller's {fname}.h (another scenario, other",
        "   gains or precision) that links this library fails with \"multiple definition of",
        f"   {fname}\" (or an undefined {fname}_controller_...) instead of calling the wrong",
        "   controller. Two scenarios in one program need distinct --prefix values. */",
        f"extern const char {sym};",
        f"const char {sym} = 1;",
        ""])


def _link_check_reference(fname: str, key: str) -> str:
    sym = link_symbol(fname, key)
    return "\n".join([
        f"/* Link-time check that the {fname} linked is the one this header describes (see the",
        "   end of its .c): every file including this header references the controller's own",
        "   symbol. */",
        f"extern const char {sym};",
        "#if defined(__GNUC__) && !defined(EDGEFORM_NO_LINK_CHECK)",
        f"static const char *const {fname}_link_check __attribute__((used)) = &{sym};",
        "#endif",
        ""])


def _source(scn: Scenario, ctrl: AgentController, real: str, key: str) -> tuple[str, str]:
    try:
        code, header = c_source(ctrl.function, real, banner(scn))
    except FloatRangeError as exc:
        raise ScenarioError(scn.path, "--real float",
                            f"agent {ctrl.agent}'s C needs the constant {exc.value!r} (derived "
                            "from the gains, offsets and bounds), beyond float's range "
                            f"(|x| <= {FLT_MAX:.8g}); use --real double or smaller values"
                            ) from None
    uses_work = bool(re.search(r"\b(?:i?w)\s*[\[+]", code))  # w[k] or w+k
    fname = ctrl.function.name()
    code = _before_close(code, _link_check_definition(fname, key))
    header = _before_close(header, _link_check_reference(fname, key))
    return code, _header(scn, ctrl, header, real, uses_work=uses_work)


_CLOSE_EXTERN_C = '#ifdef __cplusplus\n} /* extern "C" */\n#endif'


def _before_close(text: str, block: str) -> str:
    """block inserted before CasADi's closing extern "C" (at the end if there is none)."""
    at = text.rfind(_CLOSE_EXTERN_C)
    return text + block if at < 0 else text[:at] + block + "\n" + text[at:]


WORK = ("ARG", "RES", "IW", "W")


def work_sizes(header: str, fname: str) -> dict[str, int]:
    """The generated code's own work sizes (``<fname>_SZ_ARG`` ... ``_SZ_W`` of its header,
    what ``<fname>_work()`` returns): the one truth for what the caller provides."""
    sizes = {}
    for k in WORK:
        m = re.search(rf"^#define {fname}_SZ_{k} (\d+)$", header, re.M)
        if not m:
            raise ValueError(f"{fname}: CasADi's header has no {fname}_SZ_{k}")
        sizes[k] = int(m.group(1))
    return sizes


def io_sizes(scn: Scenario, ctrl: AgentController) -> dict[str, int]:
    """Entries of every input and output (SPEC section 2), by macro name."""
    n, d, nu = scn.order, scn.dim, scn.nu
    return {"T": 1, "X": n * d, "X_NBR": len(ctrl.neighbours) * n * d, "THETA_HAT": nu,
            "U": d, "THETA_HAT_DOT": nu, "MARGIN": 1}


def _header(scn: Scenario, ctrl: AgentController, casadi_header: str, real: str,
            uses_work: bool, work: dict[str, int] | None = None) -> str:
    n, d, nu = scn.order, scn.dim, scn.nu
    i = ctrl.agent
    fname = ctrl.function.name()
    work = work or work_sizes(casadi_header, fname)
    sizes = io_sizes(scn, ctrl)
    nb = ", ".join(map(str, ctrl.neighbours)) or "none (x_nbr is empty)"
    empty = [k.lower() for k in ("X_NBR", "THETA_HAT") if sizes[k] == 0]
    rows = [
        f"Agent {i} of scenario {scn.name}: order n = {n}, dimension d = {d}, nu = {nu}; "
        f"casadi_real = {real}.",
        f"Edges used: {', '.join(map(str, ctrl.edges)) or 'none'}; neighbours (x_nbr order): "
        f"{nb}.",
        "",
        f"int {fname}(const casadi_real** arg, casadi_real** res, casadi_int* iw, "
        "casadi_real* w, int mem);",
        "returns 0 (it cannot fail). Inputs, arg[k] points to (order-major: x_{j,1} (d values),",
        "x_{j,2}, ..., x_{j,n}):",
        "  arg[0] t          (1)  time since the mission started, s",
        f"  arg[1] x          ({n * d})  own state [x_{{{i},1}}; ...; x_{{{i},{n}}}], d = {d} each",
        f"  arg[2] x_nbr      ({sizes['X_NBR']})  neighbours' states, "
        "each laid out like x, by ascending agent id",
        f"  arg[3] theta_hat  ({nu})  parameter estimate",
        "Outputs, res[k] points to (a null pointer skips that output):",
        f"  res[0] u              ({d})  control input, eq. (u)",
        f"  res[1] theta_hat_dot  ({nu})  adaptive law, eq. (adaptive)",
        "  res[2] margin         (1)  min over used edges and axes of min(zeta + delta_lower,",
        "                              delta_upper - zeta): > 0 inside every bound, <= 0 when",
        "                              one is violated, +inf with no edge; NaN when t < 0 or",
        "                              NaN (outside the controller's domain) or when u or",
        "                              theta_hat_dot is not finite: stop unless margin > 0",
        *([f"An input or output of size 0 ({', '.join(empty)}) is never read or written: "
           "any pointer, also a", "null pointer, will do."] if empty else []),
        "What the caller provides (no heap is used; the sizes are this file's macros, and the "
        "C's",
        f"{fname}_work() reports the same):",
        f"  arg: {work['ARG']} pointers ({fname}_SZ_ARG), res: {work['RES']} pointers "
        f"({fname}_SZ_RES),",
        f"  iw: {work['IW']} casadi_int ({fname}_SZ_IW), w: {work['W']} casadi_real "
        f"({fname}_SZ_W);",
        "  a work array of size 0 is never touched: pass a null pointer or a _BUF_ array;",
        "  mem: pass 0 (the code keeps no state between calls; calls are reentrant).",
        *([] if uses_work or work["W"] == 0 else
          ["  (this code keeps its temporaries in stack locals and never touches iw or w)"]),
        *_law_rows(scn, i),
    ]
    doc = "\n".join(f" * {r}".rstrip() for r in rows)
    lines = [f"#define {fname}_N_{k} {v}" for k, v in sizes.items()]
    lines += [f"#define {fname}_BUF_{k} {max(v, 1)}" for k, v in sizes.items()]
    lines += [f"#define {fname}_BUF_{k} {max(v, 1)}" for k, v in work.items()]
    return render("agent.h.in", {
        "banner": banner(scn), "doc": doc, "guard": f"EDGEFORM_{fname.upper()}_H",
        "macros": "\n".join(lines) + "\n", "casadi_header": casadi_header, "fn": fname,
        "real": real})


def _law_rows(scn: Scenario, agent: int) -> list[str]:
    """The header's note on an adaptation law other than the paper's (docs/adaptation.md):
    what theta_hat_dot is, and what a firmware must do around it."""
    if scn.adaptation_law == "projection":
        lo = ", ".join(f"{v!r}" for v in scn.theta_min[agent - 1])
        hi = ", ".join(f"{v!r}" for v in scn.theta_max[agent - 1])
        return ["Adaptation law: projection. theta_hat_dot keeps theta_hat inside",
                f"  theta_min = [{lo}]", f"  theta_max = [{hi}];",
                "after the firmware's Euler step theta_hat += theta_hat_dot / rate, clamp",
                "theta_hat to these bounds (one step can cross a bound)."]
    if scn.adaptation_law == "leakage":
        return [f"Adaptation law: leakage, theta_hat_dot = Gamma (phi z_n - sigma theta_hat), "
                f"sigma = {scn.sigma!r}."]
    return []


def library_name(scn: Scenario, options: ExportOptions) -> str:
    """<prefix><name>: the libraries are lib<library_name>.a, ..._cortex-m4f.a, .so."""
    return f"{options.prefix}{scn.name}"


def _makefile(scn: Scenario, agents: list[str], lib: str) -> str:
    return render("Makefile.in", {
        "banner": banner(scn), "lib": lib, "cflags": CFLAGS, "arm_cflags": ARM_CFLAGS,
        "objs": " ".join(f"{a}.o" for a in agents),
        "arm_objs": " ".join(f"{a}.cortex-m4f.o" for a in agents),
        "sources": " ".join(f"{a}.c" for a in agents)})


def _firmware_example(scn: Scenario, ctrls: tuple[AgentController, ...]) -> str:
    """A firmware-style program: static buffers, one control step per agent, prints u."""
    n, d, nu = scn.order, scn.dim, scn.nu
    x0 = scn.initial_state()
    blocks = []
    for c in ctrls:
        gather = "".join(
            f"    for (k = 0; k < {n * d}; ++k) x_nbr[{p * n * d} + k] = state[{j - 1}][k];\n"
            for p, j in enumerate(c.neighbours))
        blocks.append(render("firmware_example_agent.c.in", {
            "agent": c.agent, "fn": c.function.name(), "index": c.agent - 1,
            "gather": gather}).rstrip("\n"))
    return render("firmware_example.c.in", {
        "banner": banner(scn),
        "includes": "\n".join(f'#include "{c.function.name()}.h"' for c in ctrls),
        "agents": scn.agents, "nx": n * d,
        "state_rows": "\n".join("  {" + ", ".join(repr(float(v)) for v in x0[i].ravel())
                                 + "}," for i in range(scn.agents)),
        "theta_len": max(nu, 1),
        "theta_rows": "\n".join("  {" + (", ".join(repr(float(v)) for v in row) or "0") + "},"
                                 for row in scn.initial_theta_hat),
        "agent_blocks": "\n".join(blocks)})


def _sha256(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def manifest(scn: Scenario, ctrls: tuple[AgentController, ...], options: ExportOptions,
             sources: dict[str, str]) -> dict:
    """Agent ids, neighbour order, input/output names and sizes, the work sizes of the
    generated code (its _SZ_ macros), parameters, versions, the reuse key and the SHA-256 of
    every agent file (``sources``: file name -> text)."""
    agents = []
    for c in ctrls:
        f = c.function
        agents.append({
            "id": c.agent, "function": f.name(), "source": f"{f.name()}.c",
            "header": f"{f.name()}.h", "neighbours": list(c.neighbours), "edges": list(c.edges),
            "inputs": [{"name": nm, "size": int(f.nnz_in(k))} for k, nm in enumerate(INPUTS)],
            "outputs": [{"name": nm, "size": int(f.nnz_out(k))} for k, nm in enumerate(OUTPUTS)],
            "work": {f"sz_{k.lower()}": v
                     for k, v in work_sizes(sources[f"{f.name()}.h"], f.name()).items()},
            "instructions": int(f.n_instructions()),
            "sha256": {name: _sha256(sources[name]) for name in (f"{f.name()}.c",
                                                                  f"{f.name()}.h")},
        })
    return _manifest_head(scn, options, agents)


def _manifest_head(scn: Scenario, options: ExportOptions, agents: list[dict]) -> dict:
    """The manifest's fields of either layout (SPEC section 2): versions, scenario, options,
    system, agents and parameters."""
    return {
        "generator": f"edgeform {__version__}", "casadi_version": ca.__version__,
        "scenario": scn.name, "scenario_sha256": scn.sha256,
        "controller_sha256": controller_key(scn, options),
        "options": {"alpha_dot": options.alpha_dot, "real": options.real,
                    "prefix": options.prefix, "controller": options.controller},
        "system": {"agents": scn.agents, "order": scn.order, "dim": scn.dim, "nu": scn.nu,
                   "graph": scn.graph.kind},
        "agents": agents, "parameters": scn.canonical(),
    }


def generate(scn: Scenario, options: ExportOptions | None = None) -> GeneratedSet:
    """Every file of generated/<name>/, in memory."""
    options = options or ExportOptions()
    if options.real == "float":
        check_float_range(scn)
    if options.layout == "shared":
        return _generate_shared(scn, options)
    ctrls = CONTROLLERS[options.controller](scn, options.alpha_dot, options.prefix)
    files: dict[str, str] = {}
    for c in ctrls:
        name = c.function.name()
        with deferred():  # CasADi's code generator: see codegen.signals
            files[f"{name}.c"], files[f"{name}.h"] = _source(scn, c, options.real,
                                                             controller_key(scn, options))
    with deferred():
        files["manifest.json"] = json.dumps(manifest(scn, ctrls, options, files), indent=2,
                                            allow_nan=False) + "\n"
    files["Makefile"] = _makefile(scn, [c.function.name() for c in ctrls],
                                  library_name(scn, options))
    files["firmware_example.c"] = _firmware_example(scn, ctrls)
    return GeneratedSet(options.folder(scn), files, ctrls, options, controller_key(scn, options))


def write(generated: GeneratedSet, out: Path,
          then: Callable[[Path], None] | None = None) -> Written:
    """Write into out/<name>/ atomically: a temporary folder renamed into place. ``then``
    runs on the temporary folder before the rename (a build whose products go in with the
    C, or nothing: an interrupted build leaves no half-built folder)."""
    with replace_directory(Path(out), generated.name) as tmp:
        for fname, text in sorted(generated.files.items()):
            (tmp / fname).write_bytes(text.encode("utf-8"))
        if then is not None:
            then(tmp)
    target = Path(out) / generated.name
    return Written(target, tuple(target / f for f in sorted(generated.files)))


# ---------------------------------------------------------------------- layout "shared"
#: the wrappers of fleet.c: agent_<i> and CasADi's API around kernel K with table row ROW.
#: The API functions are the same for every agent of K: defined once per kernel
#: (EDGEFORM_KERNEL_API) and, on ELF targets with GCC or Clang, every agent's are aliases of
#: them (no code, no compile time per agent); elsewhere one-line forwarders.
_WRAPPER_MACRO = r"""/* A(...) = K(..., q = ROW): agent A's controller is kernel K with its
   numbers (ROW of K's table); the rest of CasADi's API is K's, with the four inputs of
   SPEC section 2, shared by every agent of K. */
#define EDGEFORM_KERNEL_API(K) \
int K##_agent_alloc_mem(void) { return K##_alloc_mem(); } \
int K##_agent_init_mem(int mem) { return K##_init_mem(mem); } \
void K##_agent_free_mem(int mem) { K##_free_mem(mem); } \
int K##_agent_checkout(void) { return K##_checkout(); } \
void K##_agent_release(int mem) { K##_release(mem); } \
void K##_agent_incref(void) { K##_incref(); } \
void K##_agent_decref(void) { K##_decref(); } \
casadi_int K##_agent_n_in(void) { return 4; } \
casadi_int K##_agent_n_out(void) { return 3; } \
casadi_real K##_agent_default_in(casadi_int i) { return K##_default_in(i); } \
const char* K##_agent_name_in(casadi_int i) { return i < 4 ? K##_name_in(i) : 0; } \
const char* K##_agent_name_out(casadi_int i) { return K##_name_out(i); } \
const casadi_int* K##_agent_sparsity_in(casadi_int i) { \
  return i < 4 ? K##_sparsity_in(i) : 0; \
} \
const casadi_int* K##_agent_sparsity_out(casadi_int i) { return K##_sparsity_out(i); } \
int K##_agent_work(casadi_int *sz_arg, casadi_int* sz_res, casadi_int *sz_iw, \
                   casadi_int *sz_w) { \
  K##_work(sz_arg, sz_res, sz_iw, sz_w); \
  if (sz_arg) *sz_arg = 4; \
  return 0; \
} \
int K##_agent_work_bytes(casadi_int *sz_arg, casadi_int* sz_res, casadi_int *sz_iw, \
                         casadi_int *sz_w) { \
  K##_work_bytes(sz_arg, sz_res, sz_iw, sz_w); \
  if (sz_arg) *sz_arg = 4 * sizeof(const casadi_real*); \
  return 0; \
}

#if defined(__GNUC__) && defined(__ELF__) && !defined(EDGEFORM_NO_ALIAS)
#define EDGEFORM_SAME(T, A, K, F, P) T A##F P __attribute__((alias(#K "_agent" #F)));
#define EDGEFORM_SAME_VOID(A, K, F, P, C) EDGEFORM_SAME(void, A, K, F, P)
#else
#define EDGEFORM_SAME(T, A, K, F, P) T A##F P { return K##_agent##F EDGEFORM_CALL_##F; }
#define EDGEFORM_SAME_VOID(A, K, F, P, C) void A##F P { K##_agent##F C; }
#endif
#define EDGEFORM_CALL__alloc_mem ()
#define EDGEFORM_CALL__init_mem (mem)
#define EDGEFORM_CALL__checkout ()
#define EDGEFORM_CALL__n_in ()
#define EDGEFORM_CALL__n_out ()
#define EDGEFORM_CALL__default_in (i)
#define EDGEFORM_CALL__name_in (i)
#define EDGEFORM_CALL__name_out (i)
#define EDGEFORM_CALL__sparsity_in (i)
#define EDGEFORM_CALL__sparsity_out (i)
#define EDGEFORM_CALL__work (sz_arg, sz_res, sz_iw, sz_w)
#define EDGEFORM_CALL__work_bytes (sz_arg, sz_res, sz_iw, sz_w)
#define EDGEFORM_SZ (casadi_int *sz_arg, casadi_int* sz_res, casadi_int *sz_iw, casadi_int *sz_w)

#define EDGEFORM_AGENT(A, K, ROW) \
int A(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, \
      int mem) { \
  const casadi_real* a[K##_SZ_ARG]; \
  a[0] = arg[0]; a[1] = arg[1]; a[2] = arg[2]; a[3] = arg[3]; a[4] = ROW; \
  return K(a, res, iw, w, mem); \
} \
EDGEFORM_SAME(int, A, K, _alloc_mem, (void)) \
EDGEFORM_SAME(int, A, K, _init_mem, (int mem)) \
EDGEFORM_SAME_VOID(A, K, _free_mem, (int mem), (mem)) \
EDGEFORM_SAME(int, A, K, _checkout, (void)) \
EDGEFORM_SAME_VOID(A, K, _release, (int mem), (mem)) \
EDGEFORM_SAME_VOID(A, K, _incref, (void), ()) \
EDGEFORM_SAME_VOID(A, K, _decref, (void), ()) \
EDGEFORM_SAME(casadi_int, A, K, _n_in, (void)) \
EDGEFORM_SAME(casadi_int, A, K, _n_out, (void)) \
EDGEFORM_SAME(casadi_real, A, K, _default_in, (casadi_int i)) \
EDGEFORM_SAME(const char*, A, K, _name_in, (casadi_int i)) \
EDGEFORM_SAME(const char*, A, K, _name_out, (casadi_int i)) \
EDGEFORM_SAME(const casadi_int*, A, K, _sparsity_in, (casadi_int i)) \
EDGEFORM_SAME(const casadi_int*, A, K, _sparsity_out, (casadi_int i)) \
EDGEFORM_SAME(int, A, K, _work, EDGEFORM_SZ) \
EDGEFORM_SAME(int, A, K, _work_bytes, EDGEFORM_SZ)
"""


def fleet_name(options: ExportOptions) -> str:
    """The fleet file's stem (layout "shared"): <prefix>fleet (.c, .h)."""
    return f"{options.prefix}fleet"


def _table_literal(value: float, real: str) -> str:
    if not np.isfinite(value):
        raise FloatRangeError(value)
    return _float_literal(repr(float(value))) if real == "float" else repr(float(value))


def fleet_table(fleet_c: str, kernel: str) -> str:
    """Kernel ``kernel``'s table as written in fleet.c (layout "shared"): the C definition
    ``static const casadi_real <kernel>_table[rows][numbers] = {...};``, verbatim (the
    simulator's closed loop compiles the same literals: the same numbers, bit for bit)."""
    match = re.search(rf"^static const casadi_real {re.escape(kernel)}_table\[\d+\]\[\d+\] = "
                      r"\{\n.*?^\};$", fleet_c, flags=re.M | re.S)
    if match is None:
        raise ValueError(f"fleet.c has no table of {kernel}")
    return match.group(0)


#: from this many agents on a shared set's manifest is indented two levels deep only (each
#: agent, kernel and scenario parameter on one line, by json's C encoder): the fully indented
#: dump of 10,000 agents is the pure-Python encoder, several seconds
MANIFEST_LINES = 200


def _manifest_text(data: dict) -> str:
    """manifest.json of layout "shared": indented; from MANIFEST_LINES agents on, indented
    to the second level, the rest of each value on its line (the same JSON data)."""
    if len(data["agents"]) < MANIFEST_LINES:
        return json.dumps(data, indent=2, allow_nan=False) + "\n"

    def dump(value: Any, depth: int) -> str:
        pad = "  " * (depth + 1)
        if depth < 2 and isinstance(value, dict) and value:
            rows = [f"{pad}{json.dumps(k)}: {dump(v, depth + 1)}" for k, v in value.items()]
        elif depth < 2 and isinstance(value, list) and value:
            rows = [f"{pad}{dump(v, 2)}" for v in value]
        else:
            return json.dumps(value, allow_nan=False)
        close = "}" if isinstance(value, dict) else "]"
        return ("{" if close == "}" else "[") + "\n" + ",\n".join(rows) + "\n" + "  " * depth \
            + close

    return dump(data, 0) + "\n"


def _renamed_header(kernel_header: str, kernel: re.Pattern, sz_arg: str, fname: str) -> str:
    """The kernel's CasADi header as agent fname's: its API under fname (``kernel``: the
    kernel's name as a pattern), four inputs (``sz_arg``: the kernel's SZ_ARG line)."""
    text = kernel.sub(fname, kernel_header.replace(sz_arg, f"#define {fname}_SZ_ARG 4"))
    return text


def _generate_shared(scn: Scenario, options: ExportOptions) -> GeneratedSet:
    """Layout "shared": <prefix>kernel_<s>.c/.h per structure, <prefix>fleet.c/.h (tables,
    wrappers, link checks, the by-id table), agent_<i>.h per agent; agent_<i>.c only for an
    agent whose controller is not one straight-line function (codegen.kernels)."""
    from .backstepping import build_agent  # noqa: PLC0415 (local: the per-agent fallback)

    key = controller_key(scn, options)
    real, prefix = options.real, options.prefix
    with deferred():
        kset = kernels.build_kernels(scn, options.alpha_dot, prefix)
    files: dict[str, str] = {}
    fallback = []
    for i in kset.per_agent:
        with deferred():
            c = build_agent(scn, i, options.alpha_dot, f"{prefix}agent_{i}")
            fallback.append(c)
            files[f"{c.function.name()}.c"], files[f"{c.function.name()}.h"] = _source(
                scn, c, real, key)
    fleet = fleet_name(options)
    body = [f"/* {banner(scn)} */", "/* The fleet: every agent's numbers and its agent_<i> "
            "wrapper around its structure's kernel. */"]
    body += [f'#include "{k.name}.h"' for k in kset.kernels]
    body += [f'#include "{fleet}.h"', "", _WRAPPER_MACRO]
    entries: dict[int, dict] = {}
    stubs: dict[int, AgentController] = {}
    for k in kset.kernels:
        try:
            with deferred():
                code, header = c_source(k.function, real, banner(scn))
            rows = [", ".join(_table_literal(v, real) for v in row) for row in k.table]
        except FloatRangeError as exc:
            raise ScenarioError(scn.path, "--real float",
                                f"kernel {k.name} (agents {list(k.agents)}) needs the "
                                f"constant {exc.value!r}, beyond float's range (|x| <= "
                                f"{FLT_MAX:.8g}); use --real double or smaller values"
                                ) from None
        uses_work = bool(re.search(r"\b(?:i?w)\s*[\[+]", code))
        guard = f"EDGEFORM_{k.name.upper()}_H"
        files[f"{k.name}.c"] = code
        files[f"{k.name}.h"] = (f"/* {banner(scn)} */\n#ifndef {guard}\n#define {guard}\n"
                                f"{header}\n#endif /* {guard} */\n")
        nq = k.table.shape[1]
        kwork = work_sizes(header, k.name)
        work = kwork | {"ARG": 4}  # each agent's: the wrapper keeps the kernel's arg array
        pattern = re.compile(rf"\b{k.name}(?=\W|_)")
        sz_arg = f"#define {k.name}_SZ_ARG {kwork['ARG']}"
        body += [f"/* {k.name}: {nq} numbers per agent (p, then the subexpressions of p "
                 "alone, evaluated in double) */",
                 f"static const casadi_real {k.name}_table[{len(k.agents)}][{max(nq, 1)}] = {{"]
        body += [f"  {{{row or '0'}}}, /* agent {i} */" for row, i in zip(rows, k.agents,
                                                                           strict=True)]
        body += ["};", f"EDGEFORM_KERNEL_API({k.name})"]
        for r, i in enumerate(k.agents):
            fname = f"{prefix}agent_{i}"
            body.append(f"EDGEFORM_AGENT({fname}, {k.name}, {k.name}_table[{r}])")
            sym = link_symbol(fname, key)
            body.append(f"extern const char {sym};\nconst char {sym} = 1;")
            stub = AgentController(i, scn.graph.neighbours(i),
                                   tuple(e + 1 for e in scn.graph.used_edges(i)),
                                   _Named(fname), None)  # type: ignore[arg-type]
            stubs[i] = stub
            files[f"{fname}.h"] = _header(scn, stub, _before_close(
                _renamed_header(header, pattern, sz_arg, fname),
                _link_check_reference(fname, key)), real, uses_work=uses_work, work=work)
            entries[i] = {"kernel": k.name, "table_row": r, "source": f"{fleet}.c",
                          "instructions": int(k.function.n_instructions()),
                          "io": k.function, "work": work}
    for c in fallback:
        entries[c.agent] = {"kernel": None, "source": f"{c.function.name()}.c",
                            "instructions": int(c.function.n_instructions()),
                            "io": c.function}
    body += ["", f"static const {fleet}_fn {fleet}_functions[{scn.agents}] = {{"]
    body += [f"  {prefix}agent_{i}," for i in range(1, scn.agents + 1)]
    body += ["};", "",
             f"{fleet}_fn {fleet}_agent(int id) {{",
             f"  return id >= 1 && id <= {scn.agents} ? {fleet}_functions[id - 1] : 0;", "}",
             ""]
    files[f"{fleet}.c"] = "\n".join(body)
    files[f"{fleet}.h"] = _fleet_header(scn, options, kset)
    with deferred():
        files["manifest.json"] = _manifest_text(_shared_manifest(scn, options, kset, entries,
                                                                 files))
    sources = [f"{k.name}" for k in kset.kernels] + [fleet] + [c.function.name()
                                                               for c in fallback]
    files["Makefile"] = _makefile(scn, sources, library_name(scn, options))
    stubs |= {c.agent: c for c in fallback}
    files["firmware_example.c"] = _firmware_example(scn, tuple(stubs[i] for i in sorted(stubs)))
    return GeneratedSet(options.folder(scn), files, tuple(fallback), options, key, kset)


@dataclass(frozen=True)
class _Named:
    """What _header reads of a function: its name."""

    text: str

    def name(self) -> str:
        return self.text


def _fleet_header(scn: Scenario, options: ExportOptions, kset: kernels.KernelSet) -> str:
    fleet = fleet_name(options)
    guard = f"EDGEFORM_{fleet.upper()}_H"
    prefix = options.prefix
    max_nbr = max(len(scn.graph.neighbours(i)) for i in range(1, scn.agents + 1))
    return "\n".join([
        f"/* {banner(scn)} */",
        "/* One image for the fleet: every agent's controller, selected by its id at start-up.",
        f"   {fleet}_agent(id) is agent_<id> (1 <= id <= {scn.agents}; a null pointer",
        "   otherwise), called like agent_<id> with the sizes of agent_<id>.h; the largest",
        f"   of them are the {fleet.upper()}_MAX_ macros. */",
        f"#ifndef {guard}", f"#define {guard}",
        "#ifndef casadi_real", f"#define casadi_real {options.real}", "#endif",
        "#ifndef casadi_int", "#define casadi_int long long int", "#endif",
        f"#define {fleet.upper()}_AGENTS {scn.agents}",
        f"#define {fleet.upper()}_KERNELS {len(kset.kernels)}",
        f"#define {fleet.upper()}_MAX_X_NBR {max(1, max_nbr * scn.order * scn.dim)}",
        f"typedef int (*{fleet}_fn)(const casadi_real** arg, casadi_real** res, "
        "casadi_int* iw, casadi_real* w, int mem);",
        f"{fleet}_fn {fleet}_agent(int id);",
        *[f"int {prefix}agent_{i}(const casadi_real** arg, casadi_real** res, casadi_int* iw, "
          "casadi_real* w, int mem);" for i in range(1, scn.agents + 1)],
        f"#endif /* {guard} */", ""])


def _shared_manifest(scn: Scenario, options: ExportOptions, kset: kernels.KernelSet,
                     entries: dict[int, dict], files: dict[str, str]) -> dict:
    """The manifest of layout "shared": every field of :func:`manifest`, and ``layout``,
    ``kernels`` and ``files_sha256`` (the files agents share); an agent's ``sha256`` lists its
    own files, its ``kernel`` and ``table_row`` name its structure (null: exported per agent)."""
    agents = []
    for i in range(1, scn.agents + 1):
        e = entries[i]
        f = e["io"]
        fname = f"{options.prefix}agent_{i}"
        own = [f"{fname}.h"] + ([e["source"]] if e["kernel"] is None else [])
        agents.append({
            "id": i, "function": fname, "source": e["source"], "header": f"{fname}.h",
            "neighbours": list(scn.graph.neighbours(i)),
            "edges": [k + 1 for k in scn.graph.used_edges(i)],
            "inputs": [{"name": nm, "size": int(f.nnz_in(k))} for k, nm in enumerate(INPUTS)],
            "outputs": [{"name": nm, "size": int(f.nnz_out(k))}
                        for k, nm in enumerate(OUTPUTS)],
            "work": {f"sz_{k.lower()}": v for k, v in (
                e.get("work") or work_sizes(files[f"{fname}.h"], fname)).items()},
            "instructions": e["instructions"],
            "sha256": {name: _sha256(files[name]) for name in own},
            "kernel": e["kernel"], "table_row": e.get("table_row"),
        })
    fleet = fleet_name(options)
    shared = [f"{k.name}.{x}" for k in kset.kernels for x in ("c", "h")] + [f"{fleet}.c",
                                                                            f"{fleet}.h"]
    return _manifest_head(scn, options, agents) | {
        "layout": "shared",
        "kernels": [{"name": k.name, "source": f"{k.name}.c", "header": f"{k.name}.h",
                     "agents": list(k.agents), "numbers": int(k.table.shape[1]),
                     "instructions": int(k.function.n_instructions()),
                     "structure": kernels.describe(k.key)} for k in kset.kernels],
        "fleet": {"source": f"{fleet}.c", "header": f"{fleet}.h",
                  "function": f"{fleet}_agent"},
        "files_sha256": {name: _sha256(files[name]) for name in shared},
    }
