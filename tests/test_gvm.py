"""Graph Vehicle Model (glc_torchrl/models/gvm.py) and GVMLoss (glc_torchrl/objectives.py)."""
import math

import pytest
import torch
from tensordict.nn import TensorDictModuleBase

from envs.builders import make_perturbed_params
from envs.plants import make_plant
from envs.track_env import TrackEnv
from glc_torchrl.controllers import compose, make_pid, make_stanley
from glc_torchrl.models.graphs import gvm_inputs_from_td
from glc_torchrl.models.gvm import GraphVehicleModel
from glc_torchrl.objectives import GVMLoss, state_from_td
from glc_torchrl.reference import build_reference
from glc_torchrl.vehicles import get_vehicle
from numerics import assert_close_across_paths, differs_across_paths


class StanleySine(TensorDictModuleBase):
    """Stanley plus a 0.1 rad, 3 s sine dither on the steer: diverse but on-track manoeuvres."""

    def __init__(self, amp_rad: float = 0.1, period_s: float = 3.0):
        super().__init__()
        self.stanley = make_stanley()
        self.in_keys = list(self.stanley.in_keys) + ["t_s"]
        self.out_keys = ["steer_cmd_rad"]
        self.amp, self.period = amp_rad, period_s

    def forward(self, td):
        td = self.stanley(td)
        td["steer_cmd_rad"] = td["steer_cmd_rad"] + self.amp * torch.sin(2 * math.pi * td["t_s"] / self.period)
        return td




def _env(track, plant="dynamic", batch=1, perturb="none", **kw):
    params = make_perturbed_params(get_vehicle("tesla_model3"), perturb, batch)
    return TrackEnv(track, build_reference(track), make_plant(plant), params, seed=0, **kw)


def _stream(track, steps=300, plant="dynamic", perturb="none", batch=1):
    env = _env(track, plant, batch, perturb, start_s_m=20.0)
    return env.rollout(steps, compose(StanleySine(), make_pid()), break_when_any_done=False)


def _fit(gvm, stream, steps, lr=1e-3):
    loss = GVMLoss(gvm, 0.1)
    opt = torch.optim.Adam(gvm.parameters(), lr=lr)
    for _ in range(steps):
        out = loss(stream)
        opt.zero_grad()
        out["loss_gvm"].backward()
        opt.step()
    with torch.no_grad():
        return loss(stream)


def test_untrained_gvm_is_exactly_the_bicycle_prior(stadium_track):
    ro = _stream(stadium_track, steps=20, batch=2).reshape(-1)
    torch.manual_seed(0)
    gvm = GraphVehicleModel()
    steer, thr, brk = ro["steer_cmd_rad"], ro["throttle"], ro["brake"]
    x, ea = gvm_inputs_from_td(ro, steer, thr, 0.1, dtype=torch.float32)
    X = state_from_td(ro)
    X_hat, gamma = gvm(x, ea, X, steer, thr, brk, ro["params"], 0.1)
    assert gamma.dtype == torch.float32 and torch.equal(gamma, torch.ones_like(gamma))
    assert X_hat.dtype == torch.float64
    assert torch.equal(X_hat, GraphVehicleModel.prior(X, steer, thr, brk, ro["params"], 0.1))


def test_same_seed_same_weights_and_float32():
    torch.manual_seed(3)
    a = GraphVehicleModel(bias=True)
    torch.manual_seed(3)
    b = GraphVehicleModel(bias=True)
    for (ka, va), (kb, vb) in zip(a.state_dict().items(), b.state_dict().items()):
        assert ka == kb and torch.equal(va, vb)
    assert all(p.dtype == torch.float32 for p in a.parameters())


def test_gvm_loss_batch_shapes_and_ignores_steer_offset(stadium_track):
    ro = _stream(stadium_track, steps=10, batch=2, perturb="D1")  # [2, 10]
    torch.manual_seed(0)
    loss = GVMLoss(GraphVehicleModel(), 0.1)
    a = loss(ro)
    b = loss(ro.reshape(-1))  # [20] against [2, 10]: other shapes, the rounding rule (tests/numerics.py)
    assert_close_across_paths(a["loss_gvm"], b["loss_gvm"], steps=6, dtype=torch.float32, msg="loss_gvm")
    assert int(a["num_valid"]) == 20
    shifted = ro.clone()
    key = ("params", "perturb", "steer_offset", "offset_rad")
    shifted[key] = shifted[key] + 0.3
    assert torch.equal(loss(shifted)["loss_gvm"], a["loss_gvm"])  # the GVM never reads the offset
    bad = ro.clone()
    bad["next", "pose"][0, 3, 0] = float("nan")
    assert int(loss(bad)["num_valid"]) == 19 and torch.isfinite(loss(bad)["loss_gvm"])


