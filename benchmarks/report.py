"""Turn pytest-benchmark JSON files into the markdown tables of docs/benchmarks.md.

    python benchmarks/report.py sim.json pairs.json raster.json > tables.md

Rows come straight from the JSON (``stats`` and ``extra_info``); nothing is typed in by hand.
"""

from __future__ import annotations

import json
import re
import sys


def _ms(s):
    return f"{1e3 * s:.3g}"


def _us(s):
    return f"{1e6 * s:.3g}"


def tables(benchmarks: list[dict], machine: str) -> str:
    sims = [b for b in benchmarks if b["extra_info"].get("mean_s_per_step") is not None]
    pairs = [b for b in benchmarks if "renderer" in b["extra_info"] and "timings" in
             b["extra_info"]]
    batches = [b for b in benchmarks if b not in sims and b not in pairs and
               ("batch" in b["extra_info"] or "B" in b["extra_info"])]
    rest = [b for b in benchmarks if b not in sims and b not in pairs and b not in batches]
    out = [f"Machine: {machine}", ""]
    if batches:
        out += _batch_table(batches)
    if sims:
        out += ["| simulator | device | measurement | mean per step (us) | min per step (us) | "
                "vs Newton |", "| --- | --- | --- | --- | --- | --- |"]
        for b in sims:
            e = b["extra_info"]
            rel = e.get("relative_to_newton")
            out.append(f"| {e.get('simulator', b['name'])} | {e.get('device', '')} | "
                       f"{e.get('measurement', b['name'])} | {_us(e['mean_s_per_step'])} | "
                       f"{_us(e['min_s_per_step'])} | "
                       f"{'1 (anchor)' if e.get('simulator') == 'newton' else ''}"
                       f"{f'{rel:.2f}x' if rel else ''} |")
        out.append("")
    if pairs:
        out += ["| simulator | renderer | scene | device | steps | iteration (s) | simulate | "
                "render | objective | backward | peak memory (MB) |",
                "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for b in pairs:
            e, t = b["extra_info"], b["extra_info"]["timings"]
            mem = [f"{e[k]:.0f} {k.split('_')[0]}" for k in ("peak_rss_mb", "torch_cuda_peak_mb",
                                                            "warp_cuda_peak_mb") if k in e]
            out.append(f"| {e['simulator']} | {e['renderer']} | {e['scene']}-{e['variant']} | "
                       f"{e['device']} | {e['steps']} | {b['stats']['mean']:.3g} | "
                       f"{t.get('simulate', 0):.3g} | {t.get('render', 0):.3g} | "
                       f"{t.get('objective', 0):.3g} | {t.get('backward', 0):.3g} | "
                       f"{', '.join(mem)} |")
        out.append("")
    if rest:
        out += ["| benchmark | mean (ms) | min (ms) | median (ms) | rounds |",
                "| --- | --- | --- | --- | --- |"]
        for b in rest:
            s = b["stats"]
            out.append(f"| {b['fullname'].split('::')[-1]} ({b['fullname'].split('::')[0]}) | "
                       f"{_ms(s['mean'])} | {_ms(s['min'])} | {_ms(s['median'])} | "
                       f"{s['rounds']} |")
        out.append("")
    return "\n".join(out)


def _batch_size(b: dict) -> int:
    e = b["extra_info"]
    return int(e.get("batch", e.get("B", 1)))


def _batch_time(b: dict) -> tuple[float, str]:
    """(seconds, what they are) of a batched benchmark: per step, or per iteration."""
    e = b["extra_info"]
    if "median_s_per_step" in e:
        return e["median_s_per_step"], "per step (median)"
    if "ms_per_step" in e:
        return e["ms_per_step"] / 1e3, "per step (mean)"
    return b["stats"]["mean"], "per iteration"


def _batch_table(batches: list[dict]) -> list[str]:
    """Batched rows with each one's ratio to B = 1 of the same benchmark and settings (the
    parameter id with its batch size taken out)."""
    def key(b):
        # "...[cpu-B8-eager]" and "...[cpu-8]" -> the same key as their B = 1 rows.
        return re.sub(r"B\d+|(?<=-)\d+(?=\])", "B", b["name"])

    one = {key(b): _batch_time(b)[0] for b in batches if _batch_size(b) == 1}
    out = ["| benchmark | B | time (ms) | measured | per member (ms) | vs B = 1 | "
           "throughput vs B = 1 | memory |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for b in batches:
        B, (t, what), e = _batch_size(b), _batch_time(b), b["extra_info"]
        base = one.get(key(b))
        ratio = f"{t / base:.2f}x" if base else ""
        gain = f"{B * base / t:.1f}x" if base else ""
        mem = [f"{e[k]:.0f} MB {k.split('_')[0]}" for k in ("torch_cuda_peak_mb",
                                                          "warp_cuda_peak_mb") if k in e]
        extra = f" (compile {e['compile_s']:.0f} s)" if e.get("compile_s") else ""
        out.append(f"| {b['name']}{extra} | {B} | {_ms(t)} | {what} | {_ms(t / B)} | {ratio} | "
                   f"{gain} | {', '.join(mem)} |")
    return out + [""]


def main(paths: list[str]) -> None:
    for path in paths:
        data = json.load(open(path))
        info = data.get("machine_info", {})
        machine = (f"{info.get('cpu', {}).get('brand_raw', info.get('processor', '?'))}, "
                   f"{info.get('cpu', {}).get('count', '?')} CPUs, Python "
                   f"{info.get('python_version', '?')}")
        print(f"### {path}\n")
        print(tables(data["benchmarks"], machine))


if __name__ == "__main__":
    main(sys.argv[1:])
