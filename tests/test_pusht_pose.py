"""The pose autoencoder of Push-T (hwm.pusht.pose): its geometry and its cost."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from hwm.pusht.pose import pose_distance
from hwm.pusht.wm import PushTWM, PushTWMConfig


def _pose_model(**kw) -> PushTWM:
    return PushTWM(PushTWMConfig(encoder="pose", hidden=8, depth=1, **kw))


def test_the_decoder_draws_the_template_turned_by_the_pose():
    """A template with a bar to its right (+x), drawn at the frame's centre turned by +90°, shows the
    bar below the centre (+y, the image's rows): the frame of 0° turned clockwise on screen."""
    model = _pose_model(recon_size=32)
    dec = model.decoder
    with torch.no_grad():
        n = dec.template.shape[-1]
        dec.template.zero_()
        dec.template[3] = -20.0  # transparent ...
        dec.template[3, n // 2 - 2:n // 2 + 2, n // 2:] = 20.0  # ... but a bar from the centre to the right
        dec.template[:3] = -20.0  # black
        dec.agent[3] = -20.0  # no agent
        agent = torch.tensor([[0.9, 0.9]])
        flat = dec(torch.tensor([[0.0, 0.0, 1.0, 0.0]]), agent)[0, 0].numpy()
        turned = dec(torch.tensor([[0.0, 0.0, 0.0, 1.0]]), agent)[0, 0].numpy()
    dark = flat < 0.5
    assert dark[:, 16:].sum() > 10 * max(1, dark[:, :16].sum())  # the bar is on the right at 0°
    np.testing.assert_allclose(turned, np.rot90(flat, k=-1), atol=0.05)


def test_a_turned_crop_shows_the_block_turned_back_as_the_equivariance_term_assumes():
    """pose_loss compares the angle read from the crop turned by φ, turned back by φ, with the plain
    one; that holds only if the turned crop of a block at θ shows the block at θ - φ."""
    from hwm.pusht.env import PushTEnv

    model = _pose_model()
    env = PushTEnv(resolution=64)
    theta, phi = 0.7, 1.1

    def frame(angle):
        img = env.render_at(np.array([60.0, 60.0, 256.0, 256.0, angle]))
        return torch.from_numpy(img)[None].permute(0, 3, 1, 2).float() / 255.0 - 0.5

    centre = torch.zeros(1, 2)  # the table's centre: the block's position
    turn = torch.tensor([[math.cos(phi), math.sin(phi)]])
    crop = model.encoder.crop
    turned = crop(frame(theta), centre, turn)
    err_back = float(((turned - crop(frame(theta - phi), centre)) ** 2).mean())
    err_forward = float(((turned - crop(frame(theta + phi), centre)) ** 2).mean())
    err_same = float(((turned - crop(frame(theta), centre)) ** 2).mean())
    assert err_back < 0.3 * min(err_forward, err_same)


def test_the_pose_cost_is_the_success_tests_distance_and_drops_the_block_for_the_agent_alone():
    """One unit of cost: 20 table units of position error, or 20° of the block's angle; at block
    weight 0 only the agent's distance counts."""
    def state(block_xy, angle, agent_xy):
        return torch.tensor([*(np.array(block_xy) / 256 - 1), math.cos(angle), math.sin(angle),
                             *(np.array(agent_xy) / 256 - 1), 0.0, 0.0], dtype=torch.float32)

    goal = state((256, 256), 0.3, (100, 100))[None]
    cases = {"at the goal": (state((256, 256), 0.3, (100, 100)), 0.0),
             "block 20 units off": (state((276, 256), 0.3, (100, 100)), 1.0),
             "agent 20 units off": (state((256, 256), 0.3, (100, 120)), 1.0),
             "block turned 20°": (state((256, 256), 0.3 - math.pi / 9, (100, 100)), 1.0),
             "turned across ±π": (state((256, 256), 0.3 + 2 * math.pi - math.pi / 9, (100, 100)), 1.0)}
    for name, (s, want) in cases.items():
        got = float(pose_distance(s[None, None], goal, 1.0, 1.0, 256.0, 20.0, math.pi / 9))
        assert abs(got - want) < 1e-4, name
    block_off = state((356, 300), 2.0, (100, 120))
    assert abs(float(pose_distance(block_off[None, None], goal, 0.0, 1.0, 256.0, 20.0, math.pi / 9)) - 1.0) < 1e-4
    model = _pose_model()
    model.kp_weight.fill_(0.0)  # what pusht_plan's agent_only does
    assert abs(float(model.cost(block_off[None, None], goal)) - 1.0) < 1e-4


def _turn(x: torch.Tensor, phi: float) -> torch.Tensor:
    """(..., 2) vectors turned by phi in the table's (x right, y down) coordinates, as hwm.pusht.pose.rotation turns."""
    c, s = math.cos(phi), math.sin(phi)
    return torch.stack([c * x[..., 0] - s * x[..., 1], s * x[..., 0] + c * x[..., 1]], -1)


def test_the_block_frame_predictor_predicts_a_turned_push_turned():
    """The scene turned about the block (agent, its velocity, the actions and the block's angle)
    must give the same step turned: a push learned at one block angle holds at every other."""
    torch.manual_seed(0)
    model = PushTWM(PushTWMConfig(encoder="pose", predictor_frame="block"))
    for m in model.predictor.net:  # a random net: the zero-initialised last layer would predict nothing at all
        if isinstance(m, torch.nn.Linear):
            torch.nn.init.normal_(m.weight, std=0.2)
    B, fs = 16, model.cfg.frameskip
    b = torch.rand(B, 2) - 0.5
    ang = torch.rand(B) * 6.28
    z = torch.cat([b, torch.stack([ang.cos(), ang.sin()], 1), b + 0.2 * torch.randn(B, 2), 0.3 * torch.randn(B, 2)], 1)
    a = 0.3 * torch.randn(B, fs, 2)
    phi = 1.1

    def turned(x):  # positions turned about the input's block position b
        return torch.cat([b + _turn(x[:, :2] - b, phi), _turn(x[:, 2:4], phi), b + _turn(x[:, 4:6] - b, phi),
                          _turn(x[:, 6:8], phi)], 1)

    with torch.no_grad():
        out = model.predictor(z, a.flatten(1))
        out_turned = model.predictor(turned(z), _turn(a, phi).flatten(1))
    assert (out - z).abs().max() > 0.05  # it predicts motion, so the check below can fail
    assert torch.allclose(out_turned, turned(out), rtol=1e-4, atol=1e-4)
    table = PushTWM(PushTWMConfig(encoder="pose"))  # the table-frame MLP has no such symmetry
    for m in table.predictor.net:
        if isinstance(m, torch.nn.Linear):
            torch.nn.init.normal_(m.weight, std=0.2)
    with torch.no_grad():
        t_out, t_turned = table.predictor(z, a.flatten(1)), table.predictor(turned(z), _turn(a, phi).flatten(1))
    assert not torch.allclose(t_turned, turned(t_out), atol=1e-2)


def test_the_block_frame_predictor_starts_as_nothing_moves_and_needs_the_pose():
    model = PushTWM(PushTWMConfig(encoder="pose", predictor_frame="block"))
    z = torch.cat([torch.zeros(3, 2), torch.tensor([[0.6, 0.8]] * 3), torch.rand(3, 4)], 1)
    assert torch.allclose(model.predictor(z, torch.rand(3, 10)), z, atol=1e-6)
    with pytest.raises(ValueError, match="predictor_frame"):
        PushTWM(PushTWMConfig(encoder="keypoints", predictor_frame="block"))


def test_a_block_frame_high_level_reads_a_turned_chunk_from_a_turned_block_as_the_same_macro_action():
    from hwm.pusht.highlevel import PushTHighConfig, PushTHWM

    torch.manual_seed(0)
    high = PushTHWM(PushTHighConfig(low_json=PushTWMConfig(encoder="pose").to_json(), max_gap=6, frame="block"))
    chunks, mask = torch.randn(3, 2, 6, 2), torch.ones(3, 2, 6)
    ang = torch.rand(3, 2) * 6.28
    starts = torch.zeros(3, 2, 8)
    starts[..., 2], starts[..., 3] = ang.cos(), ang.sin()
    turned = starts.clone()
    turned[..., 2], turned[..., 3] = (ang + 0.7).cos(), (ang + 0.7).sin()
    with torch.no_grad():
        codes = high.macro_actions(chunks, mask, starts)
        codes_turned = high.macro_actions(_turn(chunks, 0.7), mask, turned)
        other = high.macro_actions(_turn(chunks, 0.7), mask, starts)
    assert torch.allclose(codes, codes_turned, atol=1e-5) and not torch.allclose(codes, other, atol=1e-3)
    with pytest.raises(ValueError, match="start states"):
        high.macro_actions(chunks, mask)
