"""Decoder, tracking and prediction modules on tiny shapes."""
import math

import torch

from helpers import CountSyncs
from livip3d.models.decoder import Decoder, decode_boxes, encode_boxes
from livip3d.models.prediction import MapFreeInteraction, TrajectoryDecoder
from livip3d.models.qgdf import QGDF
from livip3d.models.tracking import TemporalMemoryAttention, Tracker, propagate_reference_points, suppress_births

PC_RANGE = (-10.0, -10.0, -3.0, 10.0, 10.0, 3.0)


def test_box_code_round_trip():
    boxes = torch.tensor([[1.0, -2.0, 0.5, 1.8, 4.5, 1.6, 0.7, 3.0, -1.0], [-9.0, 9.0, -2.0, 0.6, 0.7, 1.7, -3.0, 0, 0]])
    torch.testing.assert_close(decode_boxes(encode_boxes(boxes, PC_RANGE), PC_RANGE), boxes, rtol=1e-5, atol=1e-5)


def test_decoder_refines_and_outputs_per_layer():
    torch.manual_seed(0)
    qgdf = QGDF(32, num_cameras=2, num_levels=1, pc_range=PC_RANGE, num_heads=4, dropout=0.0)
    decoder = Decoder(qgdf, num_layers=3, num_heads=4, ffn_dims=64, dropout=0.0)
    query, pos = torch.randn(5, 1, 32), torch.randn(5, 1, 32)
    ref = torch.rand(1, 5, 3)
    out = decoder(query, pos, ref, dict(bev=torch.randn(1, 32, 8, 8)))
    assert out["cls_logits"].shape == (3, 1, 5, 7) and out["box_code"].shape == (3, 1, 5, 10)
    assert out["gates"].shape == (3, 1, 5, 2) and out["hidden"].shape == (3, 1, 5, 32)
    assert not out["reference_points"].requires_grad
    torch.testing.assert_close(out["reference_points"], out["box_code"][-1][..., [0, 1, 4]].detach())
    assert decoder.layers[1].cross_attn is not decoder.layers[0].cross_attn
    out["box_code"].sum().backward()
    assert decoder.reg_branches[0][0].weight.grad is not None


def test_memory_attention_sees_only_own_history():
    torch.manual_seed(0)
    attention = TemporalMemoryAttention(16, 4, 32, dropout=0.0).eval()
    embedding = torch.randn(3, 16)
    memory = torch.randn(3, 4, 16)
    valid = torch.tensor([[False, False, True, True], [False] * 4, [True] * 4])
    out = attention(embedding, memory, valid)
    torch.testing.assert_close(out[1], embedding[1])  # no history: unchanged
    changed = memory.clone()
    changed[2] += 5.0  # another track's history
    changed[0, 0] += 5.0  # a masked slot of its own
    out2 = attention(embedding, changed, valid)
    torch.testing.assert_close(out2[0], out[0])


def test_memory_attention_without_host_sync_matches_per_query():
    """Every query is computed at once (no nonzero to pick those with a memory): each result equals
    the attention of that query alone, a query without memory keeps its embedding, even when
    its memory slots hold NaN (as may a masked slot of one with a memory), and every gradient is
    finite."""
    torch.manual_seed(1)
    attention = TemporalMemoryAttention(16, 4, 32, dropout=0.0).eval()
    embedding = torch.randn(5, 16, requires_grad=True)
    memory = torch.randn(5, 3, 16)
    memory[1] = float("nan")  # never read: no valid slot
    memory[0, 1] = float("nan")  # an invalid slot of a query with memory
    valid = torch.tensor([[True, False, True], [False] * 3, [True] * 3, [False] * 3, [False, False, True]])
    out = attention(embedding, memory, valid)
    for t in range(5):
        if valid[t].any():
            alone = attention(embedding[t:t + 1], memory[t:t + 1], valid[t:t + 1])
            torch.testing.assert_close(out[t], alone[0])
        else:
            assert torch.equal(out[t], embedding[t])
    out.sum().backward()
    assert torch.isfinite(embedding.grad).all()
    assert all(p.grad is None or torch.isfinite(p.grad).all() for p in attention.parameters())
    # a NaN embedding of a query without memory stays its own: the weights' gradients stay finite
    attention.zero_grad()
    broken = embedding.detach().clone()
    broken[3] = float("nan")
    out = attention(broken, memory, valid)
    assert out[3].isnan().all() and torch.isfinite(out[[0, 1, 2, 4]]).all()
    out[[0, 1, 2, 4]].sum().backward()
    assert all(p.grad is None or torch.isfinite(p.grad).all() for p in attention.parameters())
    with CountSyncs() as count:
        attention(embedding, memory, valid)
    assert not count.calls, count.calls


