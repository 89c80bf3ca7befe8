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
import textwrap
import time
from typing import Any, Callable, Sequence

import torch

from . import bench_bev, bench_detr3d, bench_model, bench_multi_camera, bench_pillars
from . import timing as timing_module
from .timing import environment, fmt_float, fmt_ms, fmt_str, write_json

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

# The table as it is printed, group by group (one op on one input): a heading line per group with
# its progress count, then one line per variant. (row key, header, width, formatter, legend)
COLUMNS = [
    ("variant", "variant", 36, fmt_str,
     "reference: the pure-torch reference (livip3d.reference); fused: the livip3d op; others by name"),
    ("median_ms", "median ms", 9, fmt_ms, "median time of one call, in milliseconds"),
    ("p10_ms", "p10-p90 ms", 15, None, "10th to 90th percentile of the timed calls (the spread)"),
    ("repeats", "n", 4, fmt_str, "number of timed calls"),
    ("speedup", "vs ref", 7, lambda v: "-" if v is None else f"{v:.2f}x",
     "the reference's median / this median (above 1.00x: faster than the reference)"),
    ("gb_per_s", "GB/s", 7, fmt_float(2),
     "the op's minimum memory traffic (inputs read once, outputs written once) / median time"),
    ("agrees", "check", 5, lambda v: "ref" if v is None else ("ok" if v else "NO"),
     "ok: same output as the reference (bitwise or allclose, and non-zero); NO: differs; ref: the "
     "reference itself, or a peer whose output differs by design (not compared)"),
]
PEAK_COLUMN = ("peak_mib", "peak MiB", 8, fmt_float(1),
               "peak extra CUDA memory of one call (outputs and temporaries), in MiB")
GRAPH_COLUMN = ("cuda_graph", "graph", 5, lambda v: "-" if v is None else ("yes" if v else "no"),
                "yes: timed as replays of a captured CUDA graph; no: not capturable, timed eagerly")
INDENT = "  "
WIDTH = 120  # no printed line is longer


def say(label: str, text: str) -> None:
    """Prints `label` (e.g. "note:") and text, wrapped to WIDTH with continuation lines indented."""
    print(textwrap.fill(text, WIDTH, initial_indent=f"{label:<9}", subsequent_indent=" " * 9,
                        break_on_hyphens=False, break_long_words=False), flush=True)

MODES_HELP = """modes (CPU times for a 2-core machine; a GPU run takes a fraction of these):
  default   each op at its paper-target shape (10-sweep cloud, Nq=900, the BEV map), 12 groups with
            short timing runs. Measured at a load average of 0.4: first row after 2.4 s, done in
            32 s wall (a loaded machine takes several times longer)
  --full    every shape (5- and 10-sweep clouds, Nq=900 and 300), the PFN + scatter training chain
            and longer timing runs: 21 groups, ~10 min on an idle machine
  --quick   the default shapes with the fewest calls (a smoke run)
  --ops model   the whole Li-ViP3D++ model per frame: ~1 min on CPU (tiny model), minutes on a GPU
"""


def _p10_p90(row: dict[str, Any]) -> str:
    if row.get("p10_ms") is None:
        return "-"
    return f"{fmt_ms(row['p10_ms'])}-{fmt_ms(row['p90_ms'])}"


def _group_label(row: dict[str, Any]) -> str:
    """The heading of a group: the op and its input (cloud or shape, point and pillar counts)."""
    text = str(row.get("op", "?"))
    details = [str(row["cloud"])] if row.get("cloud") else []
    if row.get("points") is not None:
        details.append(f"{row['points']} points")
    if row.get("pillars") is not None:
        details.append(f"{row['pillars']} pillars")
    return text + (f"  ({', '.join(details)})" if details else "")


