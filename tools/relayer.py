#!/usr/bin/env python3
"""Lay the flat package factorgraph_cal out in folders that show its architecture (a one-off step).

Run from the repository's root on a clean tree, then check and commit:

    python tools/relayer.py --check   # the table against the modules there are; changes nothing
    python tools/relayer.py           # break the cycles, git mv, rewrite imports, write the contract
    lint-imports                      # the layers, the cycles, factors free of factorgraph_cal

MODULES below is the architecture: each flat module and the folder (layer) it goes to. A module of
factorgraph_cal/ that the table does not name stops the script before it changes anything.
"""
from __future__ import annotations

import argparse
import ast
import re
import subprocess
import sys
from pathlib import Path

# ------------------------------------------------------------------------------------------------------
# The layers, top to bottom: each imports only from the layers below it ("a : b": one layer of two
# folders, which may import each other but not in a cycle). factors/ sits under all of them.
LAYERS = ["cli", "service", "paper", "design : report", "session", "calibration", "uncertainty", "graph", "files", "model"]

FOLDERS = {
    "service": "The HTTP service over incremental sessions, and its SQLite store.",
    "paper": "The paper's Tables 1 and 2 and Figures 4 and 5 reproduced, and the designed-experiment study.",
    "design": "Experiment design: the information each candidate pose adds, and the plan of poses to measure.",
    "report": "Readers of a calibration: the report and its figures, the cable-model check, certification.",
    "session": "Incremental calibration: iSAM2 sessions fed configurations one at a time.",
    "calibration": "The pipeline: problem, graph, LM, outliers, covariance, the Result, its validation and results.json.",
    "uncertainty": "What the data say about the parameters: information, covariance, consider term, identifiability.",
    "graph": "The factor graph of a problem: variables, keys, the parameters' layout, the gauge, LM backends.",
    "files": "The readers and writers of user files: robot.toml, measurement CSVs, CASPR, JSON rows, datasets.",
    "model": "The cable robot: geometry, inverse and forward kinematics, statics and tensions, measurements.",
}

# flat module -> its place under factorgraph_cal ("factors.x": the top-level package factors)
MODULES = {
    # model: the robot and what it measures, without GTSAM
    "units": "model.units",
    "rotations": "model.rotations",
    "chisquare": "model.chisquare",
    "blas": "model.blas",
    "robot": "model.robot",
    "kinematics": "model.kinematics",
    "feasibility": "model.feasibility",
    "measurements": "model.measurements",
    # measurement models the factors evaluate: numpy only, so they live beside the factors
    "pulleys": "factors.pulley_geometry",
    "catenary": "factors.catenary",
    # files
    "io": "files.io",
    "caspr": "files.caspr",
    "rows": "files.rows",
    "limits": "files.limits",
    "simulate": "files.simulate",  # Dataset.write saves robot.toml and the CSVs through files.io
    # graph
    "graph": "graph.factor_graph",
    "layout": "graph.layout",
    "gauge": "graph.gauge",
    "python_lm": "graph.python_lm",
    # uncertainty
    "information": "uncertainty.information",
    "consider": "uncertainty.consider",
    "covariance": "uncertainty.covariance",
    "pose_eliminated": "uncertainty.pose_eliminated",
    "identifiability": "uncertainty.identifiability",
    "nonlinearity": "uncertainty.nonlinearity",
    # calibration
    "pipeline": "calibration.pipeline",
    "solve": "calibration.solve",
    "level_start": "calibration.level_start",
    "tracker_frame": "calibration.tracker_frame",
    "validation": "calibration.validation",
    "diagnostics": "calibration.diagnostics",
    "results": "calibration.results",  # results.json is the Result on disk: beside it, above its covariance
    "trials": "calibration.trials",
    # session
    "incremental": "session.incremental",
    "session_admission": "session.admission",
    "session_data": "session.data",
    "session_estimate": "session.estimate",
    "session_graph": "session.isam2",
    "session_lifecycle": "session.lifecycle",
    "session_json": "session.json_doc",
    # report
    "report": "report.report",
    "report_worker": "report.worker",
    "notebook": "report.notebook",
    "cables": "report.cables",
    "certify": "report.certify",
    # design
    "design": "design.optimal",
    "plan": "design.plan",
    # paper
    "paper": "paper.tables",
    "design_study": "paper.design_study",
    "reproduce": "paper.reproduce",  # made below from paper.py
    # service
    "service": "service.app",
    "store": "service.store",
    # the command line
    "cli": "cli",
}

# ------------------------------------------------------------------------------------------------------
# Breaking the cycles and the upward imports. Each is small and keeps behaviour; each fails loudly when
# the code it names is not there as expected (then make it by hand: see the plan).

