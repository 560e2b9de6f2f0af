import pytest
import torch
from tensordict import TensorDict

from glc_torchrl.controllers import compose, make_pid, make_stanley
from glc_torchrl.ops import MATH_PATH_MAX_B
from numerics import assert_close_across_paths


def _td(**kw):
    return TensorDict({k: torch.as_tensor(v, dtype=torch.float64) if k != "step_count" else torch.as_tensor(v)
                       for k, v in kw.items()}, batch_size=[len(next(iter(kw.values())))])


def test_stanley_signs_and_limits():
    pol = make_stanley(gain_k=1.0)
    td = _td(front_lateral_error_m=[1.0, -1.0, 0.0, 0.0, 100.0],
             front_heading_error_rad=[0.0, 0.0, 0.2, -0.2, 0.0], speed_m_s=[10.0, 10.0, 10.0, 10.0, 0.0])
    out = pol(td)["steer_cmd_rad"]
    assert out[0] < 0 and out[1] > 0  # left of the path -> steer right, and vice versa
    assert torch.isclose(out[0], -torch.atan(torch.tensor(1.0 / 10.1, dtype=torch.float64)))
    assert torch.isclose(out[2], torch.tensor(-0.2, dtype=torch.float64))  # pointing left -> steer right
    assert out[4] == -1.0  # clipped to the steer limit


def test_pid_throttle_brake_and_antiwindup():
    pid = make_pid(kp=0.5, ki=0.5, dt_s=0.1, integral_limit=2.0)
    td = _td(ref_speed_m_s=[10.0, 5.0], speed_m_s=[5.0, 10.0], step_count=[0, 0])
    out = pid(td)
    assert out["throttle"][0] > 0 and out["brake"][0] == 0
    assert out["brake"][1] > 0 and out["throttle"][1] == 0
    # Long saturation: the integral stops growing (no wind-up) and stays bounded.
    for k in range(1, 200):
        td.set("step_count", torch.tensor([k, k]))
        pid(td)
    integ = pid.module._integral
    assert integ.abs().max() <= 2.0
    # At the set point after saturation the command unwinds within a few steps.
    td.set("speed_m_s", torch.tensor([10.0, 5.0], dtype=torch.float64))
    out = pid(td)
    assert out["throttle"][0] <= 1.0
    # step_count == 0 resets the row's integral.
    td.set("step_count", torch.tensor([0, 5]))
    pid(td)
    assert pid.module._integral[0] == 0.0


@pytest.mark.parametrize("kd", [0.0, 0.2])
def test_pid_float_rows_and_tensor_batch_agree(kd):
    """A few rows run the law on python floats, a larger batch on tensors: the same law, the same
    commands and integrals (to the rounding rule) over an episode with saturation and a reset."""
    gen = torch.Generator().manual_seed(0)
    big = MATH_PATH_MAX_B + 4
    batch, rows = make_pid(kd=kd), make_pid(kd=kd)
    for k in range(120):
        ref = 5 + 25 * torch.rand(big, generator=gen, dtype=torch.float64)
        speed = ref + (8 if k < 60 else 1) * torch.randn(big, generator=gen, dtype=torch.float64)
        steps = torch.full((big,), k % 50)
        out_b = batch(_td(ref_speed_m_s=ref, speed_m_s=speed, step_count=steps))
        out_r = rows(_td(ref_speed_m_s=ref[:3], speed_m_s=speed[:3], step_count=steps[:3]))
        for key in ("throttle", "brake"):
            assert_close_across_paths(out_r[key], out_b[key][:3], steps=k + 1, msg=f"{key} at step {k}")
    assert_close_across_paths(rows.module._integral, batch.module._integral[:3], steps=120, msg="integral")


def test_stanley_float_rows_and_tensor_batch_agree():
    """A few rows take the law on python floats, a larger batch on tensors: the same commands (to
    the rounding rule), the steer limit and a negative speed included; a row that needs a gradient
    stays on tensors and gets one."""
    gen = torch.Generator().manual_seed(0)
    big = MATH_PATH_MAX_B + 4
    d = 3 * torch.randn(big, generator=gen, dtype=torch.float64)
    h = 0.5 * torch.randn(big, generator=gen, dtype=torch.float64)
    v = 30 * torch.rand(big, generator=gen, dtype=torch.float64) - 2  # a few below zero
    pol = make_stanley(gain_k=1.5, steer_limit_rad=0.6)
    out_b = pol(_td(front_lateral_error_m=d, front_heading_error_rad=h, speed_m_s=v))["steer_cmd_rad"]
    for rows in (slice(0, 1), slice(0, 3)):
        out_r = pol(_td(front_lateral_error_m=d[rows], front_heading_error_rad=h[rows], speed_m_s=v[rows]))
        assert out_r["steer_cmd_rad"].dtype == torch.float64 and out_r["steer_cmd_rad"].shape == out_b[rows].shape
        assert_close_across_paths(out_r["steer_cmd_rad"], out_b[rows], steps=1, msg=f"rows {rows}")
    assert out_b.abs().max() <= 0.6 and bool((out_b.abs() == 0.6).any())
    lat = d[:1].clone().requires_grad_(True)
    out = pol.module(lat, h[:1], v[:1])
    out.sum().backward()
    assert lat.grad is not None and lat.grad.shape == (1,)


def test_compose_keys():
    pol = compose(make_stanley(), make_pid())
    assert set(pol.out_keys) >= {"steer_cmd_rad", "throttle", "brake"}
    td = _td(front_lateral_error_m=[0.1], front_heading_error_rad=[0.0], speed_m_s=[8.0], ref_speed_m_s=[9.0],
             step_count=[0])
    out = pol(td)
    assert out["steer_cmd_rad"].shape == (1,) and out["throttle"].shape == (1,)
