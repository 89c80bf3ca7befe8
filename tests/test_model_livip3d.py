"""The tiny Li-ViP3D++ end to end on a synthetic clip (CPU): forward, backward, backends, training."""
import copy
import dataclasses

import pytest
import torch

from livip3d.data.scenes import clip, make_scene, tiny_config
from livip3d.metrics import end_to_end_metrics
from livip3d.models import build_model, clip_loss, detections, mean_lidar_weight


@pytest.fixture(scope="module")
def frames():
    return clip(make_scene(tiny_config(), seed=0)).frames


def test_tiny_forward_backward(frames):
    torch.manual_seed(0)
    model = build_model("tiny").train()
    outputs = model(frames)
    assert len(outputs) == 3
    num_queries = model.config.num_queries
    for out in outputs:
        nq = out["scores"].shape[0]
        assert nq >= num_queries
        assert out["boxes"].shape == (nq, 9) and out["trajectories"].shape == (nq, 6, 12, 2)
        assert out["trajectory_probs"].shape == (nq, 6) and out["gates"].shape == (2, nq, 2)
        assert out["track_ids"].shape == (nq,) and out["gt_index"].shape == (nq,)
    # matched learned queries become tracks, which enter the next frame
    assert outputs[1]["scores"].shape[0] == num_queries + int((outputs[0]["track_ids"] >= 0).sum())
    losses = clip_loss(outputs, frames, model.pc_range)
    assert torch.isfinite(losses["total"])
    losses["total"].backward()
    no_grad = [n for n, p in model.named_parameters() if p.grad is None]
    assert not [n for n in no_grad if not n.startswith("tracker.query_update") and "query_norm" not in n], no_grad


def test_tiny_inference_tracks_and_metrics(frames):
    torch.manual_seed(0)
    model = build_model("tiny", birth_score=0.0, birth_nms_radius=0.0).eval()
    with torch.no_grad():
        outputs = model(frames)
    first = outputs[0]["track_ids"]
    assert (first >= 0).all()  # birth score 0 and no birth NMS: every learned query is born
    assert outputs[1]["track_ids"][: len(first)].tolist() == first.tolist()  # ids persist
    metrics = end_to_end_metrics([detections(o) for o in outputs],
                                 [dict(centers=f.boxes[:, :2].numpy(), labels=f.labels.numpy(),
                                       future=f.future.numpy(), future_valid=f.future_valid.numpy()) for f in frames])
    assert "EPA" in metrics and "mAP" in metrics
    assert 0.1 <= mean_lidar_weight(outputs) <= 0.9  # the early gate floor is 0.1


def test_tiny_birth_nms_leaves_no_close_same_class_births(frames):
    torch.manual_seed(0)
    model = build_model("tiny", birth_score=0.0).eval()  # the tiny config's birth NMS (3 m, class-aware)
    radius = model.config.birth_nms_radius
    assert radius > 0 and model.config.birth_nms_class_aware
    with torch.no_grad():
        first = model(frames[:1])[0]
    born = first["track_ids"] >= 0
    assert 0 < int(born.sum()) < born.numel()
    xy, labels = first["boxes"][born, :2], first["labels"][born]
    distance = torch.cdist(xy, xy) + torch.eye(len(xy)) * 1e9
    same = labels[:, None] == labels[None, :]
    assert not bool(((distance <= radius) & same).any())


def test_state_dict_round_trip_keeps_schedule(frames):
    torch.manual_seed(0)
    model = build_model("tiny", image_size_mode="padded").eval()
    model.set_training_step(5000)
    assert model.decoder.layers[1].cross_attn.gate_schedule.current() == (1.0, 0.0)
    fresh = build_model("tiny", image_size_mode="padded").eval()
    fresh.load_state_dict(model.state_dict())
    assert fresh.decoder.layers[0].cross_attn.gate_schedule.current() == (1.0, 0.0)
    with torch.no_grad():
        a, b = model(frames[:1])[0], fresh(frames[:1])[0]
    torch.testing.assert_close(a["boxes"], b["boxes"])
    with pytest.raises(ValueError, match="image_size_mode"):
        build_model("tiny", image_size_mode="cropped")


