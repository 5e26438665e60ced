"""Gymnasium adapters against the real library: check_env, rewards, termination, and a policy in Pendulum-v1."""

from __future__ import annotations

import math
from pathlib import Path

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import nldpc
from nldpc.integrations.gym_env import PolicyController, ProblemEnv, run_episodes

A, B = np.array([[1.2, 1.0], [0.0, 1.0]]), np.array([[1.0], [0.5]])


def problem(x_max: float = 10.0) -> nldpc.ControlProblem:
    return nldpc.ControlProblem(
        plant=nldpc.LinearPlant(A, B), horizon=3, Q_x=5.0, Q_u=0.5,
        state_set=nldpc.Box.symmetric(x_max, 2), input_set=nldpc.Box.symmetric(1.0, 1),
        initial_states=nldpc.UniformStates(torch.full((2,), -2.0), torch.full((2,), 2.0)))


def lqr_policy() -> nldpc.MLPPolicy:
    K, _ = nldpc.lqr_gain(A, B, 5 * np.eye(2), 0.5 * np.eye(1))
    torch.manual_seed(0)
    return nldpc.MLPPolicy(2, 1, 3, layers=1, width=8, saturation="clamp", u_lower=[-1.0], u_upper=[1.0],
                           zero_at_origin=True, base_gains=nldpc.MLPPolicy.predictive_gains(A, B, K, 3)).eval()


def test_problem_env_passes_check_env():
    env = ProblemEnv(problem(), max_steps=50)
    check_env(env, skip_render_check=True)
    assert env.observation_space.shape == (2,) and env.action_space.shape == (1,)
    np.testing.assert_array_equal(env.observation_space.high, [10.0, 10.0])
    np.testing.assert_array_equal(env.action_space.low, [-1.0])


def test_reward_is_minus_the_stage_cost_and_the_plant_steps():
    env = ProblemEnv(problem())
    x0 = np.array([1.0, -0.5])
    obs, _ = env.reset(options={"state": x0})
    np.testing.assert_allclose(obs, x0)
    obs, reward, term, trunc, info = env.step(np.array([3.0], dtype=np.float32))  # clipped to 1
    assert reward == pytest.approx(-(5 * (1.0 + 0.25) + 0.5 * 1.0), rel=1e-6)
    np.testing.assert_allclose(obs, A @ x0 + B[:, 0] * 1.0, rtol=1e-6)
    assert (term, trunc, info["left_state_set"]) == (False, False, False)


def test_leaving_the_state_box_terminates_and_the_horizon_truncates():
    env = ProblemEnv(problem(x_max=3.0), max_steps=4)
    env.reset(options={"state": [2.5, 1.0]})
    obs, _, term, trunc, info = env.step(np.array([1.0], dtype=np.float32))  # x1 = 1.2*2.5 + 1 + 1 = 5 > 3
    assert term and not trunc and info["left_state_set"] and obs[0] > 3.0
    env.reset(options={"state": [0.0, 0.0]})
    flags = [env.step(np.zeros(1, dtype=np.float32))[2:4] for _ in range(4)]
    assert flags == [(False, False)] * 3 + [(False, True)]
    with pytest.raises(ValueError, match=r"options\['state'\] must be 2 finite numbers"):
        env.reset(options={"state": [1.0]})


def test_seeded_reset_draws_from_the_problem_distribution():
    env = ProblemEnv(problem())
    a, b = env.reset(seed=7)[0], env.reset(seed=7)[0]
    np.testing.assert_array_equal(a, b)
    draws = np.array([env.reset()[0] for _ in range(200)])
    assert np.all(np.abs(draws) <= 2.0) and draws.std(0).min() > 0.9  # uniform on [-2, 2]: std 1.15