def test_tracker_birth_death_and_fifo():
    torch.manual_seed(0)
    tracker = Tracker(16, num_queries=4, memory_length=2, num_heads=4, ffn_dims=32, max_misses=2)
    state = tracker.empty_state()
    query, pos, ref = tracker.queries(state)
    assert query.shape == (4, 1, 16) and ref.shape == (1, 4, 3)
    emb, ref2 = torch.randn(4, 16), torch.rand(4, 3)
    state, ids = tracker.update(state, emb, pos[:, 0], ref2, torch.tensor([0.9, 0.1, 0.45, 0.3]))
    assert ids.tolist() == [0, -1, 1, -1] and len(state) == 2 and state.next_id == 2
    assert state.memory_valid.tolist() == [[False, True], [False, True]]
    # two frames with low scores kill track 0 (max_misses = 2); track 1 stays
    for frame in range(2):
        query, pos, _ = tracker.queries(state)
        scores = torch.tensor([0.1, 0.9, 0.0, 0.0, 0.0, 0.0])
        state, ids = tracker.update(state, torch.randn(6, 16), pos[:, 0], torch.rand(6, 3), scores)
        if frame == 0:
            assert ids[:2].tolist() == [0, 1] and state.memory_valid.all()
    assert state.track_ids.tolist() == [1]


def test_tracker_training_follows_assignment():
    tracker = Tracker(16, num_queries=3, memory_length=4, num_heads=4, ffn_dims=32)
    state = tracker.empty_state()
    _, pos, _ = tracker.queries(state)
    state, ids = tracker.update(state, torch.randn(3, 16), pos[:, 0], torch.rand(3, 3), torch.zeros(3),
                                assigned_gt_ids=torch.tensor([-1, 7, 4]))
    assert state.gt_ids.tolist() == [7, 4] and ids.tolist() == [-1, 0, 1]
    # a false track (an unmatched learned query above the birth score) lives one frame without a truth
    _, pos, _ = tracker.queries(state)
    false = torch.tensor([False, False, True, False, False])
    state, ids = tracker.update(state, torch.randn(5, 16), pos[:, 0], torch.rand(5, 3), torch.zeros(5),
                                assigned_gt_ids=torch.tensor([7, -1, -1, -1, -1]), false_tracks=false)
    assert state.gt_ids.tolist() == [7, -1] and ids.tolist() == [0, -1, 2, -1, -1]
    _, pos, _ = tracker.queries(state)
    state, ids = tracker.update(state, torch.randn(5, 16), pos[:, 0], torch.rand(5, 3), torch.zeros(5),
                                assigned_gt_ids=torch.tensor([7, -1, -1, -1, -1]))
    assert state.track_ids.tolist() == [0] and ids.tolist() == [0, -1, -1, -1, -1]


def test_training_makes_confident_unmatched_queries_false_tracks():
    """In training, a learned query scoring above the birth threshold without a match becomes a
    track without ground truth for the next frame (it must learn to score low), as at inference."""
    from livip3d.data.scenes import make_scene, tiny_config
    from livip3d.models import build_model, clip_loss

    torch.manual_seed(0)
    frames = make_scene(tiny_config(azimuth_steps=48, num_sweeps=2, image_size=(48, 80)), seed=0).frames[:2]
    model = build_model("tiny", num_queries=8).train()
    with torch.no_grad():  # every learned query confident
        model.decoder.cls_branches[-1][-1].bias.fill_(5.0)
    outputs = model(frames)
    first = outputs[0]
    unmatched = (first["gt_index"] < 0).sum().item()
    assert unmatched > 0 and (first["track_ids"] >= 0).sum().item() == 8
    second = outputs[1]
    assert second["scores"].shape[0] == 16  # 8 tracks + 8 learned queries
    assert (second["gt_index"][:8] < 0).sum().item() == unmatched  # the false tracks have no truth
    assert torch.isfinite(clip_loss(outputs, frames, model.pc_range)["total"])


