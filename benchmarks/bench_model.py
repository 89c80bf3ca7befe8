"""Per-frame inference latency of the whole Li-ViP3D++ model (the latency targets of docs/design.md §14).

CUDA: the paper model (``build_model("paper")``: ResNet-50 + FPN, E = 256, 6 decoder layers,
300 learned queries, 0.2 m pillars), eval mode, ``torch.no_grad``, batch 1, 6 cameras, the
10-sweep LiDAR of a synthetic scene (`livip3d.data.paper_config`, ~264k points), at 1600 x 900 and
900 x 544. One timed call = ``model.forward_frame`` of frame t with the tracking state carried
from frame t-1: frame t-1 is run first and its ``N_TRACKS`` best-scoring queries are kept as
tracks (the untrained model scores below the 0.4 birth threshold, so the threshold is bypassed
for building the state; in the timed frame the real thresholds apply), so frame t decodes
Nq = N_TRACKS + 300 queries and the memory attention runs over the tracks' history.

Variants, timed interleaved: the fused backend and the reference backend (``set_backend``) in
fp32 with TF32 enabled for matmuls and cuDNN convolutions (``torch.backends.cuda.matmul.allow_tf32``
and ``torch.backends.cudnn.allow_tf32`` True: stated in the rows), and the fused backend under
``torch.autocast("cuda", torch.bfloat16)``; on CUDA also the fused backend with the decoder
replayed from CUDA graphs (``LiViP3D.use_cuda_graphs``), in fp32/TF32 and with bf16 backbones, and
with NCHW instead of channels-last backbones (``ModelConfig.channels_last = False``), the baseline
of that layout in the same run. cuDNN autotuning (``torch.backends.cudnn.benchmark``) is on. The latency is the CUDA-event time from before the
first kernel of the frame to after its last one: it includes the host syncs the model makes
(voxel count, track birth / death) and any GPU idle time while the host catches up, i.e. it is
the per-frame latency, not the GPU busy time. Also: the decoder alone and one QGDF call (layer 0's
cross-attention) at the same shapes; the share of the frame spent per stage (CUDA events recorded
by forward hooks around the stage modules, one pass of ``STAGE_REPEATS`` frames, medians); whether
the decoder makes a host sync (``torch.cuda.set_sync_debug_mode("warn")`` with the Python stack of
every warning captured, so every syncing line is named, not only the first).

CPU (and ``--quick`` on CPU): the tiny model (``build_model("tiny")``) on tiny synthetic scenes
(96 x 160 images, ~46k points), fp32, fused vs reference: a smoke run of the same code paths,
labelled "tiny, CPU"; its times say nothing about the paper targets.
"""
from __future__ import annotations

import contextlib
from collections import Counter
from dataclasses import replace
import os
import statistics
import sys
import time
import traceback
import warnings
from typing import Any, Callable

import torch

from livip3d.data import make_scene, paper_config, tiny_config
from livip3d.models import build_model
from livip3d.models.cuda_graphs import DecoderGraphs, EncoderGraphs, HeadGraphs

from .timing import OpBench, tensor_bytes

N_TRACKS = {"paper": 100, "tiny": 20}
CUDA_SIZES = ((900, 1600), (544, 900))  # (H, W)
CPU_SIZES = ((96, 160),)
STAGE_REPEATS = {("cuda", False): 30, ("cuda", True): 10, ("cpu", False): 3, ("cpu", True): 2}
TARGET_MS = {((900, 1600), "fp32"): 30.0, ((900, 1600), "bf16"): 15.0, ((544, 900), "fp32"): 12.0,
             ((544, 900), "bf16"): 12.0}
TARGET_SPEEDUP = 1.3
FP32, BF16 = "fp32/TF32", "bf16 autocast"
BF16_BACKBONES = "bf16 autocast, backbones only"  # ModelConfig.backbone_precision="bfloat16"; decoder fp32
GRAPHS = "decoder as CUDA graphs"  # LiViP3D.use_cuda_graphs
HEAD_GRAPHS = "decoder + tracking as CUDA graphs"  # use_cuda_graphs(scope="decoder_and_tracking"), a track capacity
FRAME_GRAPHS = "frame as CUDA graphs"  # use_cuda_graphs(scope="frame"): the encoders too (the pillars eager)
TRACK_CAPACITY = 128  # the fixed-slot rows: 100 tracks carried, room for births (Nq = 128 + 300)
NCHW = "NCHW backbones"  # ModelConfig.channels_last = False: what channels-last buys, in the same run
STAGES = {  # stage -> attribute paths of the model's modules / methods timed as that stage
    "image backbone + FPN": ["image_encoder"],
    "pillars + BEV backbone/neck": ["pillars", "bev_backbone", "bev_neck"],
    "decoder (incl. QGDF)": ["decoder"],
    "tracking": ["tracker.queries", "tracker.memory_of_queries", "tracker.memory_attention", "tracker.update"],
    "prediction": ["interaction", "trajectory"],
}