# top-level definitions moved from one flat module to another (a module not there yet is created)
MOVES = [
    # robot <-> feasibility: the tension distribution of many poses sits with least_total_tensions
    (("distributed_tensions",), "robot", "feasibility"),
    # consider <-> information: the σ of the cable residuals, which information needs, moves down to it
    (("cable_sigmas",), "consider", "information"),
    # results -> cables (a report reader) -> solve -> results: the cable models' names are a choice like --method
    (("MODELS",), "cables", "units"),
    # graph -> pose_eliminated: the Jacobi-scaled inverse graph's fallback uses moves down to graph
    (("CHOLESKY_FLOOR", "scaled_inverse"), "pose_eliminated", "graph"),
    # paper <-> design_study: reproduce-paper (which runs the study) leaves the tables it and the study read
    (("reproduce", "_reproduce"), "paper", "reproduce"),
]
NEW_MODULE_DOCS = {
    "reproduce": "reproduce-paper: the paper's tables, figures and designed-experiment study on the bundled data, in a folder.",
}

# names imported from a module that only re-exports them: imported from where they are defined
REDIRECTS = {("graph", "ANCHORS"): "layout", ("graph", "ATTACHMENTS"): "layout", ("graph", "ParameterLayout"): "layout"}


def break_cycles():
    """The edits MOVES cannot say: three methods through which a lower layer called a higher one, and the
    lazy factors/__init__.py that lets the model import measurement models from factors."""
    # graph -> pose_eliminated, python_lm: the cached covariance of a solved graph is an uncertainty function
    method_to_function("graph", "CalibrationGraph", "parameter_covariance", "pose_eliminated", "solution_covariance", "cg",
                       drop="from .pose_eliminated import covariance as numpy_covariance", rename=("numpy_covariance(", "covariance("),
                       imports=["from .graph import parameter_covariance"],
                       summary="The parameters' covariance at the solution ``values`` of the graph ``cg``, computed once per solution.")
    for path, n in (("factorgraph_cal/pipeline.py", 3), ("tests/test_pose_eliminated.py", 3)):
        replace(path, "cg.parameter_covariance(", "solution_covariance(cg, ", n)
    add_import("factorgraph_cal/pipeline.py", "from .pose_eliminated import solution_covariance")
    add_import("tests/test_pose_eliminated.py", "from factorgraph_cal.pose_eliminated import solution_covariance")
    # incremental -> plan: a session does not plan; the command line and the service call plan.next_best
    cut_method("incremental", "IncrementalCalibration", "next_best")
    replace("factorgraph_cal/cli.py", "        return session.next_best(k).to_json()",
            "        return next_best(session, k, target_sigma=session.target_sigma).to_json()")
    replace("factorgraph_cal/cli.py", "    from .design import DesignError\n\n    try:\n        return next_best(",
            "    from .design import DesignError\n    from .plan import next_best\n\n    try:\n        return next_best(")
    replace("factorgraph_cal/service.py", "return s.engine.next_best(count).to_json()",
            "return next_best(s.engine, count, target_sigma=s.engine.target_sigma).to_json()")
    replace("factorgraph_cal/service.py", "        from .design import DesignError\n\n        with use(sid) as s:",
            "        from .design import DesignError\n        from .plan import next_best\n\n        with use(sid) as s:")
    for k in (3, 1):
        replace("tests/test_next_best.py", f"session.next_best({k}, candidates=CANDIDATES)",
                f"next_best(session, {k}, target_sigma=session.target_sigma, candidates=CANDIDATES)")
    add_import("tests/test_next_best.py", "from factorgraph_cal.plan import next_best")
    # incremental <-> session_json: the session's JSON is read by session_json.estimate_json, not by a method
    cut_method("incremental", "IncrementalCalibration", "to_json")
    replace("factorgraph_cal/cli.py", "    from .incremental import IncrementalCalibration\n",
            "    from .incremental import IncrementalCalibration\n    from .session_json import estimate_json\n")
    replace("factorgraph_cal/cli.py", "doc = session.to_json()", "doc = estimate_json(session)")
    replace("factorgraph_cal/cli.py", "{**session.to_json(covariance=True),", "{**estimate_json(session, covariance=True),")
    replace("tests/test_incremental.py", 'session.to_json()["cables"]', 'estimate_json(session)["cables"]')
    add_import("tests/test_incremental.py", "from factorgraph_cal.session_json import estimate_json")
    # the model imports the measurement models from factors (pulley_geometry, catenary): factors/__init__.py
    # then imports its GTSAM factors on first use, so that the report (drawn without GTSAM) stays without it
    lazy_factors()
    replace("tests/test_cli.py", 'm.split(".")[0] in ("gtsam", "factors")', 'm.split(".")[0] == "gtsam"')
    replace("tests/test_cli.py", "m.split('.')[0] in ('gtsam', 'factors')", "m.split('.')[0] == 'gtsam'")
    leftovers(r"\.next_best\(|\.parameter_covariance\(\w+, \w+\)|\bsession\.to_json\(")  # callers merged since
    replace("docs/plan.md", "During a session, `IncrementalCalibration.next_best(k)`", "During a session, `next_best(session, k)`")


