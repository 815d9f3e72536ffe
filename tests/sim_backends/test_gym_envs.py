"""Tests for sim_backends.gym_envs: the gymnasium API, seeding, the tasks' rewards and failures, time limits.

Every env is closed by the test that made it (the ``closing`` fixture), for the leak check.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from hil.config import load_config
from sim_backends.gym_envs import BEAM_ID, GRIPPER_ID, HilRigEnv, register_envs

ROOT = Path(__file__).resolve().parents[2]
BEAM_SIM = ROOT / "deploy" / "beam-sim.toml"
IDS = (BEAM_ID, GRIPPER_ID)

# The env checker's advice about normalised action spaces does not apply: the action is the
# actuator command in volts, by design.
pytestmark = pytest.mark.filterwarnings("ignore:.*symmetric and normalized space:UserWarning")


@pytest.fixture
def closing() -> Iterator[Callable[[gymnasium.Env[Any, Any]], gymnasium.Env[Any, Any]]]:
    """Register envs to close at the end of the test, even when it fails."""
    envs: list[gymnasium.Env[Any, Any]] = []

    def keep(env: gymnasium.Env[Any, Any]) -> gymnasium.Env[Any, Any]:
        envs.append(env)
        return env

    yield keep
    for env in envs:
        env.close()


def volts(v: float) -> np.ndarray:
    return np.array([v], dtype=np.float32)


def rollout(env: gymnasium.Env[Any, Any], seed: int, actions: list[float]) -> list[tuple[Any, ...]]:
    obs, info = env.reset(seed=seed)
    out: list[tuple[Any, ...]] = [(obs.tolist(), info["truth"])]
    for a in actions:
        obs, reward, terminated, truncated, info = env.step(volts(a))
        out.append((obs.tolist(), reward, terminated, truncated, info["truth"], info["safety_trips"]))
    return out


@pytest.mark.parametrize("env_id", IDS)
def test_check_env_passes(env_id: str, closing: Callable[..., Any]) -> None:
    env = closing(gymnasium.make(env_id))
    check_env(env.unwrapped)
    check_env(closing(gymnasium.make(env_id, observation="raw")).unwrapped)


@pytest.mark.parametrize("env_id", IDS)
@pytest.mark.filterwarnings("ignore:.*different from the unwrapped version:UserWarning")
def test_check_env_on_the_made_env(env_id: str, closing: Callable[..., Any]) -> None:
    env = closing(gymnasium.make(env_id))
    check_env(env)  # through the TimeLimit / order-enforcing wrappers gymnasium.make adds


def test_spaces_come_from_the_backend_spec(closing: Callable[..., Any]) -> None:
    beam = closing(gymnasium.make(BEAM_ID))
    assert beam.action_space.low.tolist() == [-10.0] and beam.action_space.high.tolist() == [10.0]
    assert beam.observation_space.shape == (4,)
    assert np.isfinite(beam.observation_space.low).all() and np.isfinite(beam.observation_space.high).all()
    gripper = closing(gymnasium.make(GRIPPER_ID))
    assert gripper.action_space.low.tolist() == [-1.5] and gripper.action_space.high.tolist() == [5.0]
    assert gripper.observation_space.shape == (2,)  # [slip mm/s, force mN]
    assert gripper.observation_space.high.tolist() == [80.0, 2500.0]
    raw = closing(gymnasium.make(GRIPPER_ID, observation="raw"))
    assert raw.observation_space.shape == (6,)


@pytest.mark.parametrize("env_id", IDS)
@pytest.mark.parametrize("observation", ["filtered", "raw"])
def test_observations_stay_in_the_space(env_id: str, observation: str, closing: Callable[..., Any]) -> None:
    env = closing(gymnasium.make(env_id, observation=observation))
    env.action_space.seed(5)
    obs, _ = env.reset(seed=5)
    assert env.observation_space.contains(obs)
    for _ in range(150):
        obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
        assert env.observation_space.contains(obs), obs
        assert np.isfinite(reward)
        if terminated or truncated:
            obs, _ = env.reset()
            assert env.observation_space.contains(obs)


@pytest.mark.parametrize("env_id", IDS)
def test_same_seed_same_trajectory(env_id: str, closing: Callable[..., Any]) -> None:
    rng = np.random.default_rng(0)
    hi = 3.0 if env_id == GRIPPER_ID else 2.0
    actions = rng.uniform(0.5, hi, 80).tolist()
    a = rollout(closing(gymnasium.make(env_id)), 11, actions)
    env = closing(gymnasium.make(env_id))
    rollout(env, 99, actions)  # another episode in between must not matter
    assert rollout(env, 11, actions) == a
    assert rollout(env, 12, actions) != a


def test_reset_without_seed_continues_a_reproducible_sequence(closing: Callable[..., Any]) -> None:
    def starts(env: gymnasium.Env[Any, Any]) -> list[float]:
        first, _ = env.reset(seed=4)
        return [float(first[0])] + [float(env.reset()[0][0]) for _ in range(3)]

    a = starts(closing(gymnasium.make(BEAM_ID)))
    assert a == starts(closing(gymnasium.make(BEAM_ID)))
    assert len(set(a)) == len(a)  # the ball starts somewhere else each episode


def test_beam_driven_to_one_side_fails_with_minus_one(closing: Callable[..., Any]) -> None:
    env = closing(gymnasium.make(BEAM_ID))
    env.reset(seed=3)
    rewards: list[float] = []
    for _ in range(200):
        # +10 V tilts the beam positive: x'' = -(5/7) g sin th rolls the ball to the left end.
        _, reward, terminated, truncated, info = env.step(volts(10.0))
        rewards.append(float(reward))
        if terminated:
            break
    assert terminated and not truncated
    assert rewards[-1] == -1.0 and set(rewards[:-1]) <= {0.0}  # eq. (19): 0 until the failure
    assert info["cause"] == "left_end"
    assert info["truth"]["ball_position_m"] <= -0.19 + 1e-9
    assert "bumper" in info["trip_counts"]  # the supervisor stopped pushing into the bumper


def test_gripper_closing_policy_reaches_ok_with_positive_reinforcement(closing: Callable[..., Any]) -> None:
    env = closing(gymnasium.make(GRIPPER_ID))
    obs, info = env.reset(seed=3)
    assert info["mdp_state"] == "not_touching"
    rewards: list[float] = []
    states: list[str] = []
    for _ in range(300):  # ~5 s at 17 ms
        obs, reward, terminated, _, info = env.step(volts(2.0))  # close steadily
        rewards.append(float(reward))
        states.append(info["mdp_state"])
        assert not terminated, "a steady 2 V grip must not drop the can"
    assert states.count("ok") > len(states) // 2
    assert max(rewards) > 0.0 and sum(rewards) > 0.0
    assert obs[1] > 250.0  # force, mN: holding the can
    assert info["truth"]["dropped"] == 0.0


def test_truncation_at_max_episode_steps(closing: Callable[..., Any]) -> None:
    assert gymnasium.spec(BEAM_ID).max_episode_steps == 1200
    assert gymnasium.spec(GRIPPER_ID).max_episode_steps == 600
    env = closing(gymnasium.make(BEAM_ID, max_episode_steps=5))
    env.reset(seed=0)
    flags = [env.step(volts(0.0))[2:4] for _ in range(5)]
    assert flags == [(False, False)] * 4 + [(False, True)]


def test_config_kwarg_accepts_a_path_or_a_loaded_config(closing: Callable[..., Any]) -> None:
    by_path = closing(gymnasium.make(BEAM_ID, config=str(BEAM_SIM)))
    loaded = closing(HilRigEnv(config=load_config(BEAM_SIM)))
    actions = [1.0, -2.0, 0.5] * 10
    assert rollout(by_path, 2, actions) == rollout(loaded, 2, actions)


def test_unknown_backend_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match=r'kind = "bullet"'):
        HilRigEnv(backend="pybullet-gpu")
    with pytest.raises(ValueError, match="unknown rig"):
        HilRigEnv(rig="snake")  # type: ignore[arg-type]


def test_bullet_backend_runs_from_its_config_or_is_a_clear_error(closing: Callable[..., Any]) -> None:
    if not ((ROOT / "deploy" / "beam-bullet.toml").exists() and (ROOT / "sim_backends" / "bullet").exists()):
        with pytest.raises(ValueError, match=r'\[backend\] kind = "bullet"'):
            gymnasium.make(BEAM_ID, backend="bullet")
        return
    pytest.importorskip("pybullet")
    env = closing(gymnasium.make(BEAM_ID, backend="bullet"))
    assert env.unwrapped.config.backend.kind == "bullet"
    check_env(env.unwrapped)
    env.reset(seed=3)
    for _ in range(200):
        _, reward, terminated, _, info = env.step(volts(10.0))
        if terminated:
            break
    assert terminated and reward == -1.0 and info["cause"] == "left_end"


def test_bullet_gripper_passes_check_env(closing: Callable[..., Any]) -> None:
    pytest.importorskip("pybullet")
    env = closing(gymnasium.make(GRIPPER_ID, backend="bullet"))
    assert env.unwrapped.config.backend.kind == "bullet"
    assert env.unwrapped.config.backend.model == "gripper"
    check_env(env.unwrapped)
    check_env(closing(gymnasium.make(GRIPPER_ID, backend="bullet", observation="raw")).unwrapped)
    obs, info = env.reset(seed=3)
    for _ in range(150):  # ~2.5 s closing at 3 V: the grip carries the can
        obs, _, terminated, _, info = env.step(volts(3.0))
        assert not terminated
    assert obs[1] > 1000.0 and info["truth"]["held_by_experimenter"] == 0.0


def test_step_before_reset_and_render_modes() -> None:
    env = HilRigEnv()
    try:
        with pytest.raises(RuntimeError, match="reset"):
            env.step(volts(0.0))
    finally:
        env.close()
        env.close()  # idempotent
    with pytest.raises(ValueError, match="render_mode"):
        HilRigEnv(render_mode="human")


def test_register_envs_is_idempotent() -> None:
    before = {k: v for k, v in gymnasium.registry.items() if k.startswith("hil/")}
    register_envs()
    register_envs()
    assert {k: v for k, v in gymnasium.registry.items() if k.startswith("hil/")} == before
    assert set(before) >= {BEAM_ID, GRIPPER_ID}


def test_the_documented_module_prefix_makes_every_env_in_a_fresh_interpreter() -> None:
    """gymnasium.make("sim_backends.gym_envs:hil/<Name>-v0") works without importing the module
    first (Gymnasium's way for third-party environments; it has no plugin registry in 1.x)."""
    import subprocess
    import sys

    code = (
        "import gymnasium\n"
        "for name in ('BallBeam-v0', 'Gripper-v0', 'PegInHole-v0', 'SnakeHeadLift-v0'):\n"
        "    env = gymnasium.make('sim_backends.gym_envs:hil/' + name)\n"
        "    env.reset(seed=0)\n"
        "    env.close()\n"
        "print('ok')\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and proc.stdout.strip().endswith("ok"), proc.stderr
