"""The Li-ViP3D++ model on the GPU: the fused CUDA ops inside the whole model, against the
reference backend on the same device and against the CPU; a training step; the paper shape."""
import pytest
import torch

from benchmarks.bench_model import sync_sites
from livip3d.data.scenes import clip, make_scene, tiny_config
from livip3d.models import build_model, clip_loss

pytestmark = pytest.mark.cuda


@pytest.fixture(scope="module")
def frames():
    return clip(make_scene(tiny_config(), seed=3)).frames


def on_cuda(frames):
    return [f.to("cuda") for f in frames]


def test_tiny_fused_matches_reference_on_cuda(frames):
    torch.manual_seed(0)
    model = build_model("tiny", backend="reference").double().cuda().eval()
    short = on_cuda(frames[:2])
    with torch.no_grad():
        ref = model(short, use_ground_truth=True)
        model.set_backend("fused")
        fused = model(short, use_ground_truth=True)
    for a, b in zip(ref, fused):
        assert b["boxes"].is_cuda
        for key in ("boxes", "scores", "trajectories", "gates"):
            torch.testing.assert_close(b[key], a[key], rtol=1e-7, atol=1e-7, msg=key)
        assert torch.equal(a["track_ids"], b["track_ids"])


def test_tiny_cuda_matches_cpu(frames):
    torch.manual_seed(0)
    model = build_model("tiny").double().eval()
    with torch.no_grad():
        cpu = model(frames[:2], use_ground_truth=True)
        model.cuda()
        gpu = model(on_cuda(frames[:2]), use_ground_truth=True)
    for a, b in zip(cpu, gpu):
        for key in ("boxes", "scores", "trajectories", "gates"):
            torch.testing.assert_close(b[key].cpu(), a[key], rtol=1e-7, atol=1e-7, msg=key)


def test_tiny_gradients_match_reference_on_cuda(frames):
    torch.manual_seed(0)
    model = build_model("tiny", backend="reference", num_queries=8).double().cuda().train()
    short = on_cuda(frames[:2])
    grads = {}
    for backend in ("reference", "fused"):
        model.set_backend(backend)
        model.zero_grad()
        clip_loss(model(short), short, model.pc_range)["total"].backward()
        grads[backend] = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    assert grads["fused"].keys() == grads["reference"].keys()
    for name, grad in grads["reference"].items():
        torch.testing.assert_close(grads["fused"][name], grad, rtol=1e-6, atol=1e-8, msg=name)


def test_tiny_float32_training_step_on_cuda(frames):
    torch.manual_seed(0)
    model = build_model("tiny").cuda().train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3)
    data = on_cuda(frames)
    losses = []
    for _ in range(3):
        optimizer.zero_grad()
        loss = clip_loss(model(data), data, model.pc_range)["total"]
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
    assert all(torch.isfinite(torch.tensor(losses)))
    assert all(torch.isfinite(p).all() for p in model.parameters())


@pytest.mark.slow
def test_paper_shape_forward_on_cuda():
    """The paper configuration (E = 256, 6 layers, 300 queries, 512 x 512 pillars, ResNet-50: the
    built-in copy when torchvision is absent) on one clip."""
    scene = make_scene(tiny_config(), seed=0)
    torch.manual_seed(0)
    model = build_model("paper").cuda().eval()
    with torch.no_grad():
        outputs = model(on_cuda(clip(scene).frames[:1]))
    assert outputs[0]["boxes"].shape[0] >= 300 and torch.isfinite(outputs[0]["boxes"]).all()


def test_decoder_makes_no_host_sync(frames):
    """No host sync inside the decoder (docs/design.md §12.4; torch.cuda.set_sync_debug_mode("error") raises
    on any), on the fused backend, tracks carried or not."""
    torch.manual_seed(0)
    model = build_model("tiny").cuda().eval()
    frame = on_cuda(frames[:1])[0]
    with torch.no_grad():
        sensors = model.sensors(frame, ("camera", "lidar"))
        query, query_pos, reference = model.tracker.queries(model.tracker.empty_state(torch.device("cuda")))
        model.decoder(query, query_pos, reference, sensors)  # warm-up: lazy initialization may sync
        torch.cuda.synchronize()
        torch.cuda.set_sync_debug_mode("error")
        try:
            out = model.decoder(query, query_pos, reference, sensors)
        finally:
            torch.cuda.set_sync_debug_mode(0)
    assert out["box_code"].is_cuda and torch.isfinite(out["box_code"]).all()


