"""Timing, memory and reporting helpers shared by the livip3d microbenchmarks.

Conventions (flash-attention / xformers style): warm up, then time every call separately and report
the median with the 10th and 90th percentiles, so one slow outlier (a page fault, a clock change, a
Python GC pause) moves the spread, not the headline number. On CUDA each call is timed with a pair of
CUDA events on the current stream, so the number is device time from the first to the last kernel of
the call, including any host synchronization the op itself makes (e.g. `hard_voxelize` learning its
voxel count). By default the L2 cache is flushed before every call (as `triton.testing.do_bench`
does), so the inputs come from HBM and the achieved bandwidth is honest: the 10-sweep cloud is ~5 MB
and would otherwise sit in the H100's 50 MB L2 between calls.
"""
from __future__ import annotations

import datetime
import gc
import json
import math
import os
import platform
import time
from typing import Any, Callable, Iterable, Mapping, NamedTuple, Sequence

import numpy as np
import torch

# Defaults per (device type, mode). Repeats are adaptive: at least `repeats` timed calls, more
# until `min_time_s` of timed work is spent, never more than `max_repeats`. On the 2-core CPU
# machine the slow torch references (0.1-2 s a call) then get the minimum count, while the
# millisecond fused ops get enough calls for a stable median. "default" is the plain
# `livip3d-bench` run (under 2 min on a 2-core CPU), "full" is `--full`, "quick" `--quick`.
# burst_s caps how long a fast variant runs per round (None: as long as one call of the slowest,
# the most drift-proof and, on the CPU, 2-4x the run time: the references take seconds there).
_DEFAULTS = {
    ("cpu", "quick"): dict(warmup=1, repeats=3, min_time_s=0.1, max_repeats=50, burst_s=0.03),
    ("cpu", "default"): dict(warmup=1, repeats=5, min_time_s=0.3, max_repeats=200, burst_s=0.06),
    ("cpu", "full"): dict(warmup=2, repeats=11, min_time_s=1.5, max_repeats=1000, burst_s=None),
    ("cuda", "quick"): dict(warmup=5, repeats=20, min_time_s=0.1, max_repeats=500, burst_s=None),
    ("cuda", "default"): dict(warmup=10, repeats=100, min_time_s=0.5, max_repeats=5000, burst_s=None),
    ("cuda", "full"): dict(warmup=10, repeats=100, min_time_s=0.5, max_repeats=5000, burst_s=None),
}

#: Set by ``--full``: every input shape of every benchmark and the longer CPU timing runs. Without
#: it each benchmark times its paper-target shape only (the benchmark modules read this flag).
FULL = False


def mode(quick: bool) -> str:
    """The timing mode of a run: "quick" (--quick), "full" (--full) or "default"."""
    return "quick" if quick else ("full" if FULL else "default")


#: Called with the rows of each finished group (one op on one input) as soon as it is timed, so
#: the command line can print them while the rest runs; None: nothing is reported early.
_reporter: Callable[[list[dict[str, Any]]], None] | None = None


def set_reporter(fn: Callable[[list[dict[str, Any]]], None] | None) -> None:
    global _reporter
    _reporter = fn