CONTRACT = '''
[tool.importlinter]
root_packages = ["factorgraph_cal", "factors"]
exclude_type_checking_imports = true  # annotations only: no import at run time

[[tool.importlinter.contracts]]
name = "layers: each imports only from the layers below it"
type = "layers"
containers = ["factorgraph_cal"]
layers = [LAYERS]
exhaustive = true

[[tool.importlinter.contracts]]
name = "factors imports nothing of factorgraph_cal"
type = "forbidden"
source_modules = ["factors"]
forbidden_modules = ["factorgraph_cal"]

[[tool.importlinter.contracts]]
name = "no import cycle between folders, nor between the modules of a folder"
type = "acyclic_siblings"
ancestors = ["factorgraph_cal", "factors"]
'''

# ------------------------------------------------------------------------------------------------------
ROOT = Path.cwd()
PKG = ROOT / "factorgraph_cal"


STARTED = False
"""Whether files have been changed yet: a stop after that leaves the tree half laid out."""


def fail(message: str):
    again = " (the tree is half changed: `git reset --hard && git clean -fd factorgraph_cal` before running again)"
    sys.exit(f"relayer: {message}{again if STARTED else ''}")


def git(*args: str) -> str:
    return subprocess.run(["git", *args], cwd=ROOT, check=True, capture_output=True, text=True).stdout


def new_name(module: str) -> str:
    """The absolute dotted name of a flat module after the move."""
    place = MODULES[module]
    return place if place.startswith("factors.") else f"factorgraph_cal.{place}"


def new_path(module: str) -> Path:
    return ROOT / (new_name(module).replace(".", "/") + ".py")


# ----------------------------------------------------------------------------------------- small edits
def replace(path: str, old: str, new: str, count: int = 1):
    p = ROOT / path
    text = p.read_text()
    if text.count(old) != count:
        fail(f"{path}: expected {count} × {old!r}, found {text.count(old)}: make this change by hand")
    p.write_text(text.replace(old, new))


def import_end(tree: ast.Module) -> int:
    """The line after which a new top-level import goes: the last top-level import, else the docstring."""
    last = 0
    for node in tree.body:
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            last = node.end_lineno
        elif last == 0 and isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant):
            last = node.end_lineno
    return last


def add_import(path: str, statement: str):
    p = ROOT / path
    text = p.read_text()
    if statement in text.splitlines():
        return
    lines = text.splitlines(keepends=True)
    tree = ast.parse(text)
    head = re.match(r"from (\S+) import ([\w, ]+)$", statement)
    for node in tree.body:  # a one-line import of the same module takes the names
        line = lines[node.lineno - 1].rstrip("\n")
        if head and isinstance(node, ast.ImportFrom) and node.lineno == node.end_lineno and re.fullmatch(
                rf"from {re.escape(head[1])} import [\w, ]+", line):
            lines[node.lineno - 1] = line + ", " + head[2] + "\n"
            p.write_text("".join(lines))
            return
    at = import_end(tree)
    after_future = at and lines[at - 1].startswith("from __future__")
    lines.insert(at, ("\n" if after_future else "") + statement + "\n")
    p.write_text("".join(lines))


def definition_span(tree: ast.Module, name: str, where: str) -> tuple[int, int]:
    """(first, last) line of the top-level definition of ``name``, decorators and its docstring included."""
    body = tree.body
    for i, node in enumerate(body):
        names = set()
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names = {node.name}
        elif isinstance(node, ast.Assign):
            names = {t.id for t in node.targets if isinstance(t, ast.Name)}
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            names = {node.target.id}
        if name in names:
            first = min([node.lineno] + [d.lineno for d in getattr(node, "decorator_list", [])])
            last = node.end_lineno
            nxt = body[i + 1] if i + 1 < len(body) else None
            if isinstance(node, (ast.Assign, ast.AnnAssign)) and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant):
                last = nxt.end_lineno  # the attribute's docstring
            return first, last
    fail(f"{where}: no top-level definition of {name}: make this move by hand")