def test_suppress_births_hand_built():
    # queries 0, 1: existing tracks (0 lives on, 1 dies this frame); 2..6: candidate births
    is_track = torch.tensor([True, True, False, False, False, False, False])
    kept = torch.tensor([True, False, True, True, True, True, True])
    candidates = ~is_track
    centers = torch.tensor([[0.0, 0.0], [10.0, 0.0], [1.5, 0.0], [10.5, 0.0], [20.0, 0.0], [21.0, 0.0], [30.0, 0.0]])
    scores = torch.tensor([0.9, 0.1, 0.8, 0.5, 0.4, 0.6, 0.5])
    labels = torch.tensor([0, 0, 0, 0, 0, 6, 0])
    born = suppress_births(candidates, is_track, kept, centers, scores, 2.0)
    # 2: 1.5 m from live track 0 -> no; 3: track 1 dies, so it does not suppress -> yes;
    # 5 (0.6) beats 4 (0.4) 1 m away -> 5 yes, 4 no; 6 alone -> yes
    assert born.tolist() == [False, False, False, True, False, True, True]
    # class-aware: 4 (class 0) and 5 (class 6) no longer suppress each other
    born = suppress_births(candidates, is_track, kept, centers, scores, 2.0, labels)
    assert born.tolist() == [False, False, False, True, True, True, True]
    # radius 0: off; the distance is inclusive (exactly 2 m suppresses)
    assert torch.equal(suppress_births(candidates, is_track, kept, centers, scores, 0.0), candidates)
    centers[2] = torch.tensor([2.0, 0.0])
    assert not suppress_births(candidates, is_track, kept, centers, scores, 2.0)[2]
    # equal scores: the lower query index wins (deterministic)
    two = suppress_births(torch.tensor([True, True]), torch.tensor([False, False]), torch.tensor([True, True]),
                          torch.tensor([[0.0, 0.0], [1.0, 0.0]]), torch.tensor([0.5, 0.5]), 2.0)
    assert two.tolist() == [True, False]


def test_tracker_inference_birth_nms():
    torch.manual_seed(0)
    tracker = Tracker(16, num_queries=4, memory_length=2, num_heads=4, ffn_dims=32, birth_nms_radius=2.0)
    state = tracker.empty_state()
    _, pos, _ = tracker.queries(state)
    centers = torch.tensor([[0.0, 0.0], [0.5, 0.0], [5.0, 5.0], [5.5, 5.0]])
    state, ids = tracker.update(state, torch.randn(4, 16), pos[:, 0], torch.rand(4, 3),
                                torch.tensor([0.6, 0.9, 0.2, 0.5]), centers=centers, labels=torch.zeros(4, dtype=torch.long))
    assert ids.tolist() == [-1, 0, -1, 1] and len(state) == 2 and state.next_id == 2
    # next frame: learned query 1 fires again at the same place as track 0 -> not born again
    _, pos, _ = tracker.queries(state)
    centers = torch.tensor([[0.6, 0.0], [5.5, 5.0], [0.0, 0.0], [0.7, 0.2], [40.0, 0.0], [9.0, 9.0]])
    state, ids = tracker.update(state, torch.randn(6, 16), pos[:, 0], torch.rand(6, 3),
                                torch.tensor([0.9, 0.8, 0.1, 0.95, 0.7, 0.1]), centers=centers)
    assert ids.tolist() == [0, 1, -1, -1, 2, -1]
    try:
        tracker.update(state, torch.randn(7, 16), pos[:1, 0].expand(7, 16), torch.rand(7, 3), torch.rand(7))
    except ValueError as error:
        assert "centers" in str(error)
    else:
        raise AssertionError("birth NMS without centers must fail")


def test_propagate_reference_points_ego_motion():
    ref = torch.tensor([[0.5, 0.5, 0.5]])
    pose_from = torch.eye(4, dtype=torch.float64)
    pose_to = torch.eye(4, dtype=torch.float64)
    pose_to[0, 3] = 2.0  # ego moved 2 m forward: a static point is 2 m closer
    moved = propagate_reference_points(ref, torch.tensor([[1.0, 0.0]]), 0.5, pose_from, pose_to, PC_RANGE)
    torch.testing.assert_close(moved, torch.tensor([[0.5 + (0.5 - 2.0) / 20, 0.5, 0.5]]))


def test_prediction_shapes_and_mask():
    torch.manual_seed(0)
    interaction = MapFreeInteraction(16, 4, 32, 0.0, max_history=4).eval()
    decoder = TrajectoryDecoder(16, 6, 12)
    current, history = torch.randn(3, 16), torch.randn(3, 4, 16)
    valid = torch.tensor([[False, False, True, True], [False] * 4, [True] * 4])
    features = interaction(current, history, valid)
    assert features.shape == (3, 16)
    trajectories, logits = decoder(features)
    assert trajectories.shape == (3, 6, 12, 2) and logits.shape == (3, 6)
    changed = history.clone()
    changed[1] += 3.0  # masked everywhere for agent 1
    changed[0, :2] += 3.0
    torch.testing.assert_close(interaction(current, changed, valid), features)
    assert interaction(torch.zeros(0, 16), torch.zeros(0, 4, 16), torch.zeros(0, 4, dtype=torch.bool)).shape == (0, 16)
    assert math.isfinite(float(trajectories.detach().sum()))


