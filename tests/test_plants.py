"""Continuous-time models, discretization, equilibria and physical units, the PVTOL aircraft, python-control."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import nldpc
from nldpc.plants.continuous import ContinuousLinearPlant, ContinuousPlant, discretize_linear, integrate
from nldpc.plants.operating_point import OperatingPoint, ShiftedPlant, operating_point_of
from nldpc.plants.pvtol import (
    PVTOLParameters,
    pvtol_dynamics,
    pvtol_linear_plant,
    pvtol_linearization,
    pvtol_nonlinear_plant,
)
from nldpc.run.config import ConfigError, config_from_dict, config_to_toml, default_config_path, load_config

P = PVTOLParameters()
BOX5 = {"x_min": -5.0, "x_max": 5.0, "u_min": -5.0, "u_max": 5.0}


@pytest.fixture
def float64():
    """Run a test with float64 as torch's default dtype (plants built inside it are float64)."""
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(old)


def random_system(seed: int, nx: int = 4, nu: int = 2) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.normal(size=(nx, nx)), rng.normal(size=(nx, nu))


# --- linear: exact zero-order hold and forward Euler -------------------------------------------

@pytest.mark.parametrize("system", ["pvtol", "random"])
def test_zoh_matches_scipy_cont2discrete(system):
    signal = pytest.importorskip("scipy.signal")
    A_c, B_c = pvtol_linearization(P) if system == "pvtol" else random_system(0)
    dt = 0.2
    A_ref, B_ref, *_ = signal.cont2discrete((A_c, B_c, np.eye(A_c.shape[0]), 0), dt, method="zoh")
    A, B = discretize_linear(A_c, B_c, dt)
    assert np.abs(A.numpy() - A_ref).max() <= 1e-12
    assert np.abs(B.numpy() - B_ref).max() <= 1e-12
    plant = ContinuousLinearPlant(A_c, B_c, dt=dt)
    assert np.abs(plant.A.double().numpy() - A_ref).max() <= 1e-6  # stored in the default dtype


def test_euler_is_first_order_and_batched_discretization_is_differentiable():
    A_c, B_c = pvtol_linearization(P)
    A, B = discretize_linear(A_c, B_c, 0.2, method="euler")
    assert np.allclose(A.numpy(), np.eye(6) + 0.2 * A_c) and np.allclose(B.numpy(), 0.2 * B_c)
    # A batch of systems and sampling times at once, gradients to all of A_c, B_c and dt.
    Ac = torch.tensor(np.stack([random_system(s, 3, 1)[0] for s in range(4)]), requires_grad=True)
    Bc = torch.tensor(np.stack([random_system(s, 3, 1)[1] for s in range(4)]), requires_grad=True)
    dt = torch.tensor([0.05, 0.1, 0.2, 0.3], dtype=torch.float64, requires_grad=True)
    Ad, Bd = discretize_linear(Ac, Bc, dt)
    assert Ad.shape == (4, 3, 3) and Bd.shape == (4, 3, 1)
    A1, _ = discretize_linear(Ac[2], Bc[2], 0.2)
    assert torch.allclose(Ad[2], A1)
    assert torch.autograd.gradcheck(lambda a, b, h: discretize_linear(a, b, h)[1].sum(), (Ac[:1], Bc[:1], dt[:1]))
    # d expm(A dt)/d dt = A expm(A dt)
    (g,) = torch.autograd.grad(Ad[1].sum(), dt)
    assert torch.allclose(g[1], (Ac[1] @ Ad[1]).sum().detach(), atol=1e-9)


def test_discretization_rejects_bad_sampling_time_and_shapes():
    with pytest.raises(ValueError, match="sampling time must be a finite number > 0"):
        discretize_linear(np.eye(2), np.ones((2, 1)), 0.0)
    with pytest.raises(ValueError, match="A_c must be square"):
        discretize_linear(np.eye(2), np.ones((3, 1)), 0.1)
    with pytest.raises(ValueError, match="expected one of"):
        discretize_linear(np.eye(2), np.ones((2, 1)), 0.1, method="rk4")


# --- nonlinear: RK4 ---------------------------------------------------------------------------

