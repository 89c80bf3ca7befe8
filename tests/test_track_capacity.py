"""A fixed track capacity (ModelConfig.track_capacity, docs/design.md §12.5): the same tracks,
boxes, trajectories and ids as the variable-size tracker in the slots that are valid, the empty
slots never attended to, births past the free slots refused by score and counted (with a
warning), and no host sync added (the CUDA whole-frame graphs rely on it)."""
from __future__ import annotations

import warnings

import pytest
import torch

from livip3d.data.scenes import make_scene, tiny_config
from livip3d.models import build_model
from livip3d.models.livip3d import detections
from livip3d.models.tracking import TrackState, Tracker

FIELDS = ("boxes", "scores", "labels", "track_ids", "trajectories", "trajectory_probs", "gates")


def _frames(num_frames=4, device="cpu"):
    scene = make_scene(tiny_config(num_frames=num_frames, azimuth_steps=48, num_sweeps=2, image_size=(48, 80)), seed=3)
    return [f.to(device) for f in scene.frames[:num_frames]]


def _model(capacity, num_queries=12, device="cpu", **overrides):
    torch.manual_seed(0)
    # every learned query scoring above 0.0 is born and no track dies: births in every frame
    settings = dict(num_queries=num_queries, birth_score=0.0, death_score=0.0, birth_nms_radius=0.0,
                    track_capacity=capacity)
    settings.update(overrides)
    return build_model("tiny", **settings).to(device, torch.float64).eval()


def _run(model, frames):
    with torch.no_grad():
        return model([f for f in frames])


@pytest.mark.parametrize("nms", [0.0, 3.0], ids=["score-rule", "birth-nms"])
def test_same_tracks_as_the_variable_size_tracker(nms):
    frames = _frames()
    capacity = 64
    variable = _run(_model(0, birth_nms_radius=nms), frames)
    fixed = _run(_model(capacity, birth_nms_radius=nms), frames)
    tracks = 0
    for index, (a, b) in enumerate(zip(variable, fixed)):
        nq = a["scores"].shape[0]
        assert b["scores"].shape[0] == capacity + 12
        # rows of the fixed output: the first `tracks` slots, then the learned queries
        rows = torch.cat([torch.arange(tracks), torch.arange(capacity, capacity + 12)])
        assert nq == tracks + 12
        slot = torch.arange(capacity + 12)
        assert torch.equal(b["query_valid"], (slot < tracks) | (slot >= capacity))
        for name in FIELDS:
            x, y = a[name], b[name][rows] if name != "gates" else b[name][:, rows]
            torch.testing.assert_close(y, x, rtol=1e-9, atol=1e-9, msg=lambda s: f"frame {index}, {name}: {s}")
        assert (b["track_ids"][~b["query_valid"]] == -1).all()
        tracks = int((a["track_ids"] >= 0).sum())
        assert 0 < tracks <= capacity
        for key in detections(a):
            torch.testing.assert_close(torch.as_tensor(detections(b)[key]), torch.as_tensor(detections(a)[key]),
                                       rtol=1e-9, atol=1e-9)
            assert len(detections(b, tracks_only=False)[key]) == len(detections(a, tracks_only=False)[key])
    assert int(fixed[-1]["track_ids"].max()) == int(variable[-1]["track_ids"].max())


def test_births_past_the_capacity_are_refused_by_score_and_counted():
    frames = _frames(3)
    capacity = 18  # 12 births in frame 0, then 12 candidates for 6 free slots
    model = _model(capacity)
    model.float()
    with torch.no_grad(), pytest.warns(RuntimeWarning, match=r"\d+ births .* 18 track slots"):
        outputs = model(frames)
    state = model.last_state
    assert state.capacity == capacity and bool(state.valid.all())
    assert int(state.dropped) == 6 + 12
    second = outputs[1]
    born = (second["track_ids"] >= 0) & (torch.arange(capacity + 12) >= capacity)
    assert int(born.sum()) == 6
    candidates = second["scores"][capacity:]
    assert candidates[born[capacity:]].min() >= candidates[~born[capacity:]].max()  # the highest scores
    ids = state.track_ids
    assert len(set(ids.tolist())) == capacity and int(ids.max()) == capacity - 1  # refused births take no id


def test_no_warning_without_refusals():
    model = _model(64).float()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with torch.no_grad():
            model(_frames(2))
    assert int(model.last_state.dropped) == 0


def test_training_ignores_the_capacity():
    """Training follows the ground truth with a variable-size state (the matching counts rows)."""
    model = _model(64).float().train()
    outputs = model(_frames(2))
    assert model.last_state.valid is None and bool(outputs[0]["query_valid"].all())