def _log(message: str) -> None:
    print(f"[model] {message}", file=sys.stderr, flush=True)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _autocast(device: torch.device, precision: str):
    if precision == BF16:
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


@contextlib.contextmanager
def _tf32(enabled: bool):
    old = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = enabled
    try:
        yield
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = old


@contextlib.contextmanager
def _cudnn_benchmark():
    """cuDNN picks the fastest convolution algorithm per shape (the frame sizes are fixed)."""
    old = torch.backends.cudnn.benchmark
    torch.backends.cudnn.benchmark = True
    try:
        yield
    finally:
        torch.backends.cudnn.benchmark = old


# --- inputs ----------------------------------------------------------------------------------

class _Case:
    """A model, the two frames (t-1, t) on the device and the state carried from t-1 into t."""

    def __init__(self, name: str, image_size: tuple[int, int], device: torch.device):
        started = time.perf_counter()
        config = (tiny_config if name == "tiny" else paper_config)(num_frames=2, image_size=image_size)
        scene = make_scene(config, seed=0)
        self.frames = [f.to(device) for f in scene.frames]
        torch.manual_seed(0)
        self.model = build_model(name, backend="fused").to(device).eval()
        self.graphs = DecoderGraphs(self.model.decoder)  # kept across calls: captured once per case
        self.head_graphs = HeadGraphs(self.model)
        self.encoder_graphs = EncoderGraphs(self.model)
        self.name, self.image_size, self.device = name, image_size, device
        self.state = self._carried_state(N_TRACKS[name])
        self.capacity_state = self.state.with_capacity(max(TRACK_CAPACITY, len(self.state)))
        frame = self.frames[1]
        self.input_bytes = tensor_bytes(frame.images, frame.points, frame.lidar2img)
        self.label = f"{name}, {image_size[1]}x{image_size[0]}, {len(frame.points)} pts, Nq {len(self.state) + self.model.config.num_queries}"
        _log(f"{self.label}: scene + model + state in {time.perf_counter() - started:.1f} s")

    def _carried_state(self, tracks: int):
        model, (previous, current) = self.model, self.frames
        tracker = model.tracker
        birth = tracker.birth_score
        tracker.birth_score = float("-inf")  # every learned query becomes a track, then keep the best
        try:
            with torch.no_grad():
                out, state = model.forward_frame(previous, tracker.empty_state(self.device), current.ego_pose, False)
        finally:
            tracker.birth_score = birth
        keep = out["scores"][:len(state)].topk(min(tracks, len(state))).indices.sort().values
        return state.select(keep)

    def frame_fn(self, backend: str, precision: str, graphs: bool = False,
                 channels_last: bool = True, head_graphs: bool = False,
                 encoder_graphs: bool = False) -> Callable[[], dict]:
        """One frame; head_graphs: from the state in fixed slots, the decoder to the tracker's
        update replayed as one CUDA graph; encoder_graphs: the backbones as graphs too."""
        model, frame, device = self.model, self.frames[1], self.device
        state = self.capacity_state if head_graphs else self.state
        config = replace(model.config, channels_last=channels_last,
                         backbone_precision="bfloat16" if precision == BF16_BACKBONES else "float32")

        def step() -> dict:
            model.set_backend(backend)
            model.config, model.decoder_graphs = config, (self.graphs if graphs or head_graphs else None)
            model.head_graphs = self.head_graphs if head_graphs else None
            model.encoder_graphs = self.encoder_graphs if encoder_graphs else None
            with torch.no_grad(), _autocast(device, precision):
                return model.forward_frame(frame, state, frame.ego_pose, False)[0]

        return step

    def decoder_inputs(self):
        """query, query_pos, reference, sensors of frame t (computed once, fp32)."""
        model = self.model
        with torch.no_grad():
            model.set_backend("fused")
            sensors = model.sensors(self.frames[1], ("camera", "lidar"))
            query, query_pos, reference = model.tracker.queries(self.state)
        return query, query_pos, reference, sensors