def _reference_rollout(x0: np.ndarray, U: np.ndarray) -> np.ndarray:
    """``solve_ivp`` (DOP853, rtol 1e-10, atol 1e-12) of the physical PVTOL, inputs held over 0.2 s."""
    integrate_ivp = pytest.importorskip("scipy.integrate").solve_ivp
    out = np.empty((x0.shape[0], U.shape[0] + 1, 6))
    for i in range(x0.shape[0]):
        x = out[i, 0] = x0[i]
        for k in range(U.shape[0]):
            thrust = torch.tensor(U[k, i] + [0.0, P.hover_thrust])[None]

            def rhs(t, X, thrust=thrust):
                return pvtol_dynamics(torch.tensor(X)[None], thrust, P)[0].numpy()

            x = out[i, k + 1] = integrate_ivp(rhs, (0.0, 0.2), x, method="DOP853", rtol=1e-10, atol=1e-12).y[:, -1]
    return out


def _rollout(plant, x0: np.ndarray, U: np.ndarray) -> np.ndarray:
    x = torch.tensor(x0)
    xs = [x]
    for k in range(U.shape[0]):
        x = plant.step(x, torch.tensor(U[k]))
        xs.append(x)
    return torch.stack(xs, 1).numpy()


def test_rk4_matches_solve_ivp_to_stated_error(float64):
    """Stated error of the nonlinear PVTOL plant (RK4, 4 substeps of 0.05 s) against a tight reference.

    Eight states uniform in |x_i| <= 1 and inputs uniform in |u_i| <= 5 (open loop, far from hover):
    at most 1e-4 after one 0.2 s interval and 1e-3 after ten (1e-5 for states and inputs ten
    times smaller); fourth-order convergence in the number of substeps.
    """
    rng = np.random.default_rng(0)
    x0, U = rng.uniform(-1, 1, (8, 6)), rng.uniform(-5, 5, (10, 8, 2))
    ref = _reference_rollout(x0, U)
    err = {s: np.abs(_rollout(pvtol_nonlinear_plant(substeps=s), x0, U) - ref) for s in (2, 4, 8)}
    assert err[4][:, 1].max() <= 1e-4
    assert err[4].max() <= 1e-3
    assert err[2].max() / err[4].max() > 12 and err[4].max() / err[8].max() > 12  # ~2^4 per halving
    # Near hover, where the controller works, the error is far smaller.
    small = np.abs(_rollout(pvtol_nonlinear_plant(), x0 * 0.1, U * 0.1) - _reference_rollout(x0 * 0.1, U * 0.1))
    assert small.max() <= 1e-5


def test_gradients_flow_through_rk4(float64):
    plant = pvtol_nonlinear_plant(substeps=2)
    gen = torch.Generator().manual_seed(2)
    x = (0.3 * torch.randn(3, 6, dtype=torch.float64, generator=gen)).requires_grad_(True)
    u = torch.randn(3, 2, dtype=torch.float64, generator=gen).requires_grad_(True)
    assert torch.autograd.gradcheck(plant.step, (x, u))

    def pendulum(x, u):
        return torch.stack([x[:, 1], -torch.sin(x[:, 0]) - 0.1 * x[:, 1] + u[:, 0]], -1)

    x = torch.tensor([[0.5, -0.2], [1.0, 0.3]], dtype=torch.float64, requires_grad=True)
    u = torch.tensor([[0.1], [-0.4]], dtype=torch.float64, requires_grad=True)
    for method in ("rk4", "euler"):
        assert torch.autograd.gradcheck(lambda a, b, m=method: integrate(pendulum, a, b, 0.3, substeps=3, method=m),
                                        (x, u))


def test_rk4_is_exact_on_polynomials_of_degree_four():
    # dx/dt = t^3 written autonomously: x = (t, y), y' = t^3; RK4 integrates it exactly.
    def f(x, u):
        return torch.stack([torch.ones_like(x[:, 0]), x[:, 0] ** 3], -1)

    x1 = integrate(f, torch.zeros(1, 2, dtype=torch.float64), torch.zeros(1, 1, dtype=torch.float64), 1.3)
    assert x1[0, 1].item() == pytest.approx(1.3**4 / 4, rel=1e-12)


# --- PVTOL aircraft ---------------------------------------------------------------------------

def test_pvtol_linearization_is_the_jacobian_of_the_nonlinear_model(float64):
    X0 = torch.zeros(1, 6, dtype=torch.float64)
    U0 = torch.tensor([[0.0, P.hover_thrust]], dtype=torch.float64)
    J_x, J_u = torch.autograd.functional.jacobian(lambda X, U: pvtol_dynamics(X, U, P), (X0, U0))
    A_c, B_c = pvtol_linearization(P)
    assert np.allclose(J_x[0, :, 0].numpy(), A_c, atol=1e-12) and np.allclose(J_u[0, :, 0].numpy(), B_c, atol=1e-12)
    # The discretized nonlinear plant linearizes to the ZOH of that linearization.
    A, B = pvtol_nonlinear_plant(substeps=8).linearization()
    lin = pvtol_linear_plant()
    A_ref, B_ref = discretize_linear(A_c, B_c, 0.2)
    assert np.abs(A - A_ref.numpy()).max() <= 1e-5 and np.abs(B - B_ref.numpy()).max() <= 1e-5
    assert np.allclose(lin.A.numpy(), A_ref.numpy())