def test_empty_state_and_compaction():
    state = TrackState.empty(4, 2, capacity=3)
    assert len(state) == 3 and state.capacity == 3 and not state.valid.any()
    assert (state.track_ids == -1).all() and int(state.next_id) == 0
    full = TrackState(torch.arange(20.).view(5, 4), torch.zeros(5, 4), torch.zeros(5, 3), torch.arange(5),
                      torch.zeros(5, dtype=torch.int64), torch.ones(5, 2, 4), torch.ones(5, 2, dtype=torch.bool),
                      torch.arange(5), valid=torch.ones(5, dtype=torch.bool))
    out = full.compact(torch.tensor([False, True, False, True, False]), 3)
    assert out.track_ids.tolist() == [1, 3, -1] and out.valid.tolist() == [True, True, False]
    assert out.query[2].abs().sum() == 0 and not out.memory_valid[2].any()
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="capacity"):
            TrackState.empty(4, 2, capacity=bad)
    with pytest.raises(ValueError, match="track_capacity"):
        build_model("tiny", track_capacity=-2)


def test_births_that_fit():
    keep = torch.tensor([True, False, True, True, True, True])
    is_track = torch.tensor([True, True, False, False, False, False])
    scores = torch.tensor([0.9, 0.1, 0.5, 0.7, 0.7, 0.2])
    fits, refused = Tracker._births_that_fit(keep, is_track, scores, capacity=3)
    assert fits.tolist() == [True, False, False, True, True, False] and int(refused) == 2


def test_with_capacity_continues_a_variable_size_state():
    """A variable-size state moved into fixed slots continues the clip as the variable one does."""
    frames = _frames(3)
    variable, fixed = _model(0).float(), _model(40).float()
    with torch.no_grad():
        variable(frames[:1])
        state = variable.last_state
        a = variable(frames[1:], state=state)
        b = fixed(frames[1:], state=state.with_capacity(40))
    tracks = len(state)
    rows = torch.cat([torch.arange(tracks), torch.arange(40, 52)])
    torch.testing.assert_close(b[0]["boxes"][rows], a[0]["boxes"], rtol=1e-5, atol=1e-5)
    assert torch.equal(b[0]["track_ids"][rows], a[0]["track_ids"])
    with pytest.raises(ValueError, match="capacity"):
        state.with_capacity(tracks - 1)


def test_graph_scope_on_the_cpu_runs_eagerly():
    frames = _frames(2)
    model = _model(40).float()
    with torch.no_grad():
        want = model(frames)
        model.use_cuda_graphs(scope="decoder_and_tracking")
        got = model(frames)
    assert not model.head_graphs.graphs
    for a, b in zip(want, got):
        assert torch.equal(a["boxes"], b["boxes"]) and torch.equal(a["track_ids"], b["track_ids"])


def test_empty_slots_do_not_suppress_births():
    """The birth suppression anchors on the tracks that live on, never on an empty slot (whose
    decoded centre is wherever a zero query lands): the same births as without a capacity."""
    torch.manual_seed(0)
    tracker = Tracker(embed_dims=8, num_queries=3, memory_length=2, num_heads=2, ffn_dims=16, dropout=0.0,
                      birth_nms_radius=2.0).eval()

    def births(state):
        n = len(state) + 3
        scores = torch.zeros(n)
        scores[-3:] = torch.tensor([0.9, 0.8, 0.1])
        centers = torch.zeros(n, 2)  # the empty slots' centres at the origin, next to the first birth
        centers[-3:] = torch.tensor([[0.5, 0.0], [30.0, 0.0], [0.0, 0.0]])
        with torch.no_grad():
            _, ids = tracker.update(state, torch.randn(n, 8), torch.randn(n, 8), torch.rand(n, 3), scores,
                                    centers=centers, labels=torch.zeros(n, dtype=torch.long))
        return ids[-3:].tolist()

    assert births(tracker.empty_state()) == births(tracker.empty_state(capacity=4)) == [0, 1, -1]


def test_training_refuses_a_capacity_state():
    model = _model(0).float().train()
    with pytest.raises(ValueError, match="track capacity is for inference"):
        model(_frames(2), state=model.tracker.empty_state(capacity=8))


def test_frame_scope_and_backbone_precision_on_the_cpu():
    """scope="frame" and backbone_precision="bfloat16" are CUDA features: on the CPU the same
    outputs as without them; bad values are refused."""
    frames = _frames(2)
    want = _run(_model(40).float(), frames)
    model = _model(40, backbone_precision="bfloat16").float()
    model.use_cuda_graphs(scope="frame")
    got = _run(model, frames)
    assert not model.encoder_graphs.graphs
    for a, b in zip(want, got):
        assert torch.equal(a["boxes"], b["boxes"])
    with pytest.raises(ValueError, match="scope"):
        model.use_cuda_graphs(scope="everything")
    with pytest.raises(ValueError, match="backbone_precision"):
        build_model("tiny", backbone_precision="fp16")