def test_missing_modalities_and_bad_input(frames):
    torch.manual_seed(0)
    model = build_model("tiny").eval()
    with torch.no_grad():
        for modalities in (("camera",), ("lidar",)):
            out = model(frames[:1], modalities=modalities)[0]
            assert torch.isfinite(out["boxes"]).all()
        empty = dataclasses.replace(frames[0], points=frames[0].points[:0])
        assert torch.isfinite(model([empty])[0]["boxes"]).all()
        with pytest.raises(ValueError, match="images"):
            model([dataclasses.replace(frames[0], images=frames[0].images[:5])])
        with pytest.raises(ValueError, match="lidar2img"):
            model([dataclasses.replace(frames[0], lidar2img=frames[0].lidar2img[:, :3])])
        with pytest.raises(ValueError, match="points"):
            model([dataclasses.replace(frames[0], points=frames[0].points[:, :4])])


def test_missing_cameras_are_never_read(frames):
    """A camera marked missing (Frame.camera_valid) contributes nothing: its image may hold NaN or
    anything else without changing the outputs, the rest of the rig is still used, and a full mask
    is the same as none."""
    torch.manual_seed(0)
    model = build_model("tiny").double().eval()
    frame = dataclasses.replace(frames[0], images=frames[0].images.double(), lidar2img=frames[0].lidar2img.double())
    valid = torch.tensor([True, False, True, True, False, True])
    nan_images = frame.images.clone()
    nan_images[~valid] = float("nan")
    other_images = frame.images.clone()
    other_images[~valid] = torch.rand_like(other_images[~valid])
    with torch.no_grad():
        full = model([frame])[0]
        same = model([dataclasses.replace(frame, camera_valid=torch.ones(6, dtype=torch.bool))])[0]
        a = model([dataclasses.replace(frame, images=nan_images, camera_valid=valid)])[0]
        b = model([dataclasses.replace(frame, images=other_images, camera_valid=valid)])[0]
        none = model([dataclasses.replace(frame, images=nan_images, camera_valid=torch.zeros(6, dtype=torch.bool))])[0]
    for key in ("boxes", "scores", "trajectories", "gates"):
        torch.testing.assert_close(same[key], full[key], rtol=0, atol=0)
        assert torch.isfinite(a[key]).all() and torch.isfinite(none[key]).all(), key
        torch.testing.assert_close(b[key], a[key], rtol=0, atol=0)
    assert not torch.equal(a["boxes"], full["boxes"])  # the two missing cameras did matter before
    # training through a frame with missing cameras gives finite gradients
    model.train()
    model.zero_grad()
    out = model([dataclasses.replace(frame, images=nan_images, camera_valid=valid)], use_ground_truth=False)[0]
    (out["boxes"].sum() + out["trajectories"].sum()).backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
    for bad in (torch.ones(5, dtype=torch.bool), torch.ones(6), [True] * 6):
        with pytest.raises(ValueError, match="camera_valid"):
            model([dataclasses.replace(frame, camera_valid=bad)])


def test_fused_and_reference_backends_agree(frames):
    torch.manual_seed(0)
    model = build_model("tiny", backend="reference").double().eval()
    short = frames[:2]
    with torch.no_grad():
        ref = model(short, use_ground_truth=True)
        model.set_backend("fused")
        fused = model(short, use_ground_truth=True)
    for a, b in zip(ref, fused):
        for key in ("boxes", "scores", "trajectories", "gates"):
            torch.testing.assert_close(b[key], a[key], rtol=1e-7, atol=1e-7)
        assert torch.equal(a["track_ids"], b["track_ids"])


def test_backends_agree_on_gradients_in_training(frames):
    torch.manual_seed(0)
    model = build_model("tiny", backend="reference", num_queries=8).double().train()
    short = frames[:2]
    grads = {}
    for backend in ("reference", "fused"):
        model.set_backend(backend)
        model.zero_grad()
        outputs = model(short)
        clip_loss(outputs, short, model.pc_range)["total"].backward()
        grads[backend] = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    assert grads["fused"].keys() == grads["reference"].keys()
    for name, grad in grads["reference"].items():
        torch.testing.assert_close(grads["fused"][name], grad, rtol=1e-6, atol=1e-8, msg=name)