def test_host_syncs_per_frame_on_cuda(frames):
    """The model's host syncs per frame on CUDA, docs/design.md §12.5: at inference the tracker's
    one and the birth suppression's copy (tiny: radius 3 m; the image size stays on the CPU);
    a training step adds the losses' three."""
    torch.manual_seed(0)
    clip_frames = on_cuda(frames)
    model = build_model("tiny").cuda()
    with torch.no_grad():
        model.eval()(clip_frames)  # warm-up: lazy initialization may sync
        inference = sync_sites(lambda: model(clip_frames), torch.device("cuda"))
    assert clip_frames[0].image_size.device.type == "cpu"
    assert sum(inference.values()) <= 2 * len(clip_frames), inference
    model.train()
    clip_loss(model(clip_frames), clip_frames, model.pc_range)["total"].backward()
    training = sync_sites(lambda: clip_loss(model(clip_frames), clip_frames, model.pc_range)["total"].backward(),
                          torch.device("cuda"))
    assert sum(training.values()) <= 5 * len(clip_frames), training


def test_decoder_cuda_graphs_match_eager(frames):
    """use_cuda_graphs: eager on a signature's first call, captured on its second, replayed after;
    every call equals the eager decoder on the same inputs, new inputs included."""
    torch.manual_seed(0)
    model = build_model("tiny").cuda().eval()
    cuda_frames = on_cuda(frames[:2])
    model.use_cuda_graphs(max_graphs=2)
    with torch.no_grad():
        sensors = [model.sensors(f, ("camera", "lidar")) for f in cuda_frames]
        query, query_pos, reference = model.tracker.queries(model.tracker.empty_state(torch.device("cuda")))
        for step in range(4):
            s = sensors[step % 2]
            got = model.decoder_graphs(query, query_pos, reference, s)
            want = model.decoder(query, query_pos, reference, s)
            for key in ("hidden", "cls_logits", "box_code", "reference_points", "gates"):
                torch.testing.assert_close(got[key], want[key], rtol=1e-5, atol=1e-6, msg=f"call {step}: {key}")
        assert len(model.decoder_graphs.graphs) == 1
        # a new query count is a new signature: eager first, then its own graph (LRU of 2)
        for _ in range(2):
            got = model.decoder_graphs(query[:-3], query_pos[:-3], reference[:, :-3], sensors[0])
        want = model.decoder(query[:-3], query_pos[:-3], reference[:, :-3], sensors[0])
        torch.testing.assert_close(got["box_code"], want["box_code"], rtol=1e-5, atol=1e-6)
        assert len(model.decoder_graphs.graphs) == 2
        outputs = model(cuda_frames, use_ground_truth=False)  # the whole model through the graphs
    model.use_cuda_graphs(False)
    with torch.no_grad():
        eager = model(cuda_frames, use_ground_truth=False)
    for a, b in zip(outputs, eager):
        torch.testing.assert_close(a["boxes"], b["boxes"], rtol=1e-5, atol=1e-5)
    assert model.decoder_graphs is None


def _capacity_model(**overrides):
    """Tiny, with fixed track slots and births by the score rule alone; every learned query
    scoring above 0 is born and no track dies, so that every frame has births and tracks."""
    torch.manual_seed(0)
    settings = dict(num_queries=12, track_capacity=40, birth_nms_radius=0.0, birth_score=0.0, death_score=0.0)
    settings.update(overrides)
    return build_model("tiny", **settings).cuda().eval()


def test_decoder_and_tracking_graphs_match_eager(frames):
    """use_cuda_graphs(scope="decoder_and_tracking") with a track capacity: the decoder, memory
    attention, prediction and the tracker's update replayed as one graph per signature (the
    last frame of a clip, without a next pose, is another) give the eager frames' outputs and
    the same tracks, clip after clip."""
    model = _capacity_model()
    clip_frames = on_cuda(frames)
    with torch.no_grad():
        eager = model(clip_frames)
        eager_state = model.last_state
        model.use_cuda_graphs(scope="decoder_and_tracking")
        for run in range(3):  # eager (first sight of each signature), captured, replayed
            graphed = model(clip_frames)
            for index, (a, b) in enumerate(zip(eager, graphed)):
                assert torch.equal(a["track_ids"], b["track_ids"]), (run, index)
                assert torch.equal(a["query_valid"], b["query_valid"])
                for key in ("boxes", "scores", "trajectories", "trajectory_probs", "gates"):
                    torch.testing.assert_close(b[key], a[key], rtol=1e-5, atol=1e-5, msg=f"run {run}, frame {index}: {key}")
            assert torch.equal(model.last_state.track_ids, eager_state.track_ids)
            assert int(model.last_state.next_id) == int(eager_state.next_id)
        assert len(model.head_graphs.graphs) == 2
    with pytest.raises(ValueError, match="scope"):
        model.use_cuda_graphs(scope="everything")