def tidy(text: str) -> str:
    return re.sub(r"\n{4,}", "\n\n\n", text).rstrip("\n") + "\n"


def bound_names(tree) -> set[str]:
    """Names a piece of code binds itself: imports, arguments, assignments, definitions."""
    out = set()
    for n in ast.walk(tree):
        if isinstance(n, (ast.Import, ast.ImportFrom)):
            out |= {(a.asname or a.name).split(".")[0] for a in n.names}
        elif isinstance(n, ast.arg):
            out.add(n.arg)
        elif isinstance(n, ast.Name) and isinstance(n.ctx, ast.Store):
            out.add(n.id)
        elif isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            out.add(n.name)
    return out


def used_names(tree) -> set[str]:
    return {n.id for n in ast.walk(tree) if isinstance(n, ast.Name) and isinstance(n.ctx, ast.Load)}


def top_level_imports(tree: ast.Module) -> dict[str, str]:
    """local name -> the statement that binds it at the top of a module (flat layout: relative to it)."""
    out = {}
    for node in tree.body:
        if isinstance(node, ast.Import):
            for a in node.names:
                out[a.asname or a.name.split(".")[0]] = f"import {a.name}" + (f" as {a.asname}" if a.asname else "")
        elif isinstance(node, ast.ImportFrom) and node.module != "__future__":
            for a in node.names:
                source = "." * node.level + (node.module or "")
                out[a.asname or a.name] = f"from {source} import {a.name}" + (f" as {a.asname}" if a.asname else "")
    return out


def top_level_definitions(tree: ast.Module) -> set[str]:
    out = set()
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            out.add(node.name)
        elif isinstance(node, ast.Assign):
            out |= {t.id for t in node.targets if isinstance(t, ast.Name)}
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            out.add(node.target.id)
    return out


def imports_module(tree: ast.Module, module: str) -> bool:
    """Whether flat module code imports ``module`` of the package (anywhere in it)."""
    for n in ast.walk(tree):
        if isinstance(n, ast.ImportFrom) and n.level == 1:
            if n.module == module or (n.module is None and any(a.name == module for a in n.names)):
                return True
    return False


def move_definitions(names: tuple[str, ...], src: str, dst: str):
    """Move top-level definitions between flat modules; the imports they need go with them."""
    src_path, dst_path = PKG / f"{src}.py", PKG / f"{dst}.py"
    text = src_path.read_text()
    tree = ast.parse(text)
    lines = text.splitlines(keepends=True)
    spans = sorted(definition_span(tree, n, f"{src}.py") for n in names)
    moved = "\n\n".join("".join(lines[a - 1:b]) for a, b in spans)
    keep = [line for i, line in enumerate(lines, 1) if not any(a <= i <= b for a, b in spans)]
    rest = ast.parse("".join(keep))
    moved_tree = ast.parse(moved)
    src_imports, src_defined = top_level_imports(tree), top_level_definitions(tree) - set(names)
    dst_text = dst_path.read_text() if dst_path.exists() else f'"""{NEW_MODULE_DOCS[dst]}"""\nfrom __future__ import annotations\n\n'
    dst_tree = ast.parse(dst_text)
    dst_bound = set(top_level_imports(dst_tree)) | top_level_definitions(dst_tree)
    needed, from_src = [], []
    for name in sorted(used_names(moved_tree) - bound_names(moved_tree) - set(names) - dst_bound):
        if name in src_imports:
            needed.append(src_imports[name])
        elif name in src_defined:
            from_src.append(name)
    if from_src:
        needed.append(f"from .{src} import {', '.join(from_src)}")
    still = sorted(used_names(rest) & set(names))
    if still and (any(s.startswith(f"from .{src} ") for s in needed) or imports_module(moved_tree, src)):
        fail(f"moving {', '.join(names)} from {src}.py to {dst}.py: both would import each other ({', '.join(still)}); by hand")
    if any(s.startswith(f"from .{src} ") for s in needed) and imports_module(rest, dst):
        fail(f"moving {', '.join(names)}: {dst}.py would import {src}.py, which imports it; by hand")
    src_path.write_text(tidy("".join(keep)))
    if still:
        add_import(f"factorgraph_cal/{src}.py", f"from .{dst} import {', '.join(still)}")
    dst_path.write_text(tidy(dst_text) + "\n\n" + moved)
    for statement in needed:
        add_import(f"factorgraph_cal/{dst}.py", statement)
    dst_path.write_text(tidy(dst_path.read_text()))


