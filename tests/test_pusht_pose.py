"""The pose autoencoder of Push-T (hwm.pusht.pose): its geometry and its cost."""
from __future__ import annotations

import math

import numpy as np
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