def test_one_opset_and_one_gate_schedule_shared_by_construction():
    """Every module that calls an op holds the model's one `OpSet`, every decoder layer the
    model's `GateSchedule` (in every layer's state_dict keys, as old checkpoints have them);
    `set_backend` switches them all, and a deep copy of the model shares its own ones."""
    torch.manual_seed(0)
    model = build_model("tiny")
    def holders(m):
        return [m.pillars] + [layer.cross_attn for layer in m.decoder.layers]

    for candidate in (model, copy.deepcopy(model)):
        assert all(h.ops is candidate.ops for h in holders(candidate))
        assert all(layer.cross_attn.gate_schedule is candidate.gate_schedule for layer in candidate.decoder.layers)
    copied = copy.deepcopy(model)
    assert copied.ops is not model.ops and copied.gate_schedule is not model.gate_schedule
    keys = model.state_dict().keys()
    assert all(f"decoder.layers.{i}.cross_attn.gate_schedule.step" in keys for i in range(len(model.decoder.layers)))
    model.set_backend("reference")
    assert model.backend == "reference" and all(not h.ops.fused for h in holders(model)) and copied.backend == "fused"
    with pytest.raises(ValueError, match="backend"):
        model.set_backend("cuda")
    assert model.backend == "reference"


def test_paper_model_builds():
    model = build_model("paper", image_backbone="small", image_backbone_kwargs=dict(widths=(64, 128, 256)))
    assert model.config.embed_dims == 256 and len(model.decoder.layers) == 6
    assert model.tracker.num_queries == 300 and model.pillars.grid_size == (512, 512)


def test_few_steps_reduce_loss(frames):
    torch.manual_seed(0)
    model = build_model("tiny", num_queries=12).train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=3e-3)
    history = []
    for step in range(6):
        model.set_training_step(step)
        losses = clip_loss(model(frames[:1]), frames[:1], model.pc_range)
        optimizer.zero_grad()
        losses["total"].backward()
        optimizer.step()
        history.append({key: float(value.detach()) for key, value in losses.items()})
    assert history[-1]["total"] < 0.8 * history[0]["total"], history
    assert history[-1]["classification"] < history[0]["classification"], history
    assert history[-1]["box"] < history[0]["box"], history


def test_training_on_degenerate_frames(frames):
    """A frame without ground truth and a frame without LiDAR points train without error."""
    torch.manual_seed(0)
    model = build_model("tiny", num_queries=8).train()
    first = frames[0]
    no_truth = dataclasses.replace(first, boxes=first.boxes[:0], labels=first.labels[:0],
                                   track_ids=first.track_ids[:0], future=first.future[:0],
                                   future_valid=first.future_valid[:0])
    no_points = dataclasses.replace(frames[1], points=frames[1].points[:0])
    short = [no_truth, no_points]
    outputs = model(short)
    assert (outputs[0]["gt_index"] == -1).all() and (outputs[0]["track_ids"] == -1).all()
    losses = clip_loss(outputs, short, model.pc_range)
    losses["total"].backward()
    assert torch.isfinite(losses["total"])


def test_cuda_graphs_pass_through_off_cuda(frames):
    """use_cuda_graphs on a CPU model: every call runs the decoder eagerly, same outputs."""
    torch.manual_seed(0)
    model = build_model("tiny").eval()
    with torch.no_grad():
        want = model(frames[:2], use_ground_truth=False)
        model.use_cuda_graphs()
        got = model(frames[:2], use_ground_truth=False)
    assert model.decoder_graphs is not None and not model.decoder_graphs.graphs
    for a, b in zip(got, want):
        assert torch.equal(a["boxes"], b["boxes"])
    with pytest.raises(ValueError, match="max_graphs"):
        model.use_cuda_graphs(max_graphs=0)