def test_policy_in_problem_env_reproduces_nldpc_closed_loop():
    prob, policy = problem(), lqr_policy()
    env = ProblemEnv(prob, max_steps=20)
    ctrl = PolicyController(policy, action_space=env.action_space)
    stats = run_episodes(env, ctrl, episodes=3, seed=1)
    with torch.no_grad():
        traj = nldpc.closed_loop(prob.plant, policy, torch.as_tensor(stats.first_states, dtype=torch.float32), 20)
        cost = prob.stage_cost(traj.x[:, :-1], traj.u).sum(1).double().numpy()
    np.testing.assert_allclose(stats.last_states, traj.x[:, -1].double().numpy(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(stats.returns, -cost, rtol=1e-5)
    assert stats.lengths.tolist() == [20] * 3 and not stats.terminated.any()


def pendulum_state(obs: np.ndarray) -> np.ndarray:
    """Pendulum-v1 observation (cos th, sin th, th_dot) -> (th, th_dot), th in (-pi, pi]."""
    return np.stack([np.arctan2(obs[:, 1], obs[:, 0]), obs[:, 2]], axis=1)


def test_policy_controller_in_gymnasium_pendulum():
    """A linear law through to_state in gymnasium's own env: the action is clip(-K x), and it holds upright."""
    env = gymnasium.make("Pendulum-v1")
    policy = nldpc.MLPPolicy(2, 1, 1, layers=0, width=1, bias=False).eval()
    with torch.no_grad():
        policy.net[0].weight.copy_(torch.tensor([[-20.0, -5.0]]))
    ctrl = PolicyController(policy, action_space=env.action_space, to_state=pendulum_state)
    obs = np.array([math.cos(0.05), math.sin(0.05), 0.1], dtype=np.float32)
    assert ctrl(obs)[0] == pytest.approx(-(20 * 0.05 + 5 * 0.1), rel=1e-5)
    assert ctrl(np.array([1.0, 0.0, -8.0], dtype=np.float32))[0] == 2.0  # clipped to the max torque
    stats = run_episodes(env, ctrl, episodes=5, seed=0, options={"x_init": 0.1, "y_init": 0.1})
    assert np.all(np.abs(stats.last_states[:, 0]) < 1e-2) and stats.lengths.tolist() == [200] * 5
    with pytest.raises(ValueError, match=r"to_state must map observations"):
        PolicyController(policy, action_space=env.action_space, to_state=lambda o: o)(obs)


def test_pendulum_plant_is_gymnasiums_step():
    """examples/gym_pendulum/pendulum.py against Pendulum-v1 itself: random torques, then pumping to the speed limit.

    To 1e-6, not to round-off: gymnasium multiplies the float32 action in float32 (``3.0 * u`` stays
    float32 under NumPy 2's promotion rules), the plant in float64.
    """
    from nldpc.plants.user import resolve_callable

    example = Path(__file__).resolve().parents[1] / "examples" / "gym_pendulum" / "pendulum.py"
    angle = resolve_callable(f"{example}:make_plant")()
    cos_sin = resolve_callable(f"{example}:make_plant_cos_sin")()
    env = gymnasium.make("Pendulum-v1", max_episode_steps=300)
    env.reset(seed=3)
    th, thdot = env.unwrapped.state  # float64, where the observation is rounded to float32
    x = torch.tensor([[th, thdot]], dtype=torch.float64)
    z = torch.tensor([[math.cos(th) - 1.0, math.sin(th), thdot]], dtype=torch.float64)
    random = np.random.default_rng(0).uniform(-2, 2, size=(100, 1)).astype(np.float32)
    fastest = 0.0
    for k in range(300):  # random torques, then 2 sign(theta_dot): pumps energy up to the speed limit
        u = random[k] if k < 100 else np.array([2.0 if env.unwrapped.state[1] >= 0 else -2.0], dtype=np.float32)
        obs, reward, *_ = env.step(u)
        ut = torch.as_tensor(u[None].astype(np.float64))
        cost = float(x[0, 0] ** 2 + 0.1 * x[0, 1] ** 2 + 0.001 * ut[0, 0] ** 2)  # the config's stage cost
        x, z = angle.step(x, ut), cos_sin.step(z, ut)
        th, thdot = env.unwrapped.state
        assert reward == pytest.approx(-cost, rel=1e-5, abs=1e-6)
        np.testing.assert_allclose([math.cos(th), math.sin(th), thdot],
                                   [math.cos(x[0, 0]), math.sin(x[0, 0]), x[0, 1]], atol=1e-6)
        np.testing.assert_allclose([math.cos(th) - 1, math.sin(th), thdot], z[0].numpy(), atol=1e-6)
        assert -math.pi <= float(x[0, 0]) < math.pi
        fastest = max(fastest, abs(thdot))
    assert fastest == 8.0  # the speed clip was exercised
