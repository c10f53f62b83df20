"""Write one experiment's results section from run folders (numbers copied from summary.json).

    python docs/results/summarize.py EXPERIMENT OUT.md RUN_DIR[:LABEL[:NOTE]] ...

For each run folder: its loss curve (copied next to OUT.md as images/<experiment>-<label>-loss.png),
final pull ratios, task metrics, seconds per iteration and total time, from ``summary.json`` and
``log.jsonl``; NOTE (optional) is printed under the run's heading (e.g. the machine and its load).
The paper's description of the outcome comes from PAPER below (Egg and Cylinder pages were
written by hand around their sections, so they have none here).
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

PAPER = {
    "reach": "The paper (section 5, Reach; Figures 4 and 5, first rows): the trunk bends and "
             "touches the red ball with its tip; snapshots at 0, 0.2 and 2 s; the loss falls "
             "and the three pull ratios settle over the gradient-descent iterations (plain GD, "
             "lr 0.1 in the paper's loss scale, constant pull ratios).",
    "avoid": "The paper (section 5, Avoidance; Figures 4 and 5, second rows): the trunk reaches "
             "the ball while staying out of the two cylinders placed on its way, with no contact "
             "forces, only the loss (equation 7, alpha = 0.7 found by trial and error); "
             "snapshots at 0, 0.2 and 2 s (plain GD, lr 1.0 in the paper's loss scale).",
}


def _fmt(v):
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, dict):
        return ", ".join(f"{k} {_fmt(x)}" for k, x in v.items())
    return str(v)


def _rounded(p):
    return [_rounded(v) for v in p] if isinstance(p, list) else round(p, 4)


def section(experiment: str, run: Path, label: str, note: str, images: Path) -> str:
    s = json.loads((run / "summary.json").read_text())
    info = json.loads((run / "run.json").read_text())
    images.mkdir(parents=True, exist_ok=True)
    loss_png = images / f"{experiment}-{label}-loss.png"
    shutil.copyfile(run / "plots" / "loss.png", loss_png)
    per_it = s["seconds_per_iteration"]
    total_iter = sum(per_it)
    lines = [f"## {experiment}, {label} variant", ""]
    if note:
        lines += [note, ""]
    lines += [
        f"Scene `{s['scene']}` ({info.get('variant') or 'full'} variant), {s['simulator']} "
        f"simulator, {s['renderer']} renderer, {s['objective']} objective, device "
        f"`{s['device']}`; optimizer {_fmt(s['optimizer'])}.", "",
        f"![loss]({images.name}/{loss_png.name})", "",
        "| quantity | value |", "| --- | --- |",
        f"| iterations | {s['iterations']} ({s['stopped']}) |",
        f"| loss, first -> final | {s['loss'][0]:.4g} -> {s['final']['loss']:.4g} |",
        f"| best loss (iteration) | {s['best']['loss']:.4g} ({s['best']['iteration']}) |",
        f"| final pull ratios | `{json.dumps(_rounded(s['final']['p']))}` |",
    ]
    for name, m in s["metrics"].items():
        for key, value in m.items():
            lines.append(f"| {name} {key} | {_fmt(value)} |")
    lines += [
        f"| seconds per iteration (mean, min, max) | {total_iter / len(per_it):.2f}, "
        f"{min(per_it):.2f}, {max(per_it):.2f} |",
        f"| seconds in iterations (sum) | {total_iter:.1f} |",
    ]
    if (run / "time.txt").is_file():
        measured = (run / "time.txt").read_text().strip()
        lines.append(f"| whole command (wall, user CPU) | {measured} |")
    lines += ["", f"Run folder files: `{run.name}/` ({len(s['files'])} files).", ""]
    return "\n".join(lines)


def main(argv):
    experiment, out = argv[0], Path(argv[1])
    parts = [f"# {experiment.capitalize()}: results", "", PAPER.get(experiment, ""), ""]
    for spec in argv[2:]:
        run, label, note = (spec.split(":", 2) + ["", ""])[:3]
        run = Path(run)
        parts.append(section(experiment, run, label or run.name, note, out.parent / "images"))
    out.write_text("\n".join(parts))


if __name__ == "__main__":
    main(sys.argv[1:])
