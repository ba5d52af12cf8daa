"""The speed-accuracy report: every figure and table of the ladder and of where methods fail.

    make report             # docs/report.md and docs/figures/*.png
    make report QUICK=1     # a tiny ladder and the cached studies, into runs/report_quick/
    python scripts/report.py [--quick] [--out-dir DIR] [--rerun-ladder] [--workers 2]

Stages, each with its own progress bar; each reads its cached result and runs only
what is missing:

1. ``ladder``: the fidelity ladder (``scripts/ladder.py``). Cached summary: the shipped
   ``lpbf_env/data/ladder.json`` (``--quick``: the quick preset's, in the output
   directory); when it is missing (or ``--rerun-ladder``) the ladder runs with resume,
   so only the prints not on disk are printed. Draws the accuracy-cost charts and writes
   the ladder's table, the closed-loop consequence and :func:`lpbf_env.ladder.recommend`'s
   answer for every job.
2. ``stability map`` (``scripts/studies/stability_map.py``): the map redrawn from its JSON
   and its measured boundaries tabulated.
3. ``model limits`` (``scripts/studies/model_limits.py``): its verdicts.
4. ``controller failures`` (``scripts/studies/controller_failures.py``): method x shift.
5. ``controllers chart`` (``scripts/studies/controllers_chart.py``): redrawn.

A study whose JSON is missing runs (full report) or is reported missing (``--quick``,
which never starts a long study). The report is ``<out-dir>/report.md`` with its
figures in ``<out-dir>/figures`` (full: ``docs/report.md``, ``docs/figures``).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from lpbf_env import ladder as lad  # noqa: E402
from lpbf_env.io import atomic_write, utc_now  # noqa: E402

FIGURES = ROOT / "docs" / "figures"
"""Where the studies keep their JSON (the cache every stage reads)."""


def _module(rel: str):
    """A script of the repository imported by path (scripts are not a package)."""
    path = ROOT / rel
    spec = importlib.util.spec_from_file_location(path.stem, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


@dataclass
class Context:
    quick: bool
    out_dir: Path
    fig_dir: Path
    workers: int
    rerun_ladder: bool

    def rel(self, path: Path) -> str:
        """``path`` relative to the report's directory (for Markdown links)."""
        return str(Path(path).resolve().relative_to(self.out_dir.resolve()))


@dataclass(frozen=True)
class Study:
    """A study whose cached JSON (``docs/figures/<json_name>``) a report section is
    drawn from: its title, its script (run when the JSON is missing, never in a quick
    report, with ``args``) and ``render(ctx, doc)``, the section's body."""

    title: str
    script: str
    json_name: str
    render: Callable[[Context, dict], list[str]]
    args: tuple[str, ...] = ()

    def __call__(self, ctx: Context, bar: tqdm) -> str:
        path = FIGURES / self.json_name
        if not path.exists() and not ctx.quick:
            subprocess.run([sys.executable, str(ROOT / self.script), *self.args], check=True,
                           cwd=ROOT)
        if not path.exists():
            return f"## {self.title}\n\nmissing: run `python {self.script}`\n"
        body = self.render(ctx, json.loads(path.read_text()))
        bar.update()
        return "\n".join([f"## {self.title}", "", *body, ""])


THERMAL_REFERENCE = "thermal-packing-dx5"
"""The finest thermal rung: the judge of the thermal plant's own ladder (same prints)."""


def _ladder_section(ctx: Context, ladder: lad.Ladder, stem: str, title: str) -> list[str]:
    """Charts and tables of one ladder summary (figures ``<stem>_<metric>_cost.png``)."""
    charts = {}
    for metric in ("depth_layer", "depth_segment"):
        charts[metric] = lad.plot_ladder(ladder, ctx.fig_dir / f"{stem}_{metric}_cost.png",
                                         metric)
    raw = ladder.raw
    conf = raw.get("config", {})
    lines = [f"## {title} ({raw.get('preset', '?')} preset)", "",
             f"Reference: **{ladder.reference}**, {raw.get('reference_why', '')}.", "",
             f"Inputs {', '.join(conf.get('inputs', ['?']))}; geometries "
             f"{', '.join(conf.get('geometries', ['?']))}; seeds {raw.get('seeds', '?')}; "
             f"{raw.get('n_layers', '?')} layers per print; {raw.get('n_prints', '?')} of "
             f"{raw.get('n_prints_planned', '?')} prints. Aggregation: "
             f"{raw.get('aggregation', '?')}. Command: `{raw.get('command', '')}`; code "
             f"version {raw.get('code_version')}.",
             "", f"![accuracy against cost]({ctx.rel(charts['depth_layer'])})", "",
             f"![per-segment depth against cost]({ctx.rel(charts['depth_segment'])})", "",
             "Errors against the reference (RMS, 95 % interval over seeds); the last row is "
             "the reference against itself with another seed.", "",
             lad.markdown_table(ladder), ""]
    cl = {n: r["metrics"]["closed_loop"] for n, r in ladder.rungs.items()
          if "closed_loop" in r["metrics"]}
    if cl:
        lines += ["### What the accuracy is for: the MPC identified on a rung, on the reference",
                  "", "| rung the model was identified on | RMS depth error on the reference "
                  "(um) | seeds (stopped) | paired difference to the best (um) | theta range "
                  "identified (K) |", "| --- | --- | --- | --- | --- |"]
        for n, s in cl.items():
            th = s.get("identification", {}).get("theta_range_K", [float("nan")] * 2)
            vs = s.get("vs_best")
            vtxt = (f"{vs['diff'] * 1e6:+.2f} [{vs['diff_lo'] * 1e6:+.2f}, "
                    f"{vs['diff_hi'] * 1e6:+.2f}] against {vs['rung']}" if vs else "the best")
            lines.append(f"| {n} | {s['error'] * 1e6:.2f} [{s['lo'] * 1e6:.2f}, "
                         f"{s['hi'] * 1e6:.2f}] | {s['n']} ({s.get('stopped', 0)}) | {vtxt} | "
                         f"{th[0]:.0f}-{th[1]:.0f} |")
        lines.append("")
    lines += [f"### Which plant a job needs, judged against {ladder.reference} "
              "(`lpbf_env.ladder.recommend`)", "", lad.recommend_table(ladder), ""]
    return lines


