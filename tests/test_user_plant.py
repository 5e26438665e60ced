"""Plants written in the user's own Python code, named in a config, and the checks they pass."""

from __future__ import annotations

import textwrap

import numpy as np
import pytest
import torch

import nldpc
from nldpc.run.config import ConfigError, config_from_dict

# A hovering mass in physical units: height h (m), vertical speed v (m/s), thrust T (N).
# The model is written the way a user would, with a dataclass for its parameters; its
# equilibrium is not the origin (it hovers at h = 10 m with T = m g), so the config gives
# the operating point and the library shifts it.
HOVER_FILE = '''
from dataclasses import dataclass

import torch

import nldpc


@dataclass(frozen=True)
class Mass:
    m: float = 2.0
    g: float = 9.81
    drag: float = 0.3


def make_plant(dt=0.1, m=2.0):
    p = Mass(m=m)

    def f(X, U):
        h, v = X[:, 0], X[:, 1]
        a = U[:, 0] / p.m - p.g - p.drag * v / p.m
        return torch.stack([h + dt * v, v + dt * a], dim=-1)

    return nldpc.FunctionPlant(f, nx=2, nu=1)


class Unbatched(nldpc.Plant):
    nx, nu = 2, 1

    def step(self, x, u):
        return torch.stack([x[0, 0] + 0.1 * x[0, 1], x[0, 1] + 0.1 * u[0, 0]])


class Numpy(nldpc.Plant):
    nx, nu = 2, 1

    def step(self, x, u):
        return torch.as_tensor(x.detach().numpy() + 0.1 * u.detach().numpy())


class Mixing(nldpc.Plant):
    nx, nu = 2, 1

    def step(self, x, u):
        return x + 0.1 * u - 0.01 * x.mean(0, keepdim=True)


class NoInput(nldpc.Plant):
    nx, nu = 2, 1

    def step(self, x, u):
        return 0.9 * x


def make_unbatched():
    return Unbatched()


def make_numpy():
    return Numpy()


def make_mixing():
    return Mixing()


def make_no_input():
    return NoInput()


def make_not_a_plant():
    return [[1.0]]


def make_statespace():
    import control

    return control.ss([[0.0, 1.0], [0.0, 0.0]], [[0.0], [1.0]], [[1.0, 0.0]], 0.0)
'''


@pytest.fixture
def plant_file(tmp_path, monkeypatch):
    """The user's file in a project folder, which is the working directory."""
    (tmp_path / "models").mkdir()
    (tmp_path / "models" / "hover.py").write_text(textwrap.dedent(HOVER_FILE))
    monkeypatch.chdir(tmp_path)
    return "models/hover.py"


def hover_config(factory: str, **plant) -> dict:
    return {
        "name": "user_hover",
        "seed": 1,
        "recipe": "fixed",
        "plant": {"type": "python", "factory": factory, "kwargs": {"dt": 0.1}, "x_e": [10.0, 0.0],
                  "u_e": [2.0 * 9.81], "constraints_in": "physical", "state_names": ["h", "v"],
                  "state_units": ["m", "m/s"], "input_names": ["T"], "input_units": ["N"], **plant},
        # Physical units: the mass stays between 0 and 20 m, thrust between 0 and 2 m g.
        "constraints": {"x_min": [0.0, -5.0], "x_max": [20.0, 5.0], "u_min": 0.0, "u_max": 4.0 * 9.81},
        "objective": {"horizon": 3, "Q_x": 1.0, "Q_u": 0.1, "terminal_cost": "dare"},
        "initial_states": {"distribution": "uniform", "low": -1.0, "high": 1.0,
                           "n_train": 64, "n_dev": 32, "n_test": 16},
        "policy": {"layers": 2, "width": 8, "saturation": "clamp", "zero_at_origin": True, "base": "lqr"},
        "lyapunov": {"layers": 2, "width": 8},
        "training": {"epochs": 4, "rollout": "closed_loop", "rollout_steps": 20, "checkpoint_every": 2},
        "evaluation": {"count": 50, "boxes": [1.0], "steps": 60},
    }


