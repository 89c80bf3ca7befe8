"""Command line of the livip3d microbenchmarks: ``python -m livip3d.bench`` / ``livip3d-bench``.

Each benchmark module exposes ``run(device, quick) -> list[dict]``; register it in BENCHMARKS.
A row is one of:
  * a timing row: op, variant, cloud/shape keys, median_ms, p10_ms, p90_ms, repeats, speedup,
    bytes, gb_per_s, peak_mib, agrees (None for the reference and for peers that differ by design),
    optionally target / target_met and note;
  * a skipped row: op, variant, skipped (the reason), e.g. a peer library that is not installed;
  * an info row: info (a line of text about the inputs).
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from typing import Any, Callable, Sequence

import torch

from . import bench_bev, bench_detr3d, bench_model, bench_multi_camera, bench_pillars
from .timing import environment, fmt_float, fmt_ms, fmt_str, print_table, write_json

BENCHMARKS: dict[str, Callable[[torch.device, bool], list[dict[str, Any]]]] = {
    "pillars": bench_pillars.run,
    "multi_camera": bench_multi_camera.run,
    "detr3d": bench_detr3d.run,
    "bev": bench_bev.run,
    "model": bench_model.run,
}
# "model" (the whole Li-ViP3D++ model per frame: minutes on a GPU, ~20-30 s on a 2-core CPU) runs
# only when asked for (--ops model), so the default run stays the op microbenchmarks.
DEFAULT_OPS = ("pillars", "multi_camera", "detr3d", "bev")

COLUMNS = [
    ("op", "op", fmt_str),
    ("variant", "variant", fmt_str),
    ("cloud", "input", fmt_str),
    ("points", "points", fmt_str),
    ("pillars", "M", fmt_str),
    ("median_ms", "median ms", fmt_ms),
    ("p10_ms", "p10 ms", fmt_ms),
    ("p90_ms", "p90 ms", fmt_ms),
    ("repeats", "n", fmt_str),
    ("speedup", "vs ref", lambda v: "-" if v is None else f"{v:.2f}x"),
    ("mbytes", "min MB", fmt_float(1)),
    ("gb_per_s", "GB/s", fmt_float(2)),
    ("peak_mib", "peak MiB", fmt_float(1)),
    ("agrees", "agrees", lambda v: "ref/n.a." if v is None else fmt_str(v)),
]
GRAPH_COLUMN = ("cuda_graph", "graph", lambda v: "-" if v is None else ("yes" if v else "no"))


def resolve_device(choice: str) -> torch.device:
    """auto: CUDA when torch sees a GPU and this livip3d build has its CUDA kernels, else CPU."""
    from livip3d import ops

    if choice == "auto":
        return torch.device("cuda" if torch.cuda.is_available() and ops.cuda_available() else "cpu")
    if choice == "cuda" and not (torch.cuda.is_available() and ops.cuda_available()):
        raise SystemExit("--device cuda: no CUDA device visible to torch, or livip3d was built without CUDA")
    return torch.device(choice)


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="livip3d-bench",
        description="Times the livip3d fused ops beside their torch references (and installed peers) "
                    "at paper-scale shapes; prints one table, optionally writes JSON.")
    parser.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    parser.add_argument("--quick", action="store_true", help="fewer warm-up calls and repeats (CI smoke run)")
    parser.add_argument("--json", metavar="PATH", help="also write the environment and all rows as JSON")
    parser.add_argument("--threads", type=int, default=None, metavar="N",
                        help="torch intra-op threads for CPU runs (default: torch's choice, all cores); "
                             "1 is far less sensitive to other processes on a shared machine")
    parser.add_argument("--cuda-graphs", action="store_true",
                        help="time CUDA variants as replays of a captured CUDA graph (GPU time without the "
                             "host's launch and autograd overhead); variants that cannot be captured run eagerly")
    parser.add_argument("--ops", default=",".join(DEFAULT_OPS),
                        help=f"comma-separated benchmarks to run, from: {', '.join(BENCHMARKS)} "
                             f"(default: {','.join(DEFAULT_OPS)}; 'model' only when named)")
    args = parser.parse_args(argv)
    args.ops = [name.strip() for name in args.ops.split(",") if name.strip()]
    unknown = [name for name in args.ops if name not in BENCHMARKS]
    if unknown or not args.ops:
        parser.error(f"--ops: unknown {unknown or 'empty list'}; choose from {', '.join(BENCHMARKS)}")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    device = resolve_device(args.device)
    if args.threads is not None:
        if args.threads < 1:
            raise SystemExit("--threads must be at least 1")
        torch.set_num_threads(args.threads)
    if args.cuda_graphs:
        from . import timing as timing_module

        timing_module.CUDA_GRAPHS = True
    meta = environment(device)
    launcher = "python -m livip3d.bench" if sys.argv[0].endswith("__main__.py") else "livip3d-bench"
    meta.update(command=" ".join([launcher] + list(sys.argv[1:] if argv is None else argv)),
                quick=args.quick, ops=args.ops, cuda_graphs=args.cuda_graphs)
    print(f"livip3d microbenchmarks  {meta['date']}")
    print(f"device:  {meta['device']} ({device.type})")
    print(f"torch {meta['torch']}" + (f", CUDA {meta['cuda']}" if meta["cuda"] else "")
          + f", livip3d {meta['livip3d']}" + (f" (git {meta['git']})" if meta.get("git") else "")
          + f", python {meta['python']}")
    timing = "CUDA events per call, L2 flushed before each" if device.type == "cuda" else "perf_counter per call"
    if args.cuda_graphs and device.type == "cuda":
        timing += "; CUDA-graph replays where capturable (column 'graph')"
    load = meta.get("load_avg_1min_at_start")
    if load is not None:
        busy = device.type == "cpu" and load > 0.5
        # With torch's threads oversubscribed, a descheduled thread stalls the others at every
        # parallel region: the references (many small parallel ops) slow down far more than the
        # fused kernels, which inflates "vs ref". Seen here: 36 ms -> 700+ ms at load 4 on 2 cores.
        print(f"load:    1-min load average {load} at start"
              + ("  WARNING: the machine is busy; CPU timings are unreliable"
               + ("" if os.environ.get("OMP_WAIT_POLICY", "").upper() == "PASSIVE" else
                  " and the references' slow down most (rerun with OMP_WAIT_POLICY=PASSIVE or --threads 1)")
               if busy else ""))
    if meta["env"]:
        print("env:     " + " ".join(f"{k}={v}" for k, v in meta["env"].items()))
    print(f"timing:  median of n calls after warm-up ({timing}){'; --quick' if args.quick else ''}")
    print(flush=True)

    rows: list[dict[str, Any]] = []
    start = time.perf_counter()
    for name in args.ops:
        rows += BENCHMARKS[name](device, args.quick)
    meta["wall_s"] = round(time.perf_counter() - start, 1)

    timed = [r for r in rows if "median_ms" in r]
    for r in timed:
        r["mbytes"] = r["bytes"] / 1e6
    print_table(timed, COLUMNS + ([GRAPH_COLUMN] if args.cuda_graphs and device.type == "cuda" else []))
    print()
    for r in rows:
        if "info" in r:
            print(f"input:   {r['info']}")
    for r in timed:
        if r.get("note"):
            print(f"note:    {r['op']} / {r['variant']} ({r['cloud']}): {r['note']}")
    for r in rows:
        if "skipped" in r:
            print(f"skipped: {r['op']} / {r['variant']} ({r.get('cloud', '')}): {r['skipped']}")
    for r in timed:
        if r.get("agrees") is False:
            print(f"WARNING: {r['op']} / {r['variant']} ({r['cloud']}) does NOT agree with the reference"
                  + (f" (max abs err {r['max_abs_err']:.3g})" if r.get("max_abs_err") is not None else ""))
    for r in timed:
        if "target" in r:
            verdict = "met" if r["target_met"] else "NOT met"
            print(f"target:  {r['op']} {r['variant']} ({r['cloud']}): {fmt_ms(r['median_ms'])} ms; "
                  f"target {r['target']}: {verdict}")
    print(f"\ntotal benchmark time {meta['wall_s']} s", flush=True)

    if args.json:
        write_json(args.json, meta, rows)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