def test_decoder_and_tracking_graphs_need_a_capacity(frames):
    """Without a track capacity (or with the birth suppression on) the head is not captured: the
    decoder alone is, and the outputs are the eager ones."""
    for overrides in (dict(track_capacity=0), dict(birth_nms_radius=3.0)):
        model = _capacity_model(**overrides)
        clip_frames = on_cuda(frames)
        with torch.no_grad():
            eager = model(clip_frames)
            model.use_cuda_graphs(scope="decoder_and_tracking")
            for _ in range(3):
                graphed = model(clip_frames)
        assert not model.head_graphs.graphs and model.decoder_graphs.graphs, overrides
        for a, b in zip(eager, graphed):
            assert torch.equal(a["track_ids"], b["track_ids"])
            torch.testing.assert_close(b["boxes"], a["boxes"], rtol=1e-5, atol=1e-5)


def test_a_track_capacity_leaves_one_sync_per_clip(frames):
    """Fixed track slots and the score rule: no frame waits for the host, eagerly or replayed
    from graphs; the one sync is the clip's count of refused births, after its last frame."""
    model = _capacity_model()
    clip_frames = on_cuda(frames)
    with torch.no_grad():
        for graphs, scope in ((False, "decoder"), (True, "decoder_and_tracking"), (True, "frame")):
            model.use_cuda_graphs(graphs, scope=scope)
            for _ in range(2):  # warm-up, and the captures
                model(clip_frames)
            syncs = sync_sites(lambda: model(clip_frames), torch.device("cuda"))
            assert sum(syncs.values()) <= 1, (scope, syncs)


def test_frame_graphs_match_eager(frames):
    """use_cuda_graphs(scope="frame"): the encoders' graphs (image backbone + FPN, BEV backbone +
    neck) and the head's give the eager frames' outputs, in float32 and with bf16 backbones
    (against the eager bf16-backbone model: the same casts, replayed)."""
    clip_frames = on_cuda(frames)
    for precision in ("float32", "bfloat16"):
        model = _capacity_model(backbone_precision=precision)
        with torch.no_grad():
            eager = model(clip_frames)
            model.use_cuda_graphs(scope="frame")
            for _ in range(3):
                graphed = model(clip_frames)
            assert len(model.encoder_graphs.graphs) == 2 and model.head_graphs.graphs, precision
            for frame in clip_frames:  # the encoders' replays against their eager calls, frame by frame
                images = frame.images[None].float()
                got, _ = model.encoder_graphs.images(images, True)
                want, _ = model.image_features(images, True)
                for a, b in zip(want, got):
                    torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-5, msg=precision)
                canvas = model.pillars(frame.points).contiguous(memory_format=torch.channels_last)
                torch.testing.assert_close(model.encoder_graphs.bev(canvas), model.bev_from_canvas(canvas),
                                           rtol=1e-5, atol=1e-5, msg=precision)
        for a, b in zip(eager, graphed):
            assert torch.equal(a["track_ids"], b["track_ids"])
            torch.testing.assert_close(b["boxes"], a["boxes"], rtol=1e-4, atol=1e-4, msg=precision)


def test_bf16_backbones_close_to_float32(frames):
    """backbone_precision="bfloat16": the backbones under bf16 autocast, the heads in float32;
    the boxes within bf16's resolution of the float32 model's (an untrained tiny model)."""
    clip_frames = on_cuda(frames[:1])
    with torch.no_grad():
        full = _capacity_model()(clip_frames)[0]
        mixed = _capacity_model(backbone_precision="bfloat16")
        bf16 = mixed(clip_frames)[0]
        levels, _ = mixed.encode_images(clip_frames[0].images)
    assert all(level.dtype == torch.float32 for level in levels)
    for column in range(full["boxes"].shape[1]):  # each box entry within bf16's reach of its own scale
        a, b = full["boxes"][:, column], bf16["boxes"][:, column]
        assert (b - a).abs().max() <= 0.05 * a.abs().max() + 1e-3, column
    assert not torch.equal(bf16["boxes"], full["boxes"])  # the backbones did run in bf16