def report(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Hands a finished group's rows (timed, skipped or info rows) to the reporter; returns them."""
    if _reporter is not None and rows:
        _reporter(rows)
    return rows


_L2_FLUSH_BYTES = 256 << 20  # larger than any current GPU's L2 (H100: 50 MB, B200: 126 MB)
_l2_buffers: dict[str, torch.Tensor] = {}


def defaults(device: torch.device | str, quick: bool) -> dict[str, Any]:
    """The warm-up / repeat settings `measure_interleaved` uses for this device type and mode."""
    return dict(_DEFAULTS[(torch.device(device).type, mode(quick))])


def _flush_l2(device: torch.device) -> None:
    key = str(device)
    if key not in _l2_buffers:
        _l2_buffers[key] = torch.empty(_L2_FLUSH_BYTES, dtype=torch.int8, device=device)
    _l2_buffers[key].zero_()


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _summary(times_ms: Sequence[float]) -> dict[str, Any]:
    t = np.asarray(times_ms, dtype=np.float64)
    return dict(
        median_ms=float(np.median(t)),
        p10_ms=float(np.percentile(t, 10)),
        p90_ms=float(np.percentile(t, 90)),
        min_ms=float(t.min()),
        repeats=int(t.size),
    )


def _settings(device: torch.device, quick: bool, **overrides: Any) -> dict[str, Any]:
    settings = defaults(device, quick)
    settings.update({k: v for k, v in overrides.items() if v is not None})
    return settings


def _warm(fn: Callable[[], Any], device: torch.device, warmup: int) -> float:
    """Makes `warmup` untimed calls (at least one) and returns the seconds the last one took.

    The last call is timed from the host with full synchronization and sizes the run, so a slow
    reference pays for no extra call.
    """
    for _ in range(max(int(warmup), 1) - 1):
        fn()
    _sync(device)
    start = time.perf_counter()
    fn()
    _sync(device)
    return max(time.perf_counter() - start, 1e-7)


def _time_calls(fn: Callable[[], Any], device: torch.device, count: int, flush: bool) -> list[float]:
    """Milliseconds of `count` consecutive calls, each timed on its own."""
    if device.type == "cuda":
        starts = [torch.cuda.Event(enable_timing=True) for _ in range(count)]
        ends = [torch.cuda.Event(enable_timing=True) for _ in range(count)]
        for i in range(count):
            if flush:
                _flush_l2(device)  # enqueued before the start event: not timed
            starts[i].record()
            fn()
            ends[i].record()
        torch.cuda.synchronize(device)
        return [s.elapsed_time(e) for s, e in zip(starts, ends)]
    times = []
    for _ in range(count):
        start = time.perf_counter()
        fn()
        times.append((time.perf_counter() - start) * 1e3)
    return times


class _NoGC:
    """Collects garbage once, then keeps the collector off: a collection inside a timed call would
    only add noise."""

    def __enter__(self) -> None:
        self.enabled = gc.isenabled()
        gc.collect()
        gc.disable()

    def __exit__(self, *exc: Any) -> None:
        if self.enabled:
            gc.enable()


#: Set by ``--cuda-graphs``: CUDA variants are captured into a CUDA graph once and timed as graph
#: replays, which removes the host's launch and autograd overhead from the figure (the GPU time of
#: the call). A variant that cannot be captured (a host sync, a peer library) is timed eagerly.
CUDA_GRAPHS = False


def graphed(fn: Callable[[], Any], device: torch.device) -> Callable[[], Any] | None:
    """fn captured into a CUDA graph (after warm-up calls on a side stream), as a replay callable;
    None when the capture fails. The graph keeps its outputs and inputs alive."""
    try:
        stream = torch.cuda.Stream(device)
        stream.wait_stream(torch.cuda.current_stream(device))
        with torch.cuda.stream(stream):
            for _ in range(3):
                fn()
        torch.cuda.current_stream(device).wait_stream(stream)
        torch.cuda.synchronize(device)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            keep = fn()
    except Exception:  # not capturable: a host sync, an unsupported call
        torch.cuda.synchronize(device)
        return None

    def replay() -> Any:
        graph.replay()
        return keep

    return replay


def measure_interleaved(
    fns: Mapping[str, Callable[[], Any]],
    *,
    device: torch.device | str,
    warmup: int | None = None,
    repeats: int | None = None,
    min_time_s: float | None = None,
    max_repeats: int | None = None,
    quick: bool = False,
    flush_l2: bool = True,
) -> dict[str, dict[str, Any]]:
    """Times several variants of one op in alternating rounds; returns a dict per name (median_ms, p10_ms, p90_ms, min_ms, repeats).

    Why: on a shared machine the speed drifts over seconds (other processes, clocks). Timing the
    reference for 5 s and then the fused op for 5 s lets that drift into their ratio; alternating
    short blocks of each makes the drift hit every variant alike. Each round calls every variant
    about as long as one call of the slowest, or `burst_s` where the mode sets it and that is
    shorter (a fast variant runs several calls in a row, at most max_repeats // repeats). Rounds:
    at least `repeats` (so the slowest gets `repeats` samples), more until each variant got about
    `min_time_s` of timed calls.
    """
    device = torch.device(device)
    s = _settings(device, quick, warmup=warmup, repeats=repeats, min_time_s=min_time_s, max_repeats=max_repeats)
    flush = flush_l2 and device.type == "cuda"
    graph_state: dict[str, bool] = {}
    if CUDA_GRAPHS and device.type == "cuda":
        replays = {name: graphed(fn, device) for name, fn in fns.items()}
        graph_state = {name: replay is not None for name, replay in replays.items()}
        fns = {name: replays[name] or fn for name, fn in fns.items()}
    estimates = {name: _warm(fn, device, s["warmup"]) for name, fn in fns.items()}
    slowest = max(estimates.values())
    burst = slowest if s.get("burst_s") is None else min(slowest, float(s["burst_s"]))
    burst_cap = max(1, int(s["max_repeats"]) // max(int(s["repeats"]), 1))
    per_round = {name: int(min(max(round(burst / est), 1), burst_cap)) for name, est in estimates.items()}
    rounds = math.ceil(s["min_time_s"] / burst)
    rounds = min(rounds, max(1, int(s["max_repeats"]) // max(per_round.values())))
    rounds = max(rounds, int(s["repeats"]), 1)
    times: dict[str, list[float]] = {name: [] for name in fns}
    with _NoGC():
        for _ in range(rounds):
            for name, fn in fns.items():
                times[name] += _time_calls(fn, device, per_round[name], flush)
    return {name: dict(_summary(t), **({"cuda_graph": graph_state[name]} if graph_state else {}))
            for name, t in times.items()}


def peak_memory_mib(fn: Callable[[], Any], device: torch.device | str) -> float | None:
    """Peak extra CUDA memory (MiB) one call of `fn` allocates through torch; None off CUDA.

    Measured as max_memory_allocated after the call minus memory_allocated before it (peak stats
    reset first), so it counts the outputs and every temporary, not what was already live.
    """
    device = torch.device(device)
    if device.type != "cuda":
        return None
    torch.cuda.synchronize(device)
    gc.collect()
    torch.cuda.reset_peak_memory_stats(device)
    before = torch.cuda.memory_allocated(device)
    result = fn()
    torch.cuda.synchronize(device)
    peak = torch.cuda.max_memory_allocated(device) - before
    del result
    return peak / 2**20


def device_name(device: torch.device | str) -> str:
    """A human name of the device: the GPU model, or the CPU model with its core count."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    model = None
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    model = model or platform.processor() or platform.machine() or "unknown CPU"
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return f"{model}, {cores} cores usable, {torch.get_num_threads()} torch threads"


def environment(device: torch.device | str) -> dict[str, Any]:
    """The facts a benchmark number is meaningless without: card, software versions, date."""
    device = torch.device(device)
    try:
        import livip3d

        livip3d_version = getattr(livip3d, "__version__", "unknown")
    except ImportError:
        livip3d_version = "not importable"
    info: dict[str, Any] = dict(
        device=device_name(device),
        device_type=device.type,
        torch=torch.__version__,
        cuda=torch.version.cuda if device.type == "cuda" else None,
        livip3d=livip3d_version,
        python=platform.python_version(),
        date=datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        host=platform.node(),
    )
    info["git"] = _git_revision()
    # OpenMP settings change CPU timings a lot on a shared machine: libgomp's default active
    # spin-wait lets a descheduled thread stall the rest, PASSIVE does not.
    info["env"] = {k: os.environ[k] for k in ("OMP_WAIT_POLICY", "OMP_NUM_THREADS", "GOMP_SPINCOUNT",
                                               "CUDA_VISIBLE_DEVICES") if k in os.environ}
    if hasattr(os, "getloadavg"):
        # Other processes on the machine inflate CPU timings; the load at the start says so.
        info["load_avg_1min_at_start"] = round(os.getloadavg()[0], 2)
    if device.type == "cuda":
        props = torch.cuda.get_device_properties(device)
        info["gpu_memory_gib"] = round(props.total_memory / 2**30, 1)
        info["l2_flushed_between_calls"] = True
    return info


def _git_revision() -> str | None:
    """The livip3d checkout's commit (with "+dirty" for uncommitted tracked changes), if any."""
    import subprocess

    try:
        import livip3d

        root = os.path.dirname(os.path.dirname(os.path.abspath(livip3d.__file__)))
        run = lambda *args: subprocess.run(["git", "-C", root, *args], capture_output=True, text=True,
                                           timeout=10, check=True).stdout.strip()
        commit = run("rev-parse", "--short=12", "HEAD")
        dirty = run("status", "--porcelain", "--untracked-files=no")
        return commit + ("+dirty" if dirty else "")
    except Exception:  # not a git checkout (an installed wheel), or no git: not worth failing for
        return None


def tensor_bytes(*tensors: torch.Tensor | Iterable[torch.Tensor]) -> int:
    """Total bytes of the given tensors (nested tuples/lists allowed)."""
    total = 0
    for t in tensors:
        if isinstance(t, torch.Tensor):
            total += t.numel() * t.element_size()
        else:
            total += tensor_bytes(*t)
    return total


# --- one op, several variants ----------------------------------------------------------------

class _Variant(NamedTuple):
    name: str
    fn: Callable[[], Any]
    agrees: bool | None
    bytes_moved: int | None
    peer: bool
    extra: dict[str, Any]


class OpBench:
    """Collects the variants of one op on one input, times them together, makes the rows.

    The variants are timed interleaved (`measure_interleaved`), so the reference and the fused op
    see the same machine state and "vs ref" stays fair on a shared, drifting machine.
    """

    def __init__(self, op: str, context: dict[str, Any], device: torch.device, quick: bool, bytes_moved: int,
                 log: Callable[[str], None] = lambda message: None):
        """context: the row keys naming the input (its "cloud" key is the table's input column);
        bytes_moved: the op's minimum traffic (per variant overridable); log: progress lines."""
        self.op, self.context, self.device, self.quick = op, context, device, quick
        self.bytes_moved, self.log = bytes_moved, log
        self.variants: list[_Variant] = []
        self.skipped: list[dict[str, Any]] = []

    def add(self, name: str, fn: Callable[[], Any], agrees: bool | None, bytes_moved: int | None = None,
            peer: bool = False, **extra: Any) -> None:
        """Registers a variant; `bytes_moved` overrides the op's byte count for variants whose
        outputs differ in size (the static voxelizer); extra keys go into the row."""
        self.variants.append(_Variant(name, fn, agrees, bytes_moved, peer, extra))

    def skip(self, name: str, reason: str) -> None:
        self.log(f"{self.context['cloud']}: {self.op} / {name} skipped: {reason}")
        self.skipped.append(dict(op=self.op, variant=name, cloud=self.context["cloud"], skipped=reason))

    def finish(self) -> list[dict[str, Any]]:
        pending = list(self.variants)
        self.log(f"{self.context['cloud']}: {self.op}: timing {', '.join(v.name for v in pending)}")
        while True:
            try:
                stats = measure_interleaved({v.name: v.fn for v in pending}, device=self.device, quick=self.quick)
                break
            except Exception as error:  # a peer library failing mid-run costs its row, not the op's
                peers = [v for v in pending if v.peer]
                if not peers:
                    raise
                for v in peers:
                    self.skip(v.name, f"failed while timing ({type(error).__name__}: {error})")
                pending = [v for v in pending if not v.peer]
        rows = []
        for v in pending:
            moved = self.bytes_moved if v.bytes_moved is None else v.bytes_moved
            st = stats[v.name]
            rows.append(dict(op=self.op, variant=v.name, **{**self.context, **v.extra}, **st, bytes=moved,
                             gb_per_s=moved / (st["median_ms"] * 1e-3) / 1e9,
                             peak_mib=peak_memory_mib(v.fn, self.device), agrees=v.agrees))
        reference = next((r for r in rows if r["variant"] == "reference"), None)
        for row in rows:
            row["speedup"] = reference["median_ms"] / row["median_ms"] if reference else None
        return report(rows + self.skipped)


# --- reporting -------------------------------------------------------------------------------

Column = tuple[str, str, Callable[[Any], str]]  # (row key, header, formatter)


def fmt_float(digits: int) -> Callable[[Any], str]:
    def fmt(value: Any) -> str:
        if value is None:
            return "-"
        if isinstance(value, float) and not math.isfinite(value):
            return "-"
        return f"{value:.{digits}f}"

    return fmt


def fmt_ms(value: Any) -> str:
    """Milliseconds with 3 significant digits at least (µs-scale CUDA times stay readable)."""
    if value is None:
        return "-"
    if value >= 100:
        return f"{value:.1f}"
    if value >= 1:
        return f"{value:.2f}"
    return f"{value:.4f}"


def fmt_str(value: Any) -> str:
    if value is None:
        return "-"
    if value is True:
        return "yes"
    if value is False:
        return "NO"
    return str(value)


def format_table(rows: Sequence[Mapping[str, Any]], columns: Sequence[Column]) -> str:
    """Fixed-width text table: text columns left aligned, numbers right aligned."""
    cells = [[fmt(row.get(key)) for key, _, fmt in columns] for row in rows]
    headers = [header for _, header, _ in columns]
    widths = [max([len(h)] + [len(r[i]) for r in cells]) for i, h in enumerate(headers)]
    numeric = [all(_looks_numeric(r[i]) for r in cells) and bool(cells) for i in range(len(columns))]

    def line(values: Sequence[str]) -> str:
        parts = [v.rjust(w) if num else v.ljust(w) for v, w, num in zip(values, widths, numeric)]
        return "  ".join(parts).rstrip()

    out = [line(headers), "  ".join("-" * w for w in widths)]
    out += [line(r) for r in cells]
    return "\n".join(out)


def _looks_numeric(text: str) -> bool:
    if text == "-":
        return True
    try:
        float(text.rstrip("x"))
        return True
    except ValueError:
        return False


def print_table(rows: Sequence[Mapping[str, Any]], columns: Sequence[Column]) -> None:
    print(format_table(rows, columns), flush=True)


def _jsonable(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.floating,)):
        value = float(value)
    if isinstance(value, float) and not math.isfinite(value):
        return None  # JSON has no inf/NaN
    if isinstance(value, (torch.device, torch.dtype)):
        return str(value)
    return value


def write_json(path: str, meta: Mapping[str, Any], rows: Sequence[Mapping[str, Any]]) -> None:
    """Writes {"meta": ..., "rows": [...]} to `path` (directories created as needed)."""
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    with open(path, "w") as f:
        json.dump({"meta": _jsonable(meta), "rows": _jsonable(list(rows))}, f, indent=2)
        f.write("\n")
