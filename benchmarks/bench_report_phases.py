"""Where `calibrate`'s report spends its time once the results exist: matplotlib's import and the four
figures, in CPU time (time.process_time) of fresh interpreters, which other jobs of a shared machine
disturb less than wall time.

    python benchmarks/bench_report_phases.py [--processes 5] [--section TITLE]

- The import, after `import gtsam, numpy` and the solver's modules (what the report worker has when it
  is forked): matplotlib.figure, mplot3d and report.py imported plainly, and by
  report_worker.import_matplotlib (without the docstrings of the artists' set()), alternating.
- The figures (report.FIGURES on the bundled data's results), in separate interpreters for each
  variant: as drawn ("full"), the PNG not encoded ("draw only": the Agg canvas drawn), nothing drawn
  ("artists only": the figures and their artists made), every Text's draw skipped ("no text"); so
  encoding = full − draw only, Agg drawing = draw only − artists only, text = full − no text.
- First use: the four figures drawn twice in one interpreter, and once after a warm-up (a small figure
  with a log axis, a legend, rotated text and a 3-D axes, saved as PNG): a first-use cost would show
  as a first pass slower than the second, or than the pass after the warm-up.
Medians over --processes interpreters per variant.
"""
from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from results import write_section

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "data" / "reelax8"

IMPORT = """import sys, time
import gtsam, numpy, factorgraph_cal.calibration.solve
from factorgraph_cal.report import worker as report_worker
t = time.process_time()
if sys.argv[1] == "light":
    report_worker.import_matplotlib()
else:
    import matplotlib.figure, mpl_toolkits.mplot3d
from factorgraph_cal.report import report
print(time.process_time() - t)
"""

FIGURES = """import gc, sys, time
from factorgraph_cal.report import worker as report_worker
report_worker.import_matplotlib()
import gtsam, numpy
from factorgraph_cal.report import report
from factorgraph_cal.calibration.results import load_results
doc = load_results(sys.argv[1])
gc.freeze()
variant = sys.argv[2]
if variant == "draw only":
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    def png_bytes(fig, tight=True):
        fig.dpi = 110
        FigureCanvasAgg(fig).draw()
        return b""
    report.png_bytes = png_bytes
elif variant == "artists only":
    report.png_bytes = lambda fig, tight=True: b""
elif variant == "no text":
    import matplotlib.text
    matplotlib.text.Text.draw = lambda self, renderer: None
elif variant == "after a warm-up":
    fig, ax = report._figure(2, 2, 0.3, 0.1, 0.3, 0.1, nrows=1, ncols=1)
    ax.set_yscale("log"); report._decades(ax); ax.plot([1, 2], [1, 10], "o-", label="x"); ax.legend(fontsize=8)
    ax.set_title("warm-up σ×", fontsize=10); ax.text(0.5, 0.5, "a1.x", rotation=90, fontsize=6)
    f3, _ = report._figure(2, 2, 0, 0, 0.1, 0.1)
    f3.add_subplot(projection="3d").scatter([0], [0], [0])
    report.png_bytes(fig, tight=False); report.png_bytes(f3, tight=False)
passes = []
for _ in range(2 if variant == "full" else 1):
    each = []
    for name in report.FIGURES:
        t = time.process_time()
        getattr(report, name)(doc)
        each.append(time.process_time() - t)
    passes.append(each)
print(" ".join(",".join(f"{x:.5f}" for x in each) for each in passes))
"""
VARIANTS = ("full", "draw only", "artists only", "no text", "after a warm-up")


def run(code: str, *args: str) -> str:
    out = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, cwd=tempfile.gettempdir())
    if out.returncode != 0:
        raise SystemExit(out.stderr[-800:])
    return out.stdout.strip().splitlines()[-1]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--processes", type=int, default=5, help="fresh interpreters per variant")
    ap.add_argument("--section", default="Report: where its time goes once the results exist (CPU)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-report-") as tmp:
        folder = Path(tmp) / "results"
        code = ("import sys; from factorgraph_cal.cli import main; sys.exit(main(['calibrate', "
                f"{str(DATA / 'robot.toml')!r}, {str(DATA / 'measurements.csv')!r}, '--no-report', '--out', {str(folder)!r}]))")
        subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, cwd=tmp)
        imports = {"plain": [], "light": []}
        figures: dict[str, list[list[list[float]]]] = {v: [] for v in VARIANTS}
        for _ in range(args.processes):  # round robin: each round sees the same load on every variant
            for how in imports:
                imports[how].append(float(run(IMPORT, how)))
            for variant in VARIANTS:
                figures[variant].append([[float(x) for x in p.split(",")] for p in run(FIGURES, str(folder), variant).split()])
    ms = lambda x: f"{1e3 * x:.0f} ms"  # noqa: E731
    med = statistics.median

    def per_figure(variant, pass_=0):
        return [med(p[pass_][i] for p in figures[variant]) for i in range(4)]

    full, second = per_figure("full"), per_figure("full", 1)
    draw, artists, no_text, warm = per_figure("draw only"), per_figure("artists only"), per_figure("no text"), per_figure("after a warm-up")
    names = ["robot (3-D)", "correlation", "residuals", "displacements"]
    rows = ["| figure | as drawn | artists made | Agg drawing | PNG encoding | of which text | drawn again | after a warm-up |",
            "|---|---|---|---|---|---|---|---|"]
    for i, name in enumerate(names + ["all four"]):
        pick = (lambda v: v[i]) if i < 4 else sum  # noqa: E731
        rows.append(f"| {name} | {ms(pick(full))} | {ms(pick(artists))} | {ms(pick(draw) - pick(artists))} | "
                    f"{ms(pick(full) - pick(draw))} | {ms(pick(full) - pick(no_text))} | {ms(pick(second))} | {ms(pick(warm))} |")
    body = f"""
CPU time (time.process_time) in fresh interpreters, median of {args.processes} per variant, round robin.

**matplotlib's import** in the report worker (after `import gtsam, numpy` and the solver's modules):
plain `import matplotlib.figure, mpl_toolkits.mplot3d` and report.py {ms(med(imports['plain']))};
`report_worker.import_matplotlib()` (without the docstrings and signatures matplotlib writes at import
for the set() of each of its ~100 Artist classes) {ms(med(imports['light']))}.

**The four figures** of the bundled data's report (`calibrate data/reelax8 --no-report`, then
report.FIGURES on its results.json), after import_matplotlib: "artists made": the figure functions
with the PNG not drawn; "Agg drawing": the canvas drawn, less that; "PNG encoding": Pillow at
compress_level 1, the rest of savefig; "of which text": what skipping every Text's draw saves (its
layout and glyphs); "drawn again": the same figures a second time in the same interpreter; "after a
warm-up": drawn first after a small figure with a log axis, a legend, rotated text and a 3-D axes
was saved as PNG (the warm-up not counted). A first-use cost (fonts, the canvas, the PNG writer,
mathtext, mplot3d) would make the first pass slower than these two.

""" + "\n".join(rows)
    write_section(args.section, body)
    print(body)


if __name__ == "__main__":
    main()