def _close(a: torch.Tensor, b: torch.Tensor, tol: float) -> tuple[bool, float]:
    err = float((a.float() - b.float()).abs().max()) if a.numel() else 0.0
    scale = max(1.0, float(b.float().abs().max())) if b.numel() else 1.0
    return err <= tol * scale and bool(torch.isfinite(a).all()), err


def _agree_outputs(got: dict, want: dict, tol: float) -> tuple[bool, float]:
    ok, worst = True, 0.0
    for key in ("scores", "boxes", "trajectories", "gates"):
        same, err = _close(got[key], want[key], tol)
        ok &= same
        worst = max(worst, err)
    return ok, worst


# --- host syncs ------------------------------------------------------------------------------

def sync_sites(fn: Callable[[], Any], device: torch.device) -> Counter | None:
    """The host syncs fn makes (torch.cuda.set_sync_debug_mode("warn")), counted by source line
    (the innermost livip3d frame, else the innermost frame); None off CUDA."""
    if device.type != "cuda":
        return None
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    sites: Counter = Counter()

    def show(message, category, filename, lineno, file=None, line=None):
        # the sync warnings, not set_sync_debug_mode's own "Synchronization debug mode is a
        # prototype feature" notice (it named warnings.py as a sync site in one run)
        if "synchroniz" not in str(message) or "prototype feature" in str(message):
            return
        stack = traceback.extract_stack()[:-1]
        ours = [f for f in stack if os.path.abspath(f.filename).startswith(os.path.join(root, "livip3d"))]
        where = ours[-1] if ours else stack[-1]
        site = f"{os.path.relpath(where.filename, root)}:{where.lineno} ({where.line.strip() if where.line else '?'})"
        sites[site] += 1

    _sync(device)
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        warnings.showwarning = show
        torch.cuda.set_sync_debug_mode("warn")
        try:
            fn()
        finally:
            torch.cuda.set_sync_debug_mode("default")
            _sync(device)
    return sites


# --- stages ----------------------------------------------------------------------------------

class _StageTimer:
    """Times the stages of `STAGES` with CUDA events (perf_counter on CPU) recorded by forward
    hooks (modules) and wrappers (tracker methods); a stage entered inside another is not
    counted twice."""

    def __init__(self, model: torch.nn.Module, device: torch.device):
        self.device, self.depth, self.marks = device, 0, []
        self.handles: list = []
        self.patched: list[tuple[Any, str]] = []
        for stage, paths in STAGES.items():
            for path in paths:
                owner_path, _, attr = path.rpartition(".")
                owner = model.get_submodule(owner_path) if owner_path else model
                target = getattr(owner, attr)
                if isinstance(target, torch.nn.Module):
                    self.handles.append(target.register_forward_pre_hook(lambda *a, s=stage: self._enter(s)))
                    self.handles.append(target.register_forward_hook(lambda *a, s=stage: self._leave(s)))
                else:
                    setattr(owner, attr, self._wrap(target, stage))
                    self.patched.append((owner, attr))

    def _mark(self):
        if self.device.type == "cuda":
            event = torch.cuda.Event(enable_timing=True)
            event.record()
            return event
        return time.perf_counter()

    def _enter(self, stage: str) -> None:
        self.depth += 1
        if self.depth == 1:
            self.marks.append([stage, self._mark(), None])

    def _leave(self, stage: str) -> None:
        self.depth -= 1
        if self.depth == 0:
            self.marks[-1][2] = self._mark()

    def _wrap(self, method: Callable, stage: str) -> Callable:
        def timed(*args, **kwargs):
            self._enter(stage)
            try:
                return method(*args, **kwargs)
            finally:
                self._leave(stage)
        return timed

    def elapsed_ms(self, start, end) -> float:
        return start.elapsed_time(end) if self.device.type == "cuda" else (end - start) * 1e3

    def remove(self) -> None:
        for handle in self.handles:
            handle.remove()
        for owner, attr in self.patched:
            delattr(owner, attr)  # the instance attribute shadowed the class's method