def test_gradients_reach_g2o_and_mlp(stadium_track):
    ro = _stream(stadium_track, steps=30)
    torch.manual_seed(0)
    gvm = GraphVehicleModel()
    loss = GVMLoss(gvm, 0.1)
    opt = torch.optim.Adam(gvm.parameters(), lr=1e-3)
    # step 1: only the zero-initialised last layer gets a gradient (documented)
    loss(ro)["loss_gvm"].backward()
    assert gvm.mlp[-1].weight.grad.abs().sum() > 0
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in gvm.g2o.parameters())
    opt.step()
    opt.zero_grad()
    loss(ro)["loss_gvm"].backward()
    g2o = sum(p.grad.abs().sum() for p in gvm.g2o.parameters() if p.grad is not None)
    assert g2o > 0 and gvm.mlp[0].weight.grad.abs().sum() > 0


def test_gvm_learns_below_the_bicycle_prior_on_dynamic_plant(stadium_track):
    stream = _stream(stadium_track, steps=300)
    torch.manual_seed(0)
    gvm = GraphVehicleModel()
    with torch.no_grad():
        prior = GVMLoss(gvm, 0.1)(stream)
    learned = _fit(gvm, stream, 200)
    print(f"\nGVM one-step (dynamic, 300 steps, 200 Adam): loss {float(prior['loss_gvm']):.3e} -> "
          f"{float(learned['loss_gvm']):.3e}; position RMSE prior {float(learned['prior_position_rmse_m']):.5f} m"
          f" learned {float(learned['position_rmse_m']):.5f} m; heading {float(prior['heading_rmse_rad']):.5f} -> "
          f"{float(learned['heading_rmse_rad']):.5f} rad; speed {float(prior['speed_rmse_m_s']):.5f} -> "
          f"{float(learned['speed_rmse_m_s']):.5f} m/s")
    assert float(learned["loss_gvm"]) < 0.5 * float(prior["loss_gvm"])
    # Gamma scales the magnitude of (x_dot, y_dot), not their direction: the position error barely moves
    assert float(learned["position_rmse_m"]) < 1.01 * float(learned["prior_position_rmse_m"])
    assert float(learned["heading_rmse_rad"]) < float(prior["heading_rmse_rad"])
    assert float(learned["speed_rmse_m_s"]) < 0.5 * float(prior["speed_rmse_m_s"])


def test_bias_variant_represents_a_steer_offset_better(stadium_track):
    stream = _stream(stadium_track, steps=300, perturb="D1")
    res = {}
    for bias in (False, True):
        torch.manual_seed(0)
        res[bias] = _fit(GraphVehicleModel(bias=bias), stream, 150)
    print(f"\nGVM under D1 (150 Adam): position RMSE prior {float(res[False]['prior_position_rmse_m']):.4f} m, "
          f"Gamma {float(res[False]['position_rmse_m']):.4f} m, Gamma+b {float(res[True]['position_rmse_m']):.4f} m; "
          f"heading {float(res[False]['heading_rmse_rad']):.4f} vs {float(res[True]['heading_rmse_rad']):.4f} rad")
    assert float(res[True]["loss_gvm"]) < 0.7 * float(res[False]["loss_gvm"])
    assert float(res[True]["heading_rmse_rad"]) < 0.5 * float(res[False]["heading_rmse_rad"])


def test_body_frame_correction_does_not_depend_on_the_map_heading(stadium_track):
    """frame="body": rotating the map (pose heading + position) rotates the prediction; the paper's
    global-frame Gamma does not have that property once it differs between x and y."""
    td = _stream(stadium_track, 20, plant="kinematic").reshape(-1)
    steer, thr = td["steer_cmd_rad"], td["throttle"]
    x, ea = gvm_inputs_from_td(td, steer, thr, 0.1, dtype=torch.float32)
    X = state_from_td(td)
    a = 0.7
    R = torch.tensor([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]], dtype=X.dtype)
    Xr = torch.cat([X[:, :2] @ R.T, X[:, 2:3] + a, X[:, 3:]], dim=-1)
    for frame, invariant in (("body", True), ("global", False)):
        torch.manual_seed(0)
        gvm = GraphVehicleModel(bias=True, frame=frame)
        with torch.no_grad():
            gvm.mlp[-1].bias.copy_(torch.tensor([0.2, -0.3, 0.1, 0.0, 0.05, 0.4, 0.01, 0.0]))
        out, _ = gvm(x, ea, X, steer, thr, td["brake"], td["params"], 0.1)
        out_r, _ = gvm(x, ea, Xr, steer, thr, td["brake"], td["params"], 0.1)  # same graph: relative features
        # rotated inputs: float64 rotations of positions of this size (one rotation each side, 2 stages)
        same = not differs_across_paths(out_r[:, :2], out[:, :2] @ R.T, steps=2, dtype=torch.float64)
        assert same == invariant, frame
    with pytest.raises(ValueError, match="frame"):
        GraphVehicleModel(frame="map")