def test_matching_and_box_loss_care_about_position_in_metres():
    """The Hungarian matching and the box loss see centres in metres (DETR3D): a query 1 m from an
    agent but with the wrong size and velocity wins over one of the right shape 8 m away, and a
    1 m centre error costs as much as a 1 m size error would in the code's other entries."""
    from livip3d.models.losses import assign_queries, frame_loss, metric_box_code

    big = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
    agent = torch.tensor([[10.0, 5.0, -1.0, 1.9, 4.6, 1.7, 0.3, 4.0, 1.0]])
    near = agent.clone()
    near[0, 0] += 1.0
    near[0, 3:6] *= 2.0  # twice the size
    near[0, 7:9] = 0.0  # standing
    far = agent.clone()
    far[0, 1] += 8.0
    code = encode_boxes(torch.cat([far, near]), big)
    logits = torch.zeros(2, 7)
    index = assign_queries(logits, code, torch.zeros(0, dtype=torch.int64), agent, torch.tensor([0]),
                           torch.tensor([3]), big)
    assert index.tolist() == [-1, 0]
    metres = metric_box_code(code, big)
    torch.testing.assert_close(metres[:, [0, 1, 4]], torch.cat([far, near])[:, :3])
    # the box loss of a 1 m centre error
    frame = type("F", (), dict(labels=torch.tensor([0]), boxes=agent, future=torch.zeros(1, 12, 2),
                                future_valid=torch.zeros(1, 12, dtype=torch.bool)))()
    shifted = agent.clone()
    shifted[0, 0] += 1.0
    out = dict(gt_index=torch.tensor([0]), cls_logits=torch.zeros(1, 1, 7),
               box_code=encode_boxes(shifted, big)[None], relative_trajectories=torch.zeros(1, 6, 12, 2),
               mode_logits=torch.zeros(1, 6))
    torch.testing.assert_close(frame_loss(out, frame, big)["box"], torch.tensor(1.0))


def _trajectory_loss_indexed(trajectories, mode_logits, future, future_valid):
    """The loss of the agents with a valid step, selected by index (the obvious form)."""
    import torch.nn.functional as F
    agents = future_valid.any(dim=1).nonzero().squeeze(1)
    t, m, f, v = trajectories[agents], mode_logits[agents], future[agents], future_valid[agents].to(trajectories.dtype)
    steps = v.sum(1).clamp(min=1)
    ade = (torch.linalg.vector_norm(t - f[:, None], dim=-1) * v[:, None]).sum(-1) / steps[:, None]
    best = ade.detach().argmin(dim=1)
    chosen = t[torch.arange(best.shape[0]), best]
    return ((chosen - f).abs().sum(-1) * v).sum(-1).div(2 * steps).sum(), F.cross_entropy(m, best, reduction="sum")


def test_trajectory_loss_masks_agents_without_future():
    """Masked instead of selected (no host sync): the same losses and gradients as selecting the
    agents with a valid step, and nothing from the others even when they hold NaN."""
    from livip3d.models.losses import trajectory_loss
    torch.manual_seed(2)
    a, k, t = 7, 6, 12
    trajectories = torch.randn(a, k, t, 2, dtype=torch.float64)
    logits = torch.randn(a, k, dtype=torch.float64)
    future = torch.randn(a, t, 2, dtype=torch.float64)
    valid = torch.rand(a, t) > 0.4
    valid[[1, 4]] = False  # two agents without a valid step
    future[~valid] = float("nan")  # never read
    clean = [trajectories.clone().requires_grad_(), logits.clone().requires_grad_()]
    want = _trajectory_loss_indexed(*clean, torch.where(valid[..., None], future, 0), valid)
    want_grads = torch.autograd.grad(sum(want), clean)
    broken_t, broken_l = trajectories.clone(), logits.clone()
    broken_t[[1, 4]] = float("nan")
    broken_l[[1, 4]] = float("nan")
    leaves = [broken_t.requires_grad_(), broken_l.requires_grad_()]
    got = trajectory_loss(*leaves, future, valid)
    got_grads = torch.autograd.grad(sum(got), leaves)
    for g, w in zip(got, want):
        torch.testing.assert_close(g, w, rtol=1e-12, atol=1e-12)
    for g, w in zip(got_grads, want_grads):
        torch.testing.assert_close(g, w, rtol=1e-12, atol=1e-12)
    assert not got_grads[0][[1, 4]].any() and not got_grads[1][[1, 4]].any()
    none = trajectory_loss(trajectories[:0], logits[:0], future[:0], valid[:0])
    assert all(float(x) == 0.0 for x in none)
