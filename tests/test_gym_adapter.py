"""The optional Gymnasium adapter: registration, spaces with finite bounds, and gymnasium's own
env checker passing with every warning turned into an error. Skipped when gymnasium is not
installed (``pip install -e '.[gym]'``; .ci/run installs it)."""
import subprocess
import sys
import warnings

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")
from gymnasium.utils.env_checker import check_env  # noqa: E402

import minihil.gym_adapter as G  # noqa: E402

CASES = [("minihil/Insert-v0", {}), ("minihil/Flip-v0", {}),
         ("minihil/Flip-v0", {"obs": "pixels", "image_size": 16}),
         ("minihil/Insert-v0", {"obs": "pixels", "image_size": 16, "cameras": ["wrist", "wrist2"]})]


@pytest.mark.parametrize("env_id,kwargs", CASES)
def test_check_env_passes_without_warnings(env_id, kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("error")      # gymnasium's logger.warn goes through warnings.warn
        env = gym.make(env_id, **kwargs)
        obs, info = env.reset(seed=0)
        assert obs in env.observation_space and isinstance(info, dict)
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert obs in env.observation_space and "obs_clipped" not in info
        check_env(env.unwrapped)
        env.close()


def test_every_bound_is_finite_and_the_checker_would_catch_an_infinite_one():
    env = gym.make("minihil/Flip-v0").unwrapped
    for key, box in env.observation_space.spaces.items():
        assert np.all(np.isfinite(box.low)) and np.all(np.isfinite(box.high)), key
    # the check above can fail: an infinite bound makes check_env warn (an error here)
    box = env.observation_space.spaces["q"]
    env.observation_space.spaces["q"] = gym.spaces.Box(-np.inf, np.inf, box.shape, box.dtype)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(UserWarning, match="infinity"):
            check_env(env)
    env.close()


def test_same_seed_same_episode_as_minihil():
    import minihil.env as E
    genv = gym.make("minihil/Insert-v0")
    menv = E.make("insert")
    a = np.full(6, 0.3, np.float32)
    g_obs, _ = genv.reset(seed=5)
    m_obs, _ = menv.reset(seed=5)
    for _ in range(3):
        g_obs, *_ = genv.step(a)
        m_obs, *_ = menv.step(a)
    for k in m_obs:
        np.testing.assert_array_equal(g_obs[k], m_obs[k], err_msg=k)


def test_out_of_envelope_values_are_clipped_and_reported():
    env = gym.make("minihil/Insert-v0").unwrapped
    obs, info = env.reset(seed=0)
    obs = dict(obs, tcp_force=np.array([1e6, 0, 0], np.float32))
    obs, info = env._clip(obs, {})
    assert info["obs_clipped"] == ["tcp_force"] and obs["tcp_force"][0] == 1e4
    env.close()


def test_bad_arguments_are_minihil_errors():
    with pytest.warns(UserWarning, match="render_mode"), pytest.raises(ValueError, match="render_mode"):
        gym.make("minihil/Flip-v0", render_mode="human_only")   # gymnasium warns, minihil refuses
    with pytest.raises(TypeError, match="image_size"):
        gym.make("minihil/Flip-v0", obs="pixels", image_size=6.5)
    env = gym.make("minihil/Flip-v0")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        env.unwrapped.step(np.zeros(4))


def test_minihil_does_not_import_gymnasium():
    code = ("import sys, minihil, minihil.env, minihil.train, minihil.reward; "
            "assert 'gymnasium' not in sys.modules, 'gymnasium imported'")
    subprocess.run([sys.executable, "-c", code], check=True)