def test_hover_is_the_origin_and_deviation_model_matches_physical_model(float64):
    plant = pvtol_nonlinear_plant()
    zero = plant.step(torch.zeros(4, 6), torch.zeros(4, 2))
    assert torch.equal(zero, torch.zeros(4, 6))
    assert plant.u_e.tolist() == [0.0, P.hover_thrust] and plant.state_units[2] == "rad"
    # The deviation form (free of the m g cancellation) agrees with the physical equations.
    gen = torch.Generator().manual_seed(1)
    x, u = 0.5 * torch.randn(16, 6, generator=gen), 3 * torch.randn(16, 2, generator=gen)
    op = operating_point_of(plant)
    phys = pvtol_dynamics(op.state_to_physical(x), op.input_to_physical(u), P)
    assert torch.allclose(plant.derivative(x, u), phys, atol=1e-12)
    # A hover point elsewhere in the plane is the same dynamics.
    moved = pvtol_nonlinear_plant(x_e=[3.0, 10.0, 0, 0, 0, 0])
    assert torch.allclose(moved.step(x, u), plant.step(x, u)) and moved.x_e[1] == 10.0


def test_pvtol_rejects_an_operating_point_that_is_not_an_equilibrium():
    with pytest.raises(ValueError, match=r"not an equilibrium.*hover\s+thrust m g"):
        pvtol_nonlinear_plant(u_e=[0.0, 30.0])
    with pytest.raises(ValueError, match="not an equilibrium"):
        pvtol_nonlinear_plant(x_e=[0, 0, 0.3, 0, 0, 0])
    with pytest.raises(ValueError, match="only the position"):
        pvtol_linear_plant(x_e=[0, 0, 0, 1.0, 0, 0])
    with pytest.raises(ValueError, match=r"kwargs\.m: expected a finite number > 0"):
        PVTOLParameters(m=-1.0)


# --- equilibria and physical units ------------------------------------------------------------

