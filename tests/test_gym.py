import gymnasium as gym
import numpy as np
from gymnasium.utils.env_checker import check_env

import envs.gym_env  # noqa: F401  (registers glc/TrackDriving-v0)


def test_gymnasium_checker_passes(tracks_dir):
    env = gym.make("glc/TrackDriving-v0", track="kyalami", plant="kinematic", max_steps=200)
    check_env(env.unwrapped, skip_render_check=True)


def test_gym_steps_and_is_deterministic(tracks_dir):
    def roll(seed):
        env = gym.make("glc/TrackDriving-v0", track="kyalami", plant="dynamic", perturb="D1", max_steps=50)
        obs, _ = env.reset(seed=seed)
        out = [obs]
        for _ in range(20):
            obs, r, term, trunc, info = env.step(np.array([0.0, 0.2, 0.0], dtype=np.float32))
            out.append(obs)
            assert np.isfinite(r) and not term
        return np.stack(out)

    a, b = roll(3), roll(3)
    assert a.shape[1] == env_obs_dim() and np.array_equal(a, b)


def env_obs_dim():
    return 9 + 2 * 10
