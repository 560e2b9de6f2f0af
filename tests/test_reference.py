import math

import torch

from glc_torchrl.reference import (
    REF_S, REF_SPEED, SpeedProfileConfig, build_reference, segment_is_turn, speed_profile,
)


def test_speed_profile_respects_limits(stadium_track):
    cfg = SpeedProfileConfig(v_max_m_s=10.0, a_lat_max_m_s2=2.0, a_long_max_m_s2=1.5, a_brake_max_m_s2=2.5)
    v = speed_profile(stadium_track, cfg)
    assert v.max() <= 10.0 + 1e-9
    kappa = stadium_track.curvature_1_m.abs()
    turn = kappa > 0
    # In the 40 m turns the lateral limit binds: sqrt(2 * 40) = 8.94 m/s.
    assert torch.allclose(v[turn].max(), torch.tensor(math.sqrt(2.0 * 40.0), dtype=v.dtype), atol=1e-6)
    ds = stadium_track.ds_m
    dv2 = torch.roll(v, -1) ** 2 - v**2  # periodic differences
    assert (dv2 <= 2 * cfg.a_long_max_m_s2 * ds + 1e-9).all()
    assert (dv2 >= -2 * cfg.a_brake_max_m_s2 * ds - 1e-9).all()


def test_waypoints_are_time_parameterised(stadium_track):
    ref = build_reference(stadium_track)
    wp = ref.waypoints
    assert wp.shape[1] == 6
    s = wp[:, REF_S]
    assert (torch.diff(s) > 0).all()
    # Consecutive waypoints are about v * t_s apart.
    ds = torch.diff(s)
    v_mid = 0.5 * (wp[1:, REF_SPEED] + wp[:-1, REF_SPEED])
    assert torch.allclose(ds, v_mid * ref.dt_s, rtol=0.05, atol=0.02)
    assert s[-1] > stadium_track.length_m  # covers past the finish line
    # The lap time equals the integral of ds / v over one lap (to one sample period).
    v = ref.speed_at_s
    lap_time = float((stadium_track.ds_m / v).sum())
    assert abs(ref.reference_lap_time_s - lap_time) <= ref.dt_s + 0.01 * lap_time


def test_algorithm1_first_waypoint_ahead(stadium_track):
    ref = build_reference(stadium_track)
    s_wp = ref.waypoints[:, REF_S]
    for sk in [0.0, float(s_wp[5]), float(s_wp[5]) + 1e-6, 250.3]:
        y = ref.desired_point(torch.tensor([sk], dtype=torch.float64))
        idx = int(torch.nonzero(s_wp > sk)[0])
        assert torch.equal(y[0], ref.waypoints[idx])
    win = ref.window(torch.tensor([10.0, 100.0], dtype=torch.float64), 40)
    assert win.shape == (2, 40, 6)
    assert (win[:, 0, REF_S] > torch.tensor([10.0, 100.0], dtype=torch.float64)).all()


def test_segment_label_threshold():
    k = torch.tensor([0.0, 0.0299, 0.03, -0.05])
    assert segment_is_turn(k).tolist() == [False, False, True, True]