def method_span(module: str, cls: str, method: str) -> tuple[list[str], int, int]:
    path = PKG / f"{module}.py"
    lines = path.read_text().splitlines(keepends=True)
    for node in ast.parse("".join(lines)).body:
        if isinstance(node, ast.ClassDef) and node.name == cls:
            for m in node.body:
                if isinstance(m, ast.FunctionDef) and m.name == method:
                    first = min([m.lineno] + [d.lineno for d in m.decorator_list])
                    while first - 1 > node.lineno and not lines[first - 2].strip():  # the blank line before it
                        first -= 1
                    return lines, first, m.end_lineno
    fail(f"{module}.py: no method {cls}.{method}: make this change by hand")


def cut_method(module: str, cls: str, method: str) -> str:
    lines, first, last = method_span(module, cls, method)
    (PKG / f"{module}.py").write_text("".join(lines[:first - 1] + lines[last:]))
    return "".join(lines[first - 1:last]).strip("\n") + "\n"


def method_to_function(module: str, cls: str, method: str, dst: str, name: str, self_name: str, drop: str, rename, imports,
                       summary: str):
    """A method that calls a higher layer becomes a function of that layer, taking the object first."""
    code = cut_method(module, cls, method)
    code = "\n".join(line[4:] for line in code.splitlines()) + "\n"
    code = re.sub(r'(:\n    """)[^\n]*\n', lambda m: m[1] + summary + "\n", code, count=1)  # the docstring's first line
    if drop not in code:
        fail(f"{module}.{cls}.{method}: no {drop!r} in it: make this change by hand")
    code = re.sub(rf"\n *{re.escape(drop)}\n(\s*\n)?", "\n", code)
    code = code.replace(rename[0], rename[1])
    code = re.sub(r"\bself\b", self_name, code)
    code = re.sub(rf"^def {method}\(", f"def {name}(", code)
    path = PKG / f"{dst}.py"
    path.write_text(tidy(path.read_text()) + "\n\n" + code)
    for statement in imports:
        add_import(f"factorgraph_cal/{dst}.py", statement)


def leftovers(pattern: str):
    """Calls of the methods removed above that the edits did not name (code merged since)."""
    found = [f"{path}:{i}" for path in git("ls-files", "*.py").splitlines() if path != "tools/relayer.py"
             for i, line in enumerate((ROOT / path).read_text().splitlines(), 1) if re.search(pattern, line)]
    if found:
        fail("calls of a removed method left (edit them as the others, see break_cycles): " + ", ".join(found))


def lazy_factors():
    """factors/__init__.py: its names imported on first use (PEP 562), as factorgraph_cal/__init__.py does."""
    path = ROOT / "factors/__init__.py"
    text = path.read_text()
    tree = ast.parse(text)
    exports, kept = {}, []
    for node in tree.body:
        if isinstance(node, ast.ImportFrom) and node.level == 1 and not any(a.asname for a in node.names):
            exports.setdefault(node.module, []).extend(a.name for a in node.names)
        elif isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant) or (
                isinstance(node, ast.Assign) and [getattr(t, "id", None) for t in node.targets] == ["__all__"]):
            kept.append(ast.get_source_segment(text, node))
        else:
            fail(f"factors/__init__.py line {node.lineno}: not an import of its modules; make it lazy by hand")
    table = "\n".join(f"    {m!r}: ({', '.join(map(repr, names))}{',' * (len(names) == 1)}),"
                      for m, names in exports.items()).replace("'", '"')
    path.write_text(f'''{kept[0]}
import importlib

_EXPORTS = {{
{table}
}}
"""Module (in this package) → the names it provides, imported on first use: the measurement models beside
them (numpy only) are imported by factorgraph_cal's model without GTSAM."""

_MODULE_OF = {{name: module for module, names in _EXPORTS.items() for name in names}}

{kept[1] if len(kept) > 1 else "__all__ = sorted(_MODULE_OF)"}


def __getattr__(name: str):
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module {{__name__!r}} has no attribute {{name!r}}")
    value = getattr(importlib.import_module(f".{{module}}", __name__), name)
    globals()[name] = value  # later look-ups skip this function
    return value
''')


# ----------------------------------------------------------------------------------- import rewriting
def moved_to(module: str, name: str) -> str:
    """The flat module a name of ``module`` is imported from after the moves and redirects."""
    for names, src, dst in MOVES:
        if src == module and name in names:
            return dst
    return REDIRECTS.get((module, name), module)


def public_names() -> set[str]:
    tree = ast.parse((PKG / "__init__.py").read_text())
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "_EXPORTS" for t in node.targets):
            return {n for v in ast.literal_eval(node.value).values() for n in v}
    return set()