def stage_ladder(ctx: Context, bar: tqdm) -> str:
    bar.total = 3
    run_dir = ctx.out_dir / "ladder_run" if ctx.quick else ROOT / "runs" / "ladder_full"
    summary = run_dir / "ladder.json" if ctx.quick else lad.DATA_FILE
    script = _module("scripts/ladder.py")
    if ctx.rerun_ladder or not summary.exists():
        script.main(["--preset", "quick" if ctx.quick else "full", "--run-dir", str(run_dir),
                     "--workers", str(ctx.workers), "--resume"]
                    + ([] if ctx.quick else ["--ship"]))
    bar.update()
    ladder = lad.load_ladder(summary)
    lines = _ladder_section(ctx, ladder, "ladder", "The fidelity ladder")
    bar.update()
    thermal = FIGURES / "ladder_thermal.json"
    if not ctx.quick and (ctx.rerun_ladder or not thermal.exists()) and run_dir.exists():
        inputs = ",".join(ladder.raw.get("config", {}).get("inputs", []))
        script.main(["--stages", "summary", "--run-dir", str(run_dir), "--reference",
                     THERMAL_REFERENCE, "--out", str(thermal)]
                    + (["--inputs", inputs] if inputs else []))
    if not ctx.quick and thermal.exists():
        lines += _ladder_section(ctx, lad.load_ladder(thermal), "ladder_thermal",
                                 "The thermal plant's own ladder (same prints)")
    bar.update()
    return "\n".join(lines)


def _stability(ctx: Context, doc: dict) -> list[str]:
    fig = ctx.fig_dir / "stability_map.png"
    _module("scripts/studies/stability_map.py").draw(doc["cells"], fig)
    lines = [f"![stability map]({ctx.rel(fig)})", "",
             "| integrator | dx (um) | plant's ratio | stable up to | first diverged | "
             "at the plant's ratio |", "| --- | --- | --- | --- | --- | --- |"]
    for integ, rows in doc["summary"].items():
        for dx in sorted(rows, key=float, reverse=True):
            r = rows[dx]
            if "failed" in r:
                lines.append(f"| {integ} | {dx} | | | | not posed: {r['failed'][:80]} |")
                continue
            lines.append(f"| {integ} | {dx} | {r['plant_ratio']:.3g} | {r['stable_up_to']} | "
                         f"{r['first_diverged']} | {r['status_at_plant_ratio']}, error "
                         f"{r['error_at_plant_ratio']:.2g} |")
    return lines


def _model_limits(ctx: Context, doc: dict) -> list[str]:
    return ["```", *doc["table"], "```"]


def _failures(ctx: Context, doc: dict) -> list[str]:
    return [_module("scripts/studies/controller_failures.py").markdown(doc["rows"])]


def _controllers_chart(ctx: Context, doc: dict) -> list[str]:
    fig = ctx.fig_dir / "controllers_chart.png"
    _module("scripts/studies/controllers_chart.py").draw(doc["rows"], fig)
    return [f"![controllers]({ctx.rel(fig)})"]


STAGES: dict[str, Callable[[Context, tqdm], str]] = {
    "ladder": stage_ladder,
    "stability map": Study("Stability map: where the integrators fail",
                           "scripts/studies/stability_map.py", "stability_map.json", _stability,
                           ("--resume",)),
    "model limits": Study("Where the models fail", "scripts/studies/model_limits.py",
                          "model_limits.json", _model_limits, ("--resume",)),
    "controller failures": Study("Where the controllers fail",
                                 "scripts/studies/controller_failures.py",
                                 "controller_failures.json", _failures),
    "controllers chart": Study("The controllers' chart", "scripts/studies/controllers_chart.py",
                               "controllers_chart.json", _controllers_chart),
}
"""The report's stages, in order."""



def main(argv: list[str] | None = None) -> Path:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=__doc__.split("\n\n", 1)[1])
    ap.add_argument("--quick", action="store_true", help="a tiny ladder, cached studies only")
    ap.add_argument("--out-dir", default=None,
                    help="default docs/ (runs/report_quick/ with --quick)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--rerun-ladder", action="store_true",
                    help="run the ladder (with resume) even where its summary exists")
    args = ap.parse_args(argv)
    out_dir = Path(args.out_dir or (ROOT / "runs" / "report_quick" if args.quick
                                    else ROOT / "docs"))
    fig_dir = out_dir / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    ctx = Context(args.quick, out_dir, fig_dir, args.workers, args.rerun_ladder)
    sections = []
    for name, fn in STAGES.items():
        with tqdm(desc=name, unit="step", total=1) as bar:
            sections.append(fn(ctx, bar))
    head = ["# Speed against accuracy: the report", "",
            "Generated by `make report`" + (" QUICK=1 (a tiny ladder: its numbers say "
                                             "nothing of the plants)" if args.quick else "")
            + f" on {utc_now()} from the cached runs; docs/ladder.md and "
            "docs/stability.md say how to read it.", ""]
    path = out_dir / "report.md"
    with atomic_write(path) as tmp:
        Path(tmp).write_text("\n".join(head + sections))
    print(f"wrote {path}")
    return path


if __name__ == "__main__":
    main()