class StreamingTable:
    """Prints each group's rows as soon as the benchmark hands them over (timing.report), with
    a progress count [done/planned] and the seconds since the start."""

    def __init__(self, columns: Sequence[tuple], planned: int | None, start: float):
        self.columns, self.planned, self.start = list(columns), planned, start
        self.done = 0
        self.printed: set[int] = set()

    def legend(self) -> list[str]:
        width = max(len(c[1]) for c in self.columns)
        lines = []
        for i, (_, header, _, _, text) in enumerate(self.columns):
            lines += textwrap.wrap(text, WIDTH, initial_indent=f"{'columns:' if i == 0 else '':<9}{header:<{width}}  ",
                                   subsequent_indent=" " * (11 + width), break_on_hyphens=False)
        return lines

    def flush(self, rows: list[dict[str, Any]]) -> None:
        """Prints the rows no benchmark reported itself, one group per (op, input)."""
        groups: dict[tuple, list[dict[str, Any]]] = {}
        for r in rows:
            if id(r) not in self.printed:
                groups.setdefault((r.get("op"), r.get("cloud")), []).append(r)
        for group in groups.values():
            self(group)

    def header(self) -> str:
        return INDENT + self._line([c[1] for c in self.columns])

    def _line(self, cells: Sequence[str]) -> str:
        parts = []
        for (key, _, width, _, _), cell in zip(self.columns, cells):
            parts.append(cell.ljust(width) if key == "variant" else cell.rjust(width))
        return "  ".join(parts).rstrip()

    def _cells(self, row: dict[str, Any]) -> list[str]:
        return [_p10_p90(row) if key == "p10_ms" else fmt(row.get(key)) for key, _, _, fmt, _ in self.columns]

    def __call__(self, rows: list[dict[str, Any]]) -> None:
        timed = [r for r in rows if "median_ms" in r and id(r) not in self.printed]
        for r in rows:
            if "info" in r and id(r) not in self.printed:
                self.printed.add(id(r))
                say("input:", r["info"])
        if not timed and not any("skipped" in r for r in rows):
            return
        if timed:
            self.done += 1
        total = f"/{self.planned}" if self.planned else ""
        elapsed = time.perf_counter() - self.start
        first = (timed or rows)[0]
        print(f"[{self.done}{total}  {elapsed:4.0f} s] {_group_label(first)}")
        for r in timed:
            self.printed.add(id(r))
            print(INDENT + self._line(self._cells(r)))
        for r in rows:
            if "skipped" in r and id(r) not in self.printed:
                self.printed.add(id(r))
                text = f"{INDENT}{str(r.get('variant', '')).ljust(36)}  skipped: {r['skipped']}"
                print(text if len(text) <= 120 else text[:119] + "~")
        sys.stdout.flush()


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
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Times the livip3d fused ops beside their pure-torch references (and installed peers)\n"
                    "at paper-scale shapes on built-in synthetic data, checks every result against the\n"
                    "reference and prints each row as soon as it is timed; optionally writes JSON.",
        epilog=MODES_HELP)
    parser.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto",
                        help="auto (default): CUDA when torch sees a GPU and livip3d has its CUDA kernels, else CPU")
    sweep = parser.add_mutually_exclusive_group()
    sweep.add_argument("--full", action="store_true",
                       help="every input shape and longer timing runs (~10 min on a 2-core CPU)")
    sweep.add_argument("--quick", action="store_true",
                       help="the default shapes with the fewest calls: a smoke run (~1 min on a 2-core CPU)")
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


def _planned_groups(ops: Sequence[str], device: torch.device) -> int | None:
    """The number of groups the run will report, when every benchmark says (its `groups`)."""
    total = 0
    for name in ops:
        count = getattr(sys.modules[BENCHMARKS[name].__module__], "groups", None)
        if count is None:
            return None
        total += count(device)
    return total


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    device = resolve_device(args.device)
    if args.threads is not None:
        if args.threads < 1:
            raise SystemExit("--threads must be at least 1")
        torch.set_num_threads(args.threads)
    timing_module.CUDA_GRAPHS = bool(args.cuda_graphs)
    timing_module.FULL = bool(args.full)
    meta = environment(device)
    launcher = "python -m livip3d.bench" if sys.argv[0].endswith("__main__.py") else "livip3d-bench"
    meta.update(command=" ".join([launcher] + list(sys.argv[1:] if argv is None else argv)),
                quick=args.quick, full=args.full, ops=args.ops, cuda_graphs=args.cuda_graphs)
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
        say("load:", f"1-min load average {load} at start"
              + ("  WARNING: the machine is busy; CPU timings are unreliable"
               + ("" if os.environ.get("OMP_WAIT_POLICY", "").upper() == "PASSIVE" else
                  " and the references' slow down most (rerun with OMP_WAIT_POLICY=PASSIVE or --threads 1)")
               if busy else ""))
    if meta["env"]:
        print("env:     " + " ".join(f"{k}={v}" for k, v in meta["env"].items()))
    mode = "--full" if args.full else ("--quick" if args.quick else "default (the paper-target shapes; --full for all)")
    print(f"timing:  median of n calls after warm-up ({timing}); mode {mode}")
    print(flush=True)

    columns = list(COLUMNS) + ([PEAK_COLUMN] if device.type == "cuda" else []) + (
        [GRAPH_COLUMN] if args.cuda_graphs and device.type == "cuda" else [])
    planned = _planned_groups(args.ops, device)
    start = time.perf_counter()
    table = StreamingTable(columns, planned, start)
    print("\n".join(table.legend()))
    print()
    print(table.header(), flush=True)
    timing_module.set_reporter(table)
    rows: list[dict[str, Any]] = []
    try:
        for name in args.ops:
            module_rows = BENCHMARKS[name](device, args.quick)
            table.flush(module_rows)  # rows a benchmark did not report itself, at its end
            rows += module_rows
    finally:
        timing_module.set_reporter(None)
    meta["wall_s"] = round(time.perf_counter() - start, 1)

    timed = [r for r in rows if "median_ms" in r]
    for r in timed:
        r["mbytes"] = r["bytes"] / 1e6
    print()
    for r in timed:
        if r.get("note"):
            say("note:", f"{r['op']} / {r['variant']} ({r['cloud']}): {r['note']}")
    for r in rows:
        if "skipped" in r:
            say("skipped:", f"{r['op']} / {r['variant']} ({r.get('cloud', '')}): {r['skipped']}")
    for r in timed:
        if r.get("agrees") is False:
            say("WARNING:", f"{r['op']} / {r['variant']} ({r['cloud']}) does NOT agree with the reference"
                  + (f" (max abs err {r['max_abs_err']:.3g})" if r.get("max_abs_err") is not None else ""))
    for r in timed:
        if "target" in r:
            verdict = "met" if r["target_met"] else "NOT met"
            say("target:", f"{r['op']} {r['variant']} ({r['cloud']}): {fmt_ms(r['median_ms'])} ms; "
                           f"target {r['target']}: {verdict}")
    print(f"\ntotal benchmark time {meta['wall_s']} s", flush=True)

    if args.json:
        write_json(args.json, meta, rows)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
