"""Smooth coverage's cost against hard coverage in the PyTorch rasterizer (issue 25, item 4).

The scenes of ``benchmarks/bench_torch_raster.py``: a 5120-triangle icosphere seen by six
256 x 256 views from its centre (no outline) and by three from outside (its outline in every
view). Forward + VJP (cotangents for depth, and for coverage in smooth mode), hard and smooth
interleaved in one process on one thread, timed in process CPU time (the machine is shared:
a ratio measured in one process is what this reports), with two stages of the smooth runs
timed on their own: the record finder (``find_soft``, no gradient) and the differentiable
smooth forward (``smooth_coverage``).

```
python benchmarks/smooth_cost.py            # 10 rounds
python benchmarks/smooth_cost.py --rounds 20
```
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=10)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()

    import torch

    import cablegrad as cg
    from cablegrad.renderers import _torch_raster_impl as impl
    from cablegrad.testing import sphere_mesh

    torch.set_num_threads(args.threads)
    stage_times: dict[str, list[float]] = {"find_soft": [], "smooth_coverage": []}

    def timed(name):
        stage = getattr(impl, name)

        def run_stage(*a, **k):
            t0 = time.process_time()
            out = stage(*a, **k)
            stage_times[name].append(time.process_time() - t0)
            return out

        setattr(impl, name, run_stage)

    timed("find_soft")  # the record finder (no gradient)
    timed("smooth_coverage")  # the differentiable smooth forward (its backward is not split)
    v, f = sphere_mesh(0.05, subdivisions=4)
    verts = torch.tensor(v[None], dtype=torch.float32)
    faces = torch.tensor(f)
    eyes = [(0.2, 0.0, 0.0), (0.0, 0.0, 0.2), (-0.14, 0.1, 0.1)]
    scenes = {
        "centre": cg.cube_rig(np.zeros(3), resolution=256),
        "outside": cg.Cameras.concat([cg.look_at(eye, (0.0, 0.0, 0.0), resolution=256, fov=40)
                                      for eye in eyes]),
    }
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), "
          f"{args.rounds} rounds, load average {os.getloadavg()[0]:.1f}; "
          "process CPU time medians (ms)")
    for name, cams in scenes.items():
        n = cams.resolution
        d_image = torch.ones((1, cams.num_views, n, n))
        runs = {}
        for coverage in ("hard", "smooth"):
            ren = cg.renderer("torch", coverage=coverage)

            def run(ren=ren, coverage=coverage, cams=cams, d_image=d_image):
                _, residuals = ren.forward(verts, faces, cams)
                return ren.vjp(residuals, d_image, d_image if coverage == "smooth" else None)

            run()  # warm-up
            runs[coverage] = run
        times: dict[str, list[float]] = {"hard": [], "smooth": []}
        for stage in stage_times.values():
            stage.clear()
        for _ in range(args.rounds):
            for coverage, run in runs.items():
                t0 = time.process_time()
                run()
                times[coverage].append(time.process_time() - t0)
        hard, smooth = (1e3 * statistics.median(times[c]) for c in ("hard", "smooth"))
        finder, forward = (1e3 * statistics.median(stage_times[k]) if stage_times[k] else 0.0
                           for k in ("find_soft", "smooth_coverage"))
        print(f"{name:8s} {cams.num_views} views: hard {hard:6.1f}  smooth {smooth:6.1f}  "
              f"smooth/hard {smooth / hard:.2f}x  (of smooth: find_soft {finder:5.1f}, "
              f"smooth_coverage forward {forward:5.1f})")


if __name__ == "__main__":
    main()