def relative(package: str, target: str) -> str:
    """``target`` as a relative import from a module of ``package``."""
    f, t = package.split("."), target.split(".")
    if f[0] != t[0]:
        return target  # another top-level package (factors): absolute
    common = 0
    while common < min(len(f), len(t)) and f[common] == t[common]:
        common += 1
    return "." * (len(f) - common + 1) + ".".join(t[common:])


def alias(name: str, local: str) -> str:
    return name if name == local else f"{name} as {local}"


def rewrite_import(node: ast.ImportFrom, old_package: str | None, new_module: str | None, public: set[str]):
    """The statement(s) replacing ``node``: a list of (module, [alias text]) or None when unchanged."""
    if node.level and old_package is None:
        return None
    if node.level:
        base = old_package.split(".")[:len(old_package.split(".")) - node.level + 1]
        absolute = ".".join(base + ([node.module] if node.module else []))
    else:
        absolute = node.module or ""
    groups: dict[str, list[str]] = {}
    if absolute == "factorgraph_cal":
        for a in node.names:
            if a.name in MODULES and (node.level or a.name not in public):  # a module, not the API's function of its name
                parent, leaf = new_name(a.name).rsplit(".", 1)
                groups.setdefault(parent, []).append(alias(leaf, a.asname or a.name))
            else:
                groups.setdefault(absolute, []).append(alias(a.name, a.asname or a.name))
    elif absolute.startswith("factorgraph_cal."):
        old = absolute.split(".", 1)[1]
        if old not in MODULES:
            fail(f"an import of {absolute}, which the table does not name")
        for a in node.names:
            target = new_name(moved_to(old, a.name))
            if target != new_module:  # an import of the module's own name (a definition moved into it) goes
                groups.setdefault(target, []).append(alias(a.name, a.asname or a.name))
    else:
        return None
    return [(m, names) for m, names in groups.items()]


def python_edits(text: str, old_package: str | None, new_package: str | None, new_module: str | None, public: set[str]):
    """(start, end, replacement) of every from-import to rewrite, and the spans of all from-imports."""
    tree = ast.parse(text)
    starts = [0]
    for line in text.splitlines(keepends=True):
        starts.append(starts[-1] + len(line))
    lines = text.splitlines(keepends=True)
    offset = lambda line, col: starts[line - 1] + len(lines[line - 1].encode()[:col].decode())  # ast counts UTF-8 bytes
    edits, spans = [], []
    for node in ast.walk(tree):
        if not isinstance(node, ast.ImportFrom):
            continue
        a, b = offset(node.lineno, node.col_offset), offset(node.end_lineno, node.end_col_offset)
        spans.append((a, b))
        groups = rewrite_import(node, old_package, new_module, public)
        if groups is None:
            continue
        indent = " " * node.col_offset
        if not groups:  # nothing left to import: the line goes (a trailing comment with it)
            line_start, line_end = starts[node.lineno - 1], starts[node.end_lineno]
            edits.append((line_start, line_end, ""))
            continue
        out = []
        for module, names in groups:
            source = relative(new_package, module) if node.level and new_package else module
            out.append((source, names))
        segment = text[a:b]
        if len(out) == 1:
            head = re.match(r"from\s+(\.*[\w.]*)\s+import\s", segment)
            same_names = [alias(x.name, x.asname or x.name) for x in node.names] == out[0][1]
            if same_names:
                edits.append((a + head.start(1), a + head.end(1), out[0][0]))
                continue
        edits.append((a, b, f"\n{indent}".join(f"from {m} import {', '.join(n)}" for m, n in out)))
    return edits, spans


def text_edits(text: str, skip, public: set[str]):
    """Dotted and path references to the flat modules (strings, comments, docs, `import x.y`)."""
    names = "|".join(sorted(MODULES, key=len, reverse=True))
    edits = []
    moved = {(src, n): dst for names_, src, dst in MOVES for n in names_}
    pattern = re.compile(rf"(?<![\w.])factorgraph_cal([./])({names})\b(\.py\b|\.\w+)?|(?<![\w.])from factorgraph_cal import (\w+)(?: as (\w+))?\b")
    for m in pattern.finditer(text):
        if any(a <= m.start() < b for a, b in skip):
            continue
        if m.group(4):  # `from factorgraph_cal import x` inside a string
            module = m.group(4)
            if module not in MODULES or module in public:
                continue
            parent, leaf = new_name(module).rsplit(".", 1)
            edits.append((m.start(), m.end(), f"from {parent} import {alias(leaf, m.group(5) or module)}"))
            continue
        sep, module, tail = m.group(1), m.group(2), m.group(3) or ""
        if sep == "/":
            if tail != ".py":
                continue
            edits.append((m.start(), m.end(), str(new_path(module).relative_to(ROOT))))
        else:
            attribute = tail[1:]
            target = moved.get((module, attribute), module) if attribute else module
            edits.append((m.start(), m.end(), new_name(target) + tail))
    return edits