def _bench_stages(case: _Case, precision: str, quick: bool) -> list[dict[str, Any]]:
    device = case.device
    fn = case.frame_fn("fused", precision)
    for _ in range(2):
        fn()
    timer = _StageTimer(case.model, device)
    totals, per_stage = [], {stage: [] for stage in [*STAGES, "other (glue, box decoding)"]}
    try:
        for _ in range(STAGE_REPEATS[(device.type, quick)]):
            timer.marks = []
            _sync(device)
            start = timer._mark()
            fn()
            end = timer._mark()
            _sync(device)
            total = timer.elapsed_ms(start, end)
            sums = dict.fromkeys(STAGES, 0.0)
            for stage, a, b in timer.marks:
                sums[stage] += timer.elapsed_ms(a, b)
            for stage, value in sums.items():
                per_stage[stage].append(value)
            per_stage["other (glue, box decoding)"].append(total - sum(sums.values()))
            totals.append(total)
    finally:
        timer.remove()
    total = statistics.median(totals)
    rows = []
    for stage, values in per_stage.items():
        median = statistics.median(values)
        values = sorted(values)
        label = precision if device.type == "cuda" else "fp32"
        rows.append(dict(op=f"model stage (fused, {label})", variant=f"{stage}: {median / total:.0%}",
                         cloud=case.label, median_ms=median, p10_ms=values[len(values) // 10],
                         p90_ms=values[(9 * len(values)) // 10], min_ms=values[0], repeats=len(values),
                         bytes=0, gb_per_s=None, peak_mib=None, agrees=None, speedup=None, stage=stage,
                         share=median / total))
    shares = ", ".join(f"{r['stage']} {r['share']:.0%}" for r in rows)
    rows.append(dict(info=f"stages of one frame ({case.label}, fused, {label}; median of {len(totals)} frames, "
                          f"total {total:.2f} ms): {shares}"))
    return rows


# --- the benchmarks --------------------------------------------------------------------------

def _safe_add(bench: OpBench, name: str, fn: Callable, check: Callable[[Any], tuple[bool | None, str | None]]):
    """Adds a variant after one call; a variant that fails (e.g. a dtype the fused op refuses
    under autocast) becomes a skipped row with the error, not a crashed benchmark."""
    try:
        out = fn()
        agrees, note = check(out)
    except Exception as error:  # noqa: BLE001 - reported, not hidden
        bench.skip(name, f"failed: {type(error).__name__}: {str(error).splitlines()[0][:200]}")
        return
    bench.add(name, fn, agrees, **({"note": note} if note else {}))


def _bench_frame(case: _Case, quick: bool) -> list[dict[str, Any]]:
    device = case.device
    cuda = device.type == "cuda"
    precisions = [FP32, BF16, BF16_BACKBONES] if cuda else [FP32]
    with _tf32(False):  # the agreement check in strict fp32
        expected = case.frame_fn("reference", FP32)()
    context = dict(cloud=case.label)
    bench = OpBench("model frame (forward_frame, tracks carried)", context, device, quick, case.input_bytes, log=_log)
    bench.add("reference", case.frame_fn("reference", FP32), None)  # fp32/TF32 on CUDA (the info line says)
    for precision in precisions:
        name = "fused" + (f", {precision}" if cuda else ", fp32")
        if precision == FP32:
            def check(out, tol=1e-3):
                with _tf32(False):
                    ok, err = _agree_outputs(case.frame_fn("fused", FP32)(), expected, tol)
                return ok, f"max abs diff to the reference (strict fp32) {err:.2e}"
        else:
            def check(out, precision=precision):
                _, err = _agree_outputs(out, expected, 0)
                return None, f"{precision} vs fp32 reference: max abs diff {err:.2e} (differs by design)"
        _safe_add(bench, name, case.frame_fn("fused", precision), check)
    if cuda:
        def check_graphs(out):
            with _tf32(False):
                ok, err = _agree_outputs(case.frame_fn("fused", FP32, graphs=True)(), expected, 1e-3)
            return ok, f"max abs diff to the reference (strict fp32) {err:.2e}"

        _safe_add(bench, f"fused, {FP32}, {GRAPHS}", case.frame_fn("fused", FP32, graphs=True), check_graphs)
        _safe_add(bench, f"fused, {BF16_BACKBONES}, {GRAPHS}", case.frame_fn("fused", BF16_BACKBONES, graphs=True),
                  lambda out: (None, None))
        if case.model.config.birth_nms_radius <= 0:  # the birth suppression runs on the host
            _safe_add(bench, f"fused, {FP32}, {HEAD_GRAPHS}", case.frame_fn("fused", FP32, head_graphs=True),
                      lambda out: (None, f"Nq {TRACK_CAPACITY} + {case.model.config.num_queries} (fixed slots)"))
            _safe_add(bench, f"fused, {BF16_BACKBONES}, {HEAD_GRAPHS}",
                      case.frame_fn("fused", BF16_BACKBONES, head_graphs=True), lambda out: (None, None))
            _safe_add(bench, f"fused, {BF16_BACKBONES}, {FRAME_GRAPHS}",
                      case.frame_fn("fused", BF16_BACKBONES, head_graphs=True, encoder_graphs=True),
                      lambda out: (None, None))
        else:
            for name in (f"fused, {FP32}, {HEAD_GRAPHS}", f"fused, {BF16_BACKBONES}, {HEAD_GRAPHS}",
                         f"fused, {BF16_BACKBONES}, {FRAME_GRAPHS}"):
                bench.skip(name, "needs birth_nms_radius 0 (the suppression runs on the host)")
        _safe_add(bench, f"fused, {FP32}, {NCHW}", case.frame_fn("fused", FP32, channels_last=False),
                  lambda out: (None, None))
    if not cuda:
        bench.skip("fused, bf16 autocast", "CUDA only (the target is on an H100)")
    rows = bench.finish()
    for row in rows:
        if "median_ms" in row:
            row["gb_per_s"] = None  # min MB here = the frame's sensor input, not the traffic
    return rows


def _bench_decoder_and_qgdf(case: _Case, quick: bool) -> list[dict[str, Any]]:
    device = case.device
    model = case.model
    query, query_pos, reference, sensors = case.decoder_inputs()
    qgdf = model.decoder.layers[0].cross_attn
    rows = []
    for op, call in (("decoder (6 layers)" if case.name == "paper" else "decoder",
                      lambda: model.decoder(query, query_pos, reference, sensors)["box_code"]),
                     ("QGDF (layer-0 cross-attention)", lambda: qgdf(query, query_pos, reference, **sensors)[0])):
        def fn(backend, precision=FP32, call=call):
            def step():
                model.set_backend(backend)
                with torch.no_grad(), _autocast(device, precision):
                    return call()
            return step

        with _tf32(False):
            expected = fn("reference")()
        bench = OpBench(op, dict(cloud=case.label), device, quick,
                        tensor_bytes(sensors["mlvl_feats"], sensors["bev"], query, query_pos), log=_log)
        bench.add("reference", fn("reference"), None)

        def check(out, fn=fn, expected=expected):
            with _tf32(False):
                ok, err = _close(fn("fused")(), expected, 1e-3)
            return ok, None

        _safe_add(bench, "fused" + (f", {FP32}" if device.type == "cuda" else ", fp32"), fn("fused"), check)
        if device.type == "cuda":
            _safe_add(bench, f"fused, {BF16}", fn("fused", BF16), lambda out: (None, None))
            if op.startswith("decoder"):
                def graphed():
                    model.set_backend("fused")
                    with torch.no_grad():
                        return case.graphs(query, query_pos, reference, sensors)["box_code"]

                def check_graphs(out):
                    with _tf32(False):
                        graphed()  # a new signature (TF32 off): eager, then captured
                        ok, err = _close(graphed(), expected, 1e-3)
                    return ok, None

                _safe_add(bench, f"fused, {FP32}, {GRAPHS}", graphed, check_graphs)
        rows += bench.finish()
    for row in rows:
        if "median_ms" in row:
            row["gb_per_s"] = None

    if device.type == "cuda":
        verdicts = {}
        for backend in ("fused", "reference"):
            def decode(backend=backend):
                model.set_backend(backend)
                with torch.no_grad():
                    return model.decoder(query, query_pos, reference, sensors)
            verdicts[backend] = sync_sites(decode, device)
        frame_sites = sync_sites(case.frame_fn("fused", FP32), device)
        fused = verdicts["fused"]
        rows.append(dict(info=f"host sync inside the decoder ({case.label}, fused): "
                              + ("none (no sync-debug warning)" if not fused else "YES at " + "; ".join(fused))))
        rows.append(dict(info=f"host syncs inside the decoder, reference backend: "
                              + ("none" if not verdicts["reference"] else "; ".join(verdicts["reference"]))))
        rows.append(dict(info=f"host syncs in the whole frame (fused, outside the decoder: pillars, tracking): "
                              + ("none" if not frame_sites else "; ".join(frame_sites))))
        for row in rows:
            if row.get("op", "").startswith("decoder") and row.get("variant") == f"fused, {FP32}":
                row["target"] = "no host sync inside the decoder (torch.cuda.set_sync_debug_mode)"
                row["target_met"] = not fused
                row["host_syncs"] = fused
    else:
        rows.append(dict(info="host sync check of the decoder: CUDA only (not run on CPU)"))
    return rows


def _targets(rows: list[dict[str, Any]], case: _Case) -> None:
    if case.device.type != "cuda" or case.name != "paper":
        return
    card = torch.cuda.get_device_name(case.device)
    on = "" if "H100" in card else f" [measured on {card}, not an H100]"
    frame_rows = [r for r in rows if r.get("op", "").startswith("model frame") and "median_ms" in r]
    reference = next((r for r in frame_rows if r["variant"] == "reference"), None)
    for row in frame_rows:
        # the bf16 target goes on both bf16 variants: full-model autocast and bf16 backbones
        for precision, key in ((FP32, "fp32"), (BF16, "bf16"), (BF16_BACKBONES, "bf16")):
            variants = tuple(f"fused, {precision}{suffix}"
                             for suffix in ("", f", {GRAPHS}", f", {HEAD_GRAPHS}", f", {FRAME_GRAPHS}"))
            if row["variant"] in variants and (case.image_size, key) in TARGET_MS:
                limit = TARGET_MS[(case.image_size, key)]
                row["target"] = f"<= {limit:g} ms per frame on H100{on}"
                row["target_met"] = row["median_ms"] <= limit
    fused = next((r for r in frame_rows if r["variant"] == f"fused, {FP32}"), None)
    if reference is not None and fused is not None:
        speedup = reference["median_ms"] / fused["median_ms"]
        reference["target"] = f"fused {FP32} >= {TARGET_SPEEDUP}x this reference-backend frame (got {speedup:.2f}x){on}"
        reference["target_met"] = speedup >= TARGET_SPEEDUP


def run(device: torch.device | str, quick: bool) -> list[dict[str, Any]]:
    """The model latency benchmarks on `device` (paper model on CUDA, tiny model on CPU)."""
    device = torch.device(device)
    cuda = device.type == "cuda"
    name, sizes = ("paper", CUDA_SIZES) if cuda else ("tiny", CPU_SIZES)
    rows: list[dict[str, Any]] = []
    if cuda:
        rows.append(dict(info=f"model: 'reference' and 'fused, fp32/TF32' rows run fp32 with TF32 on (torch.backends.cuda.matmul.allow_tf32 = "
                              f"torch.backends.cudnn.allow_tf32 = True); agreement checked in strict fp32 (TF32 off); "
                              f"torch.backends.cudnn.benchmark = True (fixed frame sizes); channels-last backbones "
                              f"(ModelConfig.channels_last) unless a row says NCHW; '{GRAPHS}': LiViP3D.use_cuda_graphs"))
    else:
        rows.append(dict(info="model: CPU smoke run of the tiny model on tiny scenes (fp32); not the paper "
                              "model, its times say nothing about the H100 targets"))
    for size in sizes:
        case = _Case(name, size, device)
        rows.append(dict(info=f"model {case.label}: batch 1, 6 cameras {size[1]}x{size[0]}, 10 sweeps, "
                              f"{len(case.state)} tracks carried from frame t-1 (+{case.model.config.num_queries} "
                              f"learned queries), eval + no_grad"))
        case_rows: list[dict[str, Any]] = []
        with (_tf32(True) if cuda else contextlib.nullcontext()), (_cudnn_benchmark() if cuda else contextlib.nullcontext()):
            case_rows += _bench_frame(case, quick)
            case_rows += _bench_decoder_and_qgdf(case, quick)
            for precision in ([FP32, BF16, BF16_BACKBONES] if cuda else [FP32]):
                try:
                    case_rows += _bench_stages(case, precision, quick)
                except Exception as error:  # noqa: BLE001
                    case_rows.append(dict(op=f"model stage (fused, {precision})", variant="all", cloud=case.label,
                                          skipped=f"failed: {type(error).__name__}: {error}"))
        if cuda:
            case_rows.append(dict(info=f"model {case.label}: peak CUDA memory of the process so far "
                                       f"{torch.cuda.max_memory_allocated(device) / 2**30:.2f} GiB "
                                       f"(of {torch.cuda.get_device_properties(device).total_memory / 2**30:.0f} GiB)"))
        _targets(case_rows, case)
        rows += case_rows
        del case
        if cuda:
            torch.cuda.empty_cache()
    return rows
