"""Operation count of the generated RHS (issue 9): by kind and by section, source and object code.

Usage::

    python tests/benchmarks/rhs_ops.py 8                              # chain of 8 links (bench_scale.build_chain)
    python tests/benchmarks/rhs_ops.py robots/mobile_manipulator.bg   # a .bg model

Writes ``generate_c(system, jacobian=False)`` to a temporary folder and prints

* a source count of ``bg_derivatives`` and its chunk functions by section
  (kinematics before the first algebraic loop, the loop's residual at the
  guess, the tangents of the Newton matrix, the matrix fill, the LU call,
  the back substitution after it, which the compiler drops when nothing
  reads it).  Numeric constants are followed through copies, so products by
  a variable holding 0 (``mul by 0``), by +-1 and sums with 0 are counted
  apart; ``load/store G|V|w`` are reads and writes of the work memory.
* the object code of the same functions compiled with the backend's flags
  for the program's size (``objdump -dr``): scalar and packed multiplies
  and adds, divisions, libm calls (``sincos`` is gcc's merge of a ``sin``
  and a ``cos`` of one argument in one function), loads and stores.
"""
from __future__ import annotations

import collections
import re
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

NUM = r"-?\d+\.\d*(?:e[-+]?\d+)?"
TOK = re.compile(r"[A-Za-z_][A-Za-z_0-9]*(?:\[[^\]]*\])?|\d+\.\d*(?:e[-+]?\d+)?|\d+|[-+*/(),]")
LIBM = ("sin", "cos", "sqrt", "pow", "exp", "tan", "atan2", "fabs", "log")


def source_counts(src: str) -> collections.Counter:
    funcs = re.findall(r"\n(?:BG__HIDDEN )?int (bg_derivatives|bg__derivatives_\d+)\(double t[^)]*\)\n\{(.*?)\n\}",
                       src, re.S)
    const: dict = {}
    out: collections.Counter = collections.Counter()
    section = "kinematics"

    def val(t):
        if t is None:
            return None
        if re.fullmatch(NUM, t):
            return float(t)
        return const.get(t)

    for _, body in funcs:
        for line in body.splitlines():
            s = line.strip()
            if s.startswith("/* block"):
                section = "loop residual at the guess"
                continue
            if "bg_lu_solve" in s:
                out[("LU", "calls")] += 1
                section = "back substitution"
                continue
            m = re.match(r"(?:const double |double )?([A-Za-z_][A-Za-z_0-9]*(?:\[[^\]]*\])?)\s*(-=|\+=|=)\s*(.*);$", s)
            if not m:
                continue
            lhs, op, rhs = m.groups()
            if lhs.startswith("r_["):
                section = "Newton matrix tangents"
            if lhs.startswith("J0_") and section == "Newton matrix tangents":
                section = "matrix fill"
            if op == "=" and re.fullmatch(NUM, rhs):
                const[lhs] = float(rhs)
                out[(section, "constant definitions")] += 1
                continue
            if op == "=" and re.fullmatch(r"-?[A-Za-z_][A-Za-z_0-9]*", rhs) and rhs.lstrip("-") in const:
                const[lhs] = -const[rhs[1:]] if rhs.startswith("-") else const[rhs]
                continue
            const.pop(lhs, None)
            toks = TOK.findall(rhs)
            for i, t in enumerate(toks):
                prev = toks[i - 1] if i else None
                nxt = toks[i + 1] if i + 1 < len(toks) else None
                if t == "*":
                    a = val(prev) if prev != ")" else None
                    b = val(nxt) if nxt != "(" else None
                    kind = "mul by 0" if 0.0 in (a, b) else "mul by +-1" if {a, b} & {1.0, -1.0} else "mul"
                    out[(section, kind)] += 1
                elif t == "/":
                    out[(section, "div")] += 1
                elif t in "+-" and prev is not None and prev not in "(,*/+-":
                    out[(section, "add of 0" if 0.0 in (val(prev), val(nxt) if nxt != "(" else None) else "add/sub")] += 1
                elif t in LIBM:
                    out[(section, t)] += 1
                elif t.startswith(("work[", "V[", "G[")):
                    out[(section, "load " + t[0])] += 1
            if op in ("-=", "+="):
                out[(section, "add/sub")] += 1
            if lhs.startswith(("work[", "V[", "G[")):
                out[(section, "store " + lhs[0])] += 1
    return out


def object_counts(dis: str) -> collections.Counter:
    out: collections.Counter = collections.Counter()
    for f in re.split(r"\n(?=[0-9a-f]+ <)", dis):
        m = re.match(r"[0-9a-f]+ <([^>]+)>", f)
        if not m or not m.group(1).startswith(("bg_derivatives", "bg__derivatives")) or "batch" in m.group(1):
            continue
        for line in f.splitlines()[1:]:
            if "R_X86_64_PLT32" in line:
                sym = line.split()[-1].split("-")[0]
                if not sym.startswith("bg_"):
                    out["call " + sym] += 1
                continue
            parts = line.split("\t")
            if len(parts) < 2 or not parts[1].split():
                continue
            ins = parts[1].split()
            op, args = ins[0], (ins[1] if len(ins) > 1 else "")
            kind = {"mulsd": "mul", "mulpd": "mul (packed, 2 each)", "addsd": "add/sub", "subsd": "add/sub",
                    "addpd": "add/sub (packed)", "subpd": "add/sub (packed)", "divsd": "div", "sqrtsd": "sqrt",
                    "xorpd": "negation"}.get(op)
            if kind:
                out[kind] += 1
            elif op.startswith("mov") and ("sd" in op or "pd" in op or op == "movq") and "(" in args:
                out["store" if "(" in args.split(",")[-1] else "load"] += 1
            out["instructions"] += 1
    return out


def main() -> None:
    from bench_scale import build_chain, build_file

    from bondgraph.causality import assign_causality
    from bondgraph.codegen import c as cgen
    from bondgraph.equations import derive_equations

    which = sys.argv[1]
    model = build_chain(int(which)) if which.isdigit() else build_file(which)
    system = derive_equations(assign_causality(model))
    src = cgen.generate_c(system, jacobian=False)
    counts = source_counts(src)
    sections = list(dict.fromkeys(s for s, _ in counts))
    kinds = sorted({k for _, k in counts})
    print(f"{which}: {len(system.states)} states, {src.count(chr(10))} C lines, "
          f"loops {[b.size for b in system.blocks]} tears")
    print("| source | " + " | ".join(sections) + " | total |")
    print("| --- " * (len(sections) + 2) + "|")
    for k in kinds:
        row = [counts[(s, k)] for s in sections]
        print(f"| {k} | " + " | ".join(str(r) for r in row) + f" | {sum(row)} |")
    n_st = cgen._count_statements(system)
    units = cgen.split_units(src)
    flags = cgen.compiler_command(n_st, src.count("\n") if len(units) > 1 else None)
    with tempfile.TemporaryDirectory() as tmp:
        c, o = Path(tmp) / "m.c", Path(tmp) / "m.o"
        c.write_text(src)
        cmd = [f for f in flags if f not in ("-shared",)] + ["-c", str(c), "-o", str(o)]
        subprocess.run(cmd, check=True)
        dis = subprocess.run(["objdump", "-dr", "--no-show-raw-insn", str(o)], check=True,
                             capture_output=True, text=True).stdout
    obj = object_counts(dis)
    print(f"object code ({' '.join(f for f in flags if f.startswith('-O') or f.startswith('-f'))}): "
          + ", ".join(f"{k} {v}" for k, v in sorted(obj.items())))


if __name__ == "__main__":
    main()