def file_edits(path: str, text: str, deeper: int):
    """A module that moves ``deeper`` folders down finds the repository's files one parent further up."""
    if not deeper:
        return []
    pattern = re.compile(r"Path\(__file__\)(\.resolve\(\))?\.parents\[(\d+)\]")
    if len(pattern.findall(text)) != text.count("__file__"):
        fail(f"{path}: uses __file__ other than Path(__file__).resolve().parents[n]: it moves {deeper} folder down; by hand")
    return [(m.start(2), m.end(2), str(int(m[2]) + deeper)) for m in pattern.finditer(text)]


def apply(text: str, edits) -> str:
    for a, b, new in sorted(edits, reverse=True):
        text = text[:a] + new + text[b:]
    return text


def exports_edits(text: str):
    """factorgraph_cal/__init__.py: the keys of _EXPORTS (modules imported by importlib) take the new places."""
    tree = ast.parse(text)
    lines = text.splitlines(keepends=True)
    starts = [0]
    for line in lines:
        starts.append(starts[-1] + len(line))
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "_EXPORTS" for t in node.targets):
            out = []
            for key, value in zip(node.value.keys, node.value.values):
                module = key.value
                for name in ast.literal_eval(value):
                    if moved_to(module, name) != module:
                        fail(f"__init__.py: {name} of _EXPORTS moves from {module}: move it there by hand")
                if MODULES[module].startswith("factors."):
                    fail(f"__init__.py: _EXPORTS names {module}, which leaves the package")
                a = starts[key.lineno - 1] + key.col_offset
                out.append((a, starts[key.end_lineno - 1] + key.end_col_offset, repr(MODULES[module]).replace("'", '"')))
            return out
    fail("__init__.py: no _EXPORTS table")


def layout_page(present):
    """docs/layout.md: the rows of the flat modules give way to one row per folder, top layer first."""
    page = ROOT / "docs/layout.md"
    if not page.exists():
        return
    lines = page.read_text().splitlines()
    if "| path | what |" not in lines:
        fail("docs/layout.md: no '| path | what |' table to rewrite: write its folders by hand")
    start = lines.index("| path | what |") + 2
    end = start
    while end < len(lines) and lines[end].startswith("|"):
        end += 1
    kept = [row for row in lines[start:end] if not row.startswith("| `factorgraph_cal/") or row.startswith("| `factorgraph_cal/cli.py`")]
    rows = []
    for layer in LAYERS:
        for folder in layer.split(" : "):
            if folder in FOLDERS:
                modules = ", ".join(f"`{new_name(m).rsplit('.', 1)[1]}`" for m in MODULES
                                    if MODULES[m].split(".")[0] == folder and m in present)
                rows.append(f"| `factorgraph_cal/{folder}/` | {FOLDERS[folder].rstrip('.')} ({modules}) |")
            else:
                rows += [row for row in kept if row.startswith(f"| `factorgraph_cal/{folder}.py`")]
    beside = ", ".join(f"`{new_name(m).split('.')[1]}`" for m in present if MODULES[m].startswith("factors."))
    rows += [row[:-2] + f"; beside them, the measurement models they evaluate ({beside}) |" if row.startswith("| `factors/` |") and beside
             else row for row in kept if not row.startswith("| `factorgraph_cal/")]
    note = ("Each folder is a layer and imports only from the layers below it, as listed here from the top; "
            "`factors/` imports nothing of `factorgraph_cal` (the import-linter contract in pyproject.toml, run by `make test`).")
    page.write_text("\n".join(lines[:start - 2] + [note, ""] + lines[start - 2:start] + rows + lines[end:]) + "\n")