def test_user_plant_from_a_file_trains_from_a_config_end_to_end(plant_file, tmp_path):
    cfg = config_from_dict(hover_config(f"{plant_file}:make_plant"))
    run = nldpc.train_run(cfg, tmp_path / "run", progress=False)
    plant = run.problem.plant
    assert plant.state_units == ("m", "m/s") and plant.u_e.tolist() == [2.0 * 9.81]
    # The physical bounds arrive shifted: height 0..20 m around 10 m, thrust 0..4g around 2g.
    assert run.problem.state_set.lower.tolist() == [-10.0, -5.0]
    assert run.problem.input_set.lower.tolist() == pytest.approx([-2.0 * 9.81])
    assert run.info["training"]["status"] == "complete"
    results = nldpc.evaluate_run(nldpc.load(tmp_path / "run", trust_code=True))
    res = results["|x_i| <= 1"]
    assert res.reach_rate == 1.0 and res.state_violations == 0 and res.input_violations == 0
    # Reloaded from the run folder, the policy holds the mass at 10 m in physical units.
    loaded = nldpc.load(tmp_path / "run", trust_code=True)
    x0 = torch.tensor([[0.8, -0.5]])
    traj = loaded.problem.plant.operating_point.trajectory_to_physical(
        nldpc.closed_loop(loaded.problem.plant, loaded.policy, x0, 60))
    assert traj.x[0, 0].tolist() == pytest.approx([10.8, -0.5])
    assert traj.x[0, -1].tolist() == pytest.approx([10.0, 0.0], abs=1e-2)
    assert traj.u[0, -1, 0].item() == pytest.approx(2.0 * 9.81, abs=1e-2)


def test_user_plant_from_an_installed_module():
    cfg = config_from_dict({"plant": {"type": "python", "factory": "nldpc.plants.pvtol:pvtol_linear_plant",
                                      "kwargs": {"dt": 0.1, "discretization": "euler"}}})
    plant = nldpc.build_plant(cfg)
    assert plant.dt == 0.1 and plant.method == "euler" and plant.state_names[2] == "theta"


def test_user_statespace_is_discretized_with_the_configs_sampling_time(plant_file):
    pytest.importorskip("control")
    cfg = config_from_dict({"plant": {"type": "python", "factory": f"{plant_file}:make_statespace", "dt": 0.1}})
    plant = nldpc.build_plant(cfg)
    assert np.allclose(plant.B.numpy()[:, 0], [0.005, 0.1]) and plant.dt == 0.1
    with pytest.raises(ConfigError, match=r"give the sampling time.*\(set plant.dt\)"):
        nldpc.build_plant(config_from_dict({"plant": {"type": "python", "factory": f"{plant_file}:make_statespace"}}))


@pytest.mark.parametrize("factory, kwargs, message", [
    ("models/missing.py:make_plant", {}, r"file 'models/missing.py' does not exist .*fix the path"),
    ("{file}:make_plnat", {}, r"no attribute 'make_plnat' \(did you mean 'make_plant'\?\); its callables: .*make_"),
    ("{file}:MAKE_PLANT", {}, r"\(did you mean 'make_plant'\?\)"),
    ("no_such_package_xyz.models:make_plant", {}, r"cannot import module 'no_such_package_xyz.models'"),
    ("{file}", {}, r"expected 'path/to/file.py:function'"),
    ("{file}:make_plant", {"mass": 3.0}, r"plant.kwargs: calling .* unexpected keyword argument 'mass'"),
    ("{file}:make_not_a_plant", {}, r"returned list, expected an nldpc.Plant or a control.StateSpace"),
    ("{file}:make_unbatched", {}, r"is not batched: .* must return a tensor of shape \(3, 2\), got \(2,\)"),
    ("{file}:make_numpy", {}, r"is not differentiable: its output carries no gradient; write it with torch operations"),
    ("{file}:make_mixing", {}, r"mixes samples of a batch: row i of its output must depend only on row i"),
    ("{file}:make_no_input", {}, r"not differentiable in u: no gradient flows from its output to u"),
])
def test_bad_user_plants_fail_early_naming_the_problem_and_fix(plant_file, factory, kwargs, message):
    data = {"plant": {"type": "python", "factory": factory.format(file=plant_file), "kwargs": kwargs}}
    with pytest.raises(ConfigError, match=message):
        nldpc.build_plant(config_from_dict(data))


def test_user_plant_whose_origin_is_not_an_equilibrium(plant_file):
    # Without the operating point the physical model falls under gravity at the origin.
    data = hover_config(f"{plant_file}:make_plant")
    plain = {k: v for k, v in data["plant"].items() if k not in ("x_e", "u_e", "constraints_in")}
    with pytest.raises(ConfigError, match=r"f\(0, 0\) = .* is not the origin.*give its operating point .*plant.x_e"):
        nldpc.build_plant(config_from_dict({"plant": plain}))
    # With a wrong hover thrust the shift is refused, naming the residual and the fix.
    data["plant"]["u_e"] = [15.0]
    with pytest.raises(ConfigError, match=r"not an equilibrium.*set plant.u_e to the input that holds the plant"):
        nldpc.build_plant(config_from_dict(data))
    # A dt the factory did not build with does not apply to a discrete plant.
    data["plant"].update(u_e=[2.0 * 9.81], dt=0.2)
    with pytest.raises(ConfigError, match=r"plant.dt = 0.2 does not apply"):
        nldpc.build_plant(config_from_dict(data))