def test_shifted_plant_has_its_equilibrium_at_the_origin_and_round_trips_units():
    # A hovering mass: height, velocity; thrust U holds it against gravity at U = m g.
    m, g, dt = 2.0, 9.81, 0.1

    def f(X, U):
        return torch.stack([X[:, 0] + dt * X[:, 1], X[:, 1] + dt * (U[:, 0] / m - g - 0.3 * X[:, 1])], -1)

    op = OperatingPoint.create(2, 1, x_e=[10.0, 0.0], u_e=[m * g], state_names=["h", "v"],
                               state_units=["m", "m/s"], input_names=["T"], input_units=["N"])
    plant = ShiftedPlant(nldpc.FunctionPlant(f, nx=2, nu=1), op)
    assert torch.equal(plant.step(torch.zeros(1, 2), torch.zeros(1, 1)), torch.zeros(1, 2))
    gen = torch.Generator().manual_seed(0)
    x, u = torch.randn(5, 2, generator=gen), torch.randn(5, 1, generator=gen)
    X, U = op.state_to_physical(x), op.input_to_physical(u)
    # float32 round trip through offsets of 10 m and 19.6 N: exact to the offsets' round-off.
    assert torch.allclose(op.state_to_deviation(X), x, atol=1e-5)
    assert torch.allclose(op.input_to_deviation(U), u, atol=1e-5)
    assert torch.allclose(op.state_to_physical(plant.step(x, u)), f(X, U), atol=1e-5)
    assert np.allclose(op.state_to_physical(np.zeros((3, 2))), [[10.0, 0.0]] * 3)
    traj = nldpc.closed_loop(plant, _Zero(1), x, 4)
    phys = op.trajectory_to_physical(traj)
    assert torch.allclose(phys.x - traj.x, torch.tensor([10.0, 0.0]))
    assert torch.allclose(phys.u, torch.full_like(phys.u, m * g))
    assert plant.state_units == ("m", "m/s") and plant.input_names == ("T",)
    with pytest.raises(ValueError, match=r"not an equilibrium.*set plant.u_e"):
        ShiftedPlant(nldpc.FunctionPlant(f, nx=2, nu=1), OperatingPoint.create(2, 1, x_e=[10.0, 0.0], u_e=[15.0]))
    with pytest.raises(ValueError, match=r"plant.x_e: expected 2 numbers"):
        OperatingPoint.create(2, 1, x_e=[1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match=r"plant.state_names: expected 2 entries"):
        OperatingPoint.create(2, 1, state_names=["h"])


class _Zero(torch.nn.Module):
    def __init__(self, nu: int) -> None:
        super().__init__()
        self.nu = nu

    def first_action(self, x):
        return torch.zeros(x.shape[0], self.nu, dtype=x.dtype)


def test_continuous_plant_in_physical_coordinates_is_shifted():
    def f(X, U):  # damped pendulum held at 30 degrees by a torque
        return torch.stack([X[:, 1], -9.81 * torch.sin(X[:, 0]) - 0.2 * X[:, 1] + U[:, 0]], -1)

    th = np.pi / 6
    plant = ContinuousPlant(f, nx=2, nu=1, dt=0.05, substeps=2,
                            operating_point=OperatingPoint.create(2, 1, x_e=[th, 0.0], u_e=[9.81 * np.sin(th)]))
    assert torch.equal(plant.step(torch.zeros(2, 2), torch.zeros(2, 1)), torch.zeros(2, 2))
    with pytest.raises(ValueError, match="not an equilibrium"):
        ContinuousPlant(f, nx=2, nu=1, dt=0.05, operating_point=OperatingPoint.create(2, 1, x_e=[th, 0.0]))
    with pytest.raises(ValueError, match="not batched"):
        ContinuousPlant(lambda x, u: x[0], nx=2, nu=1, dt=0.05)


def test_constraints_in_physical_units_equal_the_shifted_deviation_bounds():
    hover = P.hover_thrust
    phys = config_from_dict({"plant": {"type": "pvtol_nonlinear", "constraints_in": "physical"},
                             "constraints": {"x_min": -5.0, "x_max": 5.0, "u_min": [-5.0, hover - 5],
                                             "u_max": [5.0, hover + 5]}})
    dev = config_from_dict({"plant": {"type": "pvtol_nonlinear"}, "constraints": BOX5})
    p_phys, p_dev = nldpc.build_problem(phys), nldpc.build_problem(dev)
    assert torch.allclose(p_phys.input_set.lower, p_dev.input_set.lower, atol=1e-5)
    assert torch.allclose(p_phys.input_set.upper, p_dev.input_set.upper, atol=1e-5)
    assert torch.equal(p_phys.state_set.upper, p_dev.state_set.upper)
    below = config_from_dict({"plant": {"type": "pvtol", "constraints_in": "physical"}, "constraints": BOX5})
    with pytest.raises(ConfigError, match=r"u_e\[1\] = 39.2 \(F2\) lies outside the physical input bounds"):
        nldpc.build_problem(below)


# --- configs ----------------------------------------------------------------------------------

@pytest.mark.parametrize("name, plant_cls, method", [
    ("pvtol_paper", ContinuousLinearPlant, "euler"),
    ("pvtol", ContinuousLinearPlant, "zoh"),
    ("pvtol_nonlinear", ContinuousPlant, "rk4"),
])
def test_shipped_pvtol_configs_build(name, plant_cls, method, tmp_path):
    cfg = load_config(default_config_path(name))
    (tmp_path / "c.toml").write_text(config_to_toml(cfg))
    assert load_config(tmp_path / "c.toml") == cfg
    problem = nldpc.build_problem(cfg)
    assert isinstance(problem.plant, plant_cls) and problem.plant.method == method
    assert (problem.nx, problem.nu, problem.horizon) == (6, 2, 10)
    assert problem.plant.dt == 0.2 and problem.plant.input_units == ("N", "N")
    assert torch.allclose(problem.input_set.upper, torch.full((2,), 5.0))
    assert float(problem.Q_x[0, 0]) == 3.0 and float(problem.Q_u[0, 0]) == pytest.approx(0.1)
    assert (cfg.policy.layers, cfg.policy.width, cfg.lyapunov.layers, cfg.lyapunov.width) == (4, 20, 8, 40)
    if name == "pvtol_paper":  # the published values
        o, s = cfg.objective, cfg.initial_states
        assert (o.Q_V, o.Q_h, o.Q_g, cfg.policy.activation, cfg.lyapunov.activation) == (3.0, 2.0, 2.0, "relu", "relu")
        assert (s.distribution, s.n_train, s.n_dev, s.n_test) == ("normal", 3000, 3000, 3000)


@pytest.mark.parametrize("plant, message", [
    ({"type": "pvtol", "x_e": [0.0, 1.0]}, r"plant.x_e: expected 6 numbers"),
    ({"type": "pvtol", "state_units": ["m"]}, r"plant.state_units: expected 6 entries"),
    ({"type": "pvtol", "A": [[1.0]]}, r"plant.A does not apply to type = 'pvtol'"),
    ({"type": "pvtol", "discretization": "rk4"}, r"discretization = 'rk4' does not apply to type = 'pvtol'"),
    ({"type": "pvtol", "kwargs": {"mass": 4.0}}, r"plant.kwargs: .*mass.*the PVTOL parameters are m, J, r, g, c"),
    ({"type": "pvtol", "dt": -0.2}, r"plant.dt: expected the sampling time"),
    ({"type": "continuous_linear", "A": [[0.0, 1.0], [0.0, 0.0]], "B": [[0.0], [1.0]]}, r"needs the sampling time"),
    ({"type": "linear", "A": [[1.0, 1.0], [0.0, 1.0]], "B": [[0.0], [1.0], [2.0]]},
     r"plant.B: expected shape \(2, nu\)"),
    ({"type": "pvtol_nonlinear", "u_e": [0.0, 39.0]}, r"not an equilibrium.*f_c\(x_e, u_e\)"),
])
def test_bad_plant_configs_fail_early_naming_the_problem(plant, message):
    with pytest.raises(ConfigError, match=message):
        nldpc.build_plant(config_from_dict({"plant": plant}))


@pytest.mark.parametrize("sections, message", [
    ({"objective": {"Q_x": [1.0, 2.0]}}, r"objective.Q_x: expected a scalar, 6 diagonal entries"),
    ({"constraints": {"x_min": [-5.0, -5.0]}}, r"constraints.x_min: expected a number or 6 numbers, got 2"),
    ({"constraints": {"u_max": [5.0, 5.0, 5.0]}}, r"constraints.u_max: expected a number or 2 numbers, got 3"),
])
def test_dimension_mismatch_between_plant_weights_and_bounds(sections, message):
    data = {"plant": {"type": "pvtol"}, "constraints": dict(BOX5)}
    for sec, values in sections.items():
        data[sec] = {**data.get(sec, {}), **values}
    with pytest.raises(ConfigError, match=message):
        nldpc.build_problem(config_from_dict(data))


def test_continuous_linear_config_matches_pvtol_plant():
    A_c, B_c = pvtol_linearization(P)
    cfg = config_from_dict({"plant": {"type": "continuous_linear", "A": A_c.tolist(), "B": B_c.tolist(), "dt": 0.2,
                                      "u_e": [0.0, P.hover_thrust], "input_units": ["N", "N"]}})
    plant = nldpc.build_plant(cfg)
    assert torch.allclose(plant.A, pvtol_linear_plant().A) and plant.u_e[1] == P.hover_thrust
    assert plant.input_names == ("u1", "u2") and plant.input_units == ("N", "N")


# --- python-control ---------------------------------------------------------------------------

def test_plant_from_control_statespace():
    control = pytest.importorskip("control")
    from nldpc.plants.statespace import plant_from_statespace, statespace_from_plant

    A_c, B_c = pvtol_linearization(P)
    sys_c = control.ss(A_c, B_c, np.eye(6), np.zeros((6, 2)), states=list("abcdef"), inputs=["F1", "F2"])
    plant = plant_from_statespace(sys_c, dt=0.2)
    ref = control.sample_system(sys_c, 0.2, method="zoh")
    assert np.allclose(plant.A.numpy(), ref.A, atol=1e-6) and np.allclose(plant.B.numpy(), ref.B, atol=1e-6)
    assert plant.state_names == tuple("abcdef") and plant.dt == 0.2
    disc = plant_from_statespace(ref)
    assert np.allclose(disc.A.numpy(), ref.A, atol=1e-6) and disc.dt == 0.2
    back = statespace_from_plant(disc)
    assert back.dt == 0.2 and np.allclose(back.B, ref.B, atol=1e-6)
    with pytest.raises(ValueError, match="give the sampling time"):
        plant_from_statespace(sys_c)
    with pytest.raises(ValueError, match="has dt = 0.2, but dt = 0.1"):
        plant_from_statespace(ref, dt=0.1)
    with pytest.raises(ValueError, match="unspecified timebase"):
        plant_from_statespace(control.ss(A_c, B_c, np.eye(6), 0, None))
    with pytest.raises(TypeError, match=r"control.ss\(sys\)"):
        plant_from_statespace(control.tf([1], [1, 1]))