# ------------------------------------------------------------------------------------------- the steps
def inventory() -> list[str]:
    present = sorted(p.stem for p in PKG.glob("*.py") if p.stem != "__init__")
    folders = sorted(p.name for p in PKG.iterdir() if (p / "__init__.py").exists())
    if folders:
        fail(f"factorgraph_cal/ already has folders ({', '.join(folders)}): laid out already?")
    made = {dst for _, _, dst in MOVES} - set(present)
    unmapped = sorted(set(present) - set(MODULES))
    if unmapped:
        fail("modules the table does not place: " + ", ".join(unmapped) + ". Add each to MODULES in tools/relayer.py "
             "(in the lowest layer whose modules it imports and above every module that imports it), then run again.")
    for module, place in MODULES.items():
        top = place.split(".")[0]
        if top not in FOLDERS and place not in ("cli",) and top != "factors":
            fail(f"{module} -> {place}: {top} is no folder of FOLDERS")
    places = list(MODULES.values())
    if len(set(places)) != len(places):
        fail("two modules go to the same place")
    gone = sorted(set(MODULES) - set(present) - made)
    for module in gone:
        print(f"relayer: {module}.py is not there (deleted?): skipped")
    return present


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="only check the table against the modules there are")
    args = parser.parse_args()
    if not (PKG / "__init__.py").exists():
        fail("run from the repository's root")
    present = inventory()
    if args.check:
        width = max(map(len, present))
        for module in present:
            print(f"{module:{width}}  ->  {new_name(module)}")
        print(f"relayer: the table places all {len(present)} modules")
        return
    if git("status", "--porcelain").strip():
        fail("the work tree has changes: commit or stash them first")

    global STARTED
    STARTED = True
    break_cycles()
    for names, src, dst in MOVES:
        move_definitions(names, src, dst)
    present = sorted(p.stem for p in PKG.glob("*.py") if p.stem != "__init__")
    layout_page(present)

    public = public_names()
    tracked = [p for p in git("ls-files").splitlines() if (ROOT / p).is_file()]
    untracked_new = [f"factorgraph_cal/{m}.py" for m in present if f"factorgraph_cal/{m}.py" not in tracked]
    texts = {}
    for path in tracked + untracked_new:
        if path == "tools/relayer.py" or not re.search(r"(\.(py|md|ipynb|toml|ya?ml|cfg|txt|sh)|Makefile)$", path):
            continue
        text = (ROOT / path).read_text()
        skip, edits = [], []
        if path.endswith(".py"):
            parts = path[:-3].split("/")
            old_package = new_package = new_module = None
            if parts[0] == "factorgraph_cal" and len(parts) == 2:
                old_package = "factorgraph_cal"
                if parts[1] == "__init__":
                    new_package = "factorgraph_cal"
                    edits += exports_edits(text)
                else:
                    new_module = new_name(parts[1])
                    new_package = new_module.rsplit(".", 1)[0]
                    edits += file_edits(path, text, len(new_module.split(".")) - 2)
            elif parts[0] == "factors":
                old_package = new_package = "factors"
                new_module = ".".join(parts)
            imports, skip = python_edits(text, old_package, new_package, new_module, public)
            edits += imports
        edits += text_edits(text, skip, public)
        if edits:
            texts[path] = apply(text, edits)

    for folder, doc in FOLDERS.items():
        (PKG / folder).mkdir(exist_ok=True)
        (PKG / folder / "__init__.py").write_text(f'"""{doc}"""\n')
    git("add", *untracked_new, *[f"factorgraph_cal/{f}/__init__.py" for f in FOLDERS])
    for module in present:
        old = f"factorgraph_cal/{module}.py"
        new = str(new_path(module).relative_to(ROOT))
        if new != old:
            git("mv", old, new)
        if old in texts:
            texts[new] = texts.pop(old)
    for path, text in texts.items():
        (ROOT / path).write_text(text)

    pyproject = (ROOT / "pyproject.toml").read_text()
    old_packages = 'packages = ["factorgraph_cal", "factors"]'
    if old_packages not in pyproject:
        fail("pyproject.toml: no [tool.setuptools] packages line to widen to the folders")
    pyproject = pyproject.replace(old_packages, 'packages = ["factorgraph_cal", "factors", ' + ", ".join(
        f'"factorgraph_cal.{f}"' for f in FOLDERS) + "]")
    pyproject = re.sub(r'(test = \["pytest>=8",)', r'\1 "import-linter>=2.18",', pyproject, count=1)
    if "import-linter" not in pyproject:
        fail("pyproject.toml: no test extras to add import-linter to")
    layers = ", ".join(f'"{layer}"' for layer in LAYERS)
    (ROOT / "pyproject.toml").write_text(pyproject.rstrip("\n") + "\n" + CONTRACT.replace("[LAYERS]", f"[{layers}]"))
    replace("Makefile", "test: install\n\t$(BIN)/python -m pytest", "test: install\n\t$(BIN)/lint-imports\n\t$(BIN)/python -m pytest")
    git("add", "-A")
    print(f"relayer: {len(present)} modules in {len(FOLDERS)} folders; {len(texts)} files rewritten. Now: lint-imports, the tests, "
          "then commit")


if __name__ == "__main__":
    main()
