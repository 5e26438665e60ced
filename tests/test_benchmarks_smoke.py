"""Every benchmark script runs end to end on a tiny size (no timing is asserted).

``benchmarks/evaluate_pvtol.py`` (trains the PVTOL configs),
``benchmarks/verify_nonlinear.py``, ``benchmarks/cegis.py``, ``benchmarks/split_rule.py``,
``benchmarks/pvtol_diagnosis.py`` and ``benchmarks/pvtol_retrain.py`` (need trained runs) have no tiny size
and are left out; ``benchmarks/verify_family.py``, ``benchmarks/ball_closure.py``,
``benchmarks/v_phase_step.py``, ``benchmarks/vertex_bound.py`` and ``benchmarks/verify_roa.py --basin`` run on a
tiny run trained here, ``benchmarks/time_to_verified.py`` on a tiny config.

NeuroMANCER itself runs only where its benchmark venv exists (``.bench-venvs/neuromancer``,
created by ``benchmarks/training_vs_neuromancer.py``; its import alone takes 30-60 s); the
parts of that benchmark that do not need it (our side, scoring an exported NeuroMANCER
policy, the quality floors) are tested here with a stand-in.
"""

from __future__ import annotations

import importlib.util
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("scipy")
pytest.importorskip("clarabel")
pytest.importorskip("osqp")

ROOT = Path(__file__).resolve().parent.parent
BENCH = ROOT / "benchmarks"
NM_VENV = ROOT / ".bench-venvs" / "neuromancer" / "bin" / "python"


def _run(script: str, *args: str, tmp_path: Path, tiny: bool = True) -> str:
    """Run a benchmark script (``--tiny --out FILE`` unless ``tiny=False``); its Markdown."""
    out = tmp_path / f"{Path(script).stem}.md"
    extra = ["--tiny", "--out", str(out)] if tiny else []
    proc = subprocess.run([sys.executable, str(BENCH / script), *extra, *args],
                          capture_output=True, text=True, timeout=900, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    text = out.read_text() if tiny else proc.stdout
    assert text.startswith("## ") and "Command: `" in text and "Machine: " in text and "| " in text
    probe = re.search(r"Speed probe [^:]*: ([0-9.]+) when it started, ([0-9.]+) when it wrote", text)
    assert probe and all(0 < float(v) < 1e4 for v in probe.groups()), "the header records the speed probe"
    return text


def _module(name: str):
    spec = importlib.util.spec_from_file_location(name, BENCH / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow  # 5-12 s each; the default CI run keeps inside its budget: `make test-slow`
def test_control_step(tmp_path):
    text = _run("control_step.py", tmp_path=tmp_path)
    for row in ("torch eager", "torch inference_mode", "TorchScript, frozen", "numpy", "OSQP MPC N = 10",
                "OSQP MPC N = 30"):
        assert row in text
    assert "| PVTOL |" in text and "| double integrator |" in text


@pytest.mark.slow  # 5-12 s each; the default CI run keeps inside its budget: `make test-slow`
def test_training_floor(tmp_path):
    text = _run("training_floor.py", tmp_path=tmp_path)
    for row in ("| nldpc.train |", "| bare loop (loss, backward, step, dev loss) |", "| bare loop without"):
        assert row in text


@pytest.mark.slow  # 5-12 s each; the default CI run keeps inside its budget: `make test-slow`
def test_training_scaling(tmp_path):
    text = _run("training_scaling.py", tmp_path=tmp_path)
    assert "| nx | 4 |" in text and "| N | 3 |" in text and "| m | 100 |" in text
    assert "backward" in text  # the profile
    if importlib.util.find_spec("matplotlib") is not None:
        assert (tmp_path / "training_scaling.png").is_file()


@pytest.mark.slow  # 5-12 s each; the default CI run keeps inside its budget: `make test-slow`
def test_certificate_throughput(tmp_path):
    pytest.importorskip("nldpc.certificates.statistical")
    text = _run("certificate_throughput.py", "--m", "50", "--steps", "3", "--repeats", "1", tmp_path=tmp_path,
                tiny=False)
    assert "steps/s" in text


@pytest.mark.skipif(shutil.which("gcc") is None, reason="no C compiler")
@pytest.mark.slow  # a minute or more: `make test-slow`
def test_export_latency(tmp_path):
    text = _run("export_latency.py", "--calls", "500", "--reps", "1", tmp_path=tmp_path, tiny=False)
    assert "| PVTOL |" in text


@pytest.mark.slow  # a minute or more (3 training processes); 2 ranks are tested in test_distributed.py
def test_distributed_training(tmp_path):
    text = _run("distributed_training.py", "--workdir", str(tmp_path / "work"), tmp_path=tmp_path)
    assert "| 1 process |" in text and "| torchrun, 2 ranks (gloo) |" in text and "Largest weight difference" in text


@pytest.mark.slow  # a minute or more: `make test-slow`
def test_training_vs_neuromancer_our_side(tmp_path):
    text = _run("training_vs_neuromancer.py", "--skip-neuromancer", tmp_path=tmp_path)
    assert "nldpc, paper config" in text and "quality floors" in text


@pytest.mark.skipif(not NM_VENV.is_file(), reason="NeuroMANCER's benchmark venv is not there")
def test_training_vs_neuromancer_with_neuromancer(tmp_path):
    text = _run("training_vs_neuromancer.py", "--no-install", tmp_path=tmp_path)
    assert "NeuroMANCER 2 epochs" in text and "torch + neuromancer" in text


def test_neuromancer_policy_scoring_with_a_stand_in():
    """What the NeuroMANCER script writes (weights, checks, closed loop, V) is scored with our metrics."""
    import nldpc
    from nldpc.run.config import with_overrides

    bench = _module("training_vs_neuromancer")
    cfg = with_overrides(nldpc.load_config(bench.PAPER), evaluation={"count": 8, "steps": 10})
    h = bench.held_out(cfg)
    torch.manual_seed(0)
    stand_in = nldpc.MLPPolicy(2, 1, 1, layers=4, width=20)
    lins = [m for m in stand_in.net if isinstance(m, torch.nn.Linear)]
    arrays = {f"W{i}": lin.weight.detach().double().numpy() for i, lin in enumerate(lins)}
    arrays.update({f"b{i}": lin.bias.detach().double().numpy() for i, lin in enumerate(lins)})
    x0 = torch.cat(list(h.x0.values()))
    with torch.no_grad():
        arrays["x_check"] = x0.double().numpy()
        arrays["u_check"] = stand_in.first_action(x0).double().numpy()
        X = nldpc.closed_loop(h.problem.plant, stand_in, x0, h.steps).x
    arrays["x_cl"] = X.double().numpy()
    arrays["V_cl"] = (X ** 2).sum(-1).double().numpy()  # V = ||x||^2
    res = bench.score_neuromancer(h, arrays)
    direct = bench.score(h, stand_in, nldpc.QuadraticLyapunov(2, P=np.eye(2)))
    for region in h.x0:
        assert res[region].reach_rate == direct[region].reach_rate
        assert res[region].cost_ratio == pytest.approx(direct[region].cost_ratio)
        assert res[region].decrease_rate == pytest.approx(direct[region].decrease_rate)
    ok, why = bench.floors(res)
    assert not ok and why.startswith("fails:")
    arrays["u_check"] = arrays["u_check"] + 1.0
    with pytest.raises(RuntimeError, match="disagrees"):
        bench.neuromancer_policy(arrays)


def test_quality_floors():
    import dataclasses

    import nldpc

    bench = _module("training_vs_neuromancer")
    good = nldpc.EvaluationResult(
        n_states=10, n_stabilizable=10, steps=50, reach_tol=0.01, ball=0.01, reach_rate=1.0, reach_rate_all=1.0,
        input_violations=0, state_violations=0, input_violations_all=0, state_violations_all=0, decrease_rate=1.0,
        mean_cost=1.0, mean_optimal_cost=1.0, cost_ratio=1.05, median_cost_ratio=1.0)
    assert bench.floors({"|x_i| <= 4": good, "|x_i| <= 2": good}) == (True, "all met")
    bad = dataclasses.replace(good, cost_ratio=1.2, state_violations=1)
    ok, why = bench.floors({"|x_i| <= 4": bad, "|x_i| <= 2": good})
    assert not ok and "cost <= 1.10x" in why and "no violations" in why


@pytest.mark.slow  # a minute or more: `make test-slow`
def test_gym_pendulum(tmp_path):
    text = _run("gym_pendulum.py", "--train", str(tmp_path / "runs"), tmp_path=tmp_path)
    for row in ("nldpc, stabilize.toml", "nldpc, swingup.toml", "clipped LQR", "zero torque", "TD3 (RL Zoo"):
        assert row in text
    assert "| a = 0.1 |" in text.replace("| a = 0.1 | a = 0.25", "| a = 0.1 |")


def test_suite_table_marks_every_missed_floor():
    suite = _module("suite")
    row = {"name": "p", "nx": 2, "nu": 1, "linear": True, "n": 10, "n_ref": 8, "reach": 0.99, "state_viol": 0,
           "input_viol": 2, "decrease": 0.995, "cost": 1.2, "seconds": 10.0, "cpu": 9.0, "horizon": 10,
           "rollout": 30, "n_mpc": 7, "reach_mpc": 1.0, "decrease_mpc": 0.98}
    q_row = {k: v for k, v in row.items() if not k.endswith("_mpc")}
    text = suite.table([row, {**q_row, "name": "q", "linear": False, "reach": 1.0, "input_viol": 0, "cost": 1.02,
                              "ref_notes": "SQP, 10 QPs per step at most", "mpc_horizon": 16}])
    p_line, q_line, _, note = text.splitlines()[2:]
    assert "**99.0 %** (miss)" in p_line and "**2** (miss)" in p_line and "**1.200** (miss)" in p_line
    assert "99.5 %" in p_line  # decrease meets its floor, unmarked
    # A nonlinear problem: the cost against the nonlinear MPC, on the states it stabilizes.
    assert "(miss)" not in q_line and "| 1.020 |" in q_line and "8/10 NMPC" in q_line
    assert note == "* q: nonlinear MPC reference (N = 16): SQP, 10 QPs per step at most"  # the run's own N
    # The states implicit MPC brings to the ball: the policy's reach and decrease on them.
    assert p_line.endswith("| 7/10: 100.0 %, **98.0 %** (miss) |") and q_line.endswith("| (NMPC is the reference) |")
    # A wide region: reach >= 99 % and no violations are its floors; decrease and cost are not.
    wide = suite.table([{**row, "name": "pvtol_wide", "reach": 0.992, "input_viol": 0, "decrease": 0.5,
                         "reach_mpc": 0.985, "decrease_mpc": 0.5}])
    w_line = wide.splitlines()[2]
    assert "| 99.2 % |" in w_line and "| 50.0 % (no floor) |" in w_line and "| 1.200 (no floor) |" in w_line
    assert w_line.endswith("| 7/10: **98.5 %** (miss), 50.0 % (no floor) |") and w_line.count("(miss)") == 1
    assert set(suite.WIDE) <= set(suite.SUITE)
    assert suite.parse_sets(["training.epochs=60", 'policy.base="lqr"', "objective.Q_h=1e2"]) == {
        "training": {"epochs": 60}, "policy": {"base": "lqr"}, "objective": {"Q_h": 100.0}}
    with pytest.raises(SystemExit, match="section.key=value"):
        suite.parse_sets(["epochs=60"])


@pytest.mark.slow
def test_distributed_verify(tmp_path):
    """One process, a process pool and a local Ray cluster on tiny trained runs (no timing asserted)."""
    text = _run("distributed_verify.py", tmp_path=tmp_path)
    for row in ("| 1 process | serial |", "| process pool, 2 workers |", "| Ray local, 2 workers |"):
        assert row in text
    assert "### double_integrator" in text and "### pvtol" in text


def test_verify_family_on_a_tiny_run(tmp_path):
    import nldpc
    from conftest import tiny_config_dict

    cfg = nldpc.config_from_dict(tiny_config_dict(lyapunov={"offset": "tangent", "quadratic_rank": 2},
                                                  training={"epochs": 3, "lyapunov_epochs": 3}))
    nldpc.train_run(cfg, tmp_path / "run", progress=False)
    out = tmp_path / "vf.md"
    proc = subprocess.run([sys.executable, str(BENCH / "verify_family.py"), "--run", str(tmp_path / "run"),
                           "--time-limit", "20", "--out", str(out)], capture_output=True, text=True, timeout=300,
                          cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    text = out.read_text()
    assert text.startswith("## ") and "Command: `" in text and "| icnn, rank 2 |" in text


def _tiny_relative(tmp_path):
    import nldpc
    from conftest import tiny_config_dict

    return nldpc.config_from_dict(tiny_config_dict(objective={"decrease_penalty": "relative", "decrease_ball": 0.01},
                                                   training={"epochs": 3, "lyapunov_epochs": 3}))


def test_v_phase_step_on_a_tiny_run(tmp_path):
    import nldpc

    nldpc.train_run(_tiny_relative(tmp_path), tmp_path / "run", progress=False)
    out = tmp_path / "vps.md"
    proc = subprocess.run([sys.executable, str(BENCH / "v_phase_step.py"), "--run", str(tmp_path / "run"),
                           "--repeat", "2", "--out", str(out)], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    row = [ln for ln in out.read_text().splitlines() if ln.startswith("| ") and "speed-up" not in ln][-1]
    assert float(row.split("|")[-2]) < 1e-5  # same penalty and gradient both ways


def test_time_to_verified_on_a_tiny_config(tmp_path):
    from nldpc.run.config import config_to_toml

    cfg_path = tmp_path / "tiny.toml"
    cfg_path.write_text(config_to_toml(_tiny_relative(tmp_path)))
    out = tmp_path / "ttv.md"
    proc = subprocess.run([sys.executable, str(BENCH / "time_to_verified.py"), "--config", str(cfg_path),
                           "--seeds", "0", "--runs", str(tmp_path / "runs"), "--time-limit", "5", "--samples", "200",
                           "--set", "training.lyapunov_adversarial=8", "--basin", "--out", str(out)],
                           capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    text = out.read_text()
    assert "| 0 |" in text and "Total time: median" in text and "lyapunov_adversarial=8" in text
    assert "with the basin: of the stabilizable set" in text


def _on_tiny_quadratic_run(tmp_path, script: str, *args: str) -> str:
    """Train a tiny run with a quadratic ``V`` (3 + 3 epochs), run ``script --run RUN ARGS --out FILE``; its text."""
    import nldpc
    from conftest import tiny_config_dict

    cfg = nldpc.config_from_dict(tiny_config_dict(lyapunov={"type": "quadratic"},
                                                  training={"epochs": 3, "lyapunov_epochs": 3}))
    nldpc.train_run(cfg, tmp_path / "run", progress=False)
    out = tmp_path / f"{Path(script).stem}.md"
    proc = subprocess.run([sys.executable, str(BENCH / script), "--run", str(tmp_path / "run"), *args,
                           "--out", str(out)], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out.read_text()


def test_ball_closure_on_a_tiny_run(tmp_path):
    text = _on_tiny_quadratic_run(tmp_path, "ball_closure.py", "--time-limit", "10", "--ball", "0.2")
    assert "| V itself (close_with_own_quadratic) | 0.2 |" in text and "| linear piece's Lyapunov P" in text


def test_verify_roa_with_the_basin_on_a_tiny_run(tmp_path):
    import nldpc
    from conftest import tiny_config_dict

    cfg = nldpc.config_from_dict(tiny_config_dict(lyapunov={"type": "quadratic"}))
    nldpc.train_run(cfg, tmp_path / "run", progress=False)
    out = tmp_path / "roa.md"
    proc = subprocess.run([sys.executable, str(BENCH / "verify_roa.py"), "--run", str(tmp_path / "run"),
                           "--time-limit", "20", "--compare-time-limit", "10", "--samples", "300", "--threads", "1",
                           "--basin", "--out", str(out)], capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    text = out.read_text()
    assert "with the basin: of stabilizable" in text and "the basin's ceiling" in text


def test_vertex_bound_on_a_tiny_run(tmp_path):
    text = _on_tiny_quadratic_run(tmp_path, "vertex_bound.py", "--lyapunov", "learned", "dare", "--time-limit", "3",
                                  "--cells", "32", "--width", "0.5", "--ball", "0.2")
    assert "### Cells" in text and "### Search (3 s each)" in text
    assert "| interval |" in text and "| vertex |" in text and "quadratic (LQR / DARE)" in text


def test_level_keys_on_a_tiny_run(tmp_path):
    text = _on_tiny_quadratic_run(tmp_path, "level_keys.py", "--lyapunov", "dare", "--time-limit", "2",
                                  "--rtol", "1e-3")
    rows = [line for line in text.splitlines() if line.startswith("| di_lqr")]
    assert len(rows) == 2 and all("| converged |" in r for r in rows)
    on, off = (int(r.split("|")[8]) for r in rows)
    assert on < off  # the keys settle the cells across the level set that bisection refines
    assert text.count("quadratic (LQR / DARE)") == 2


def test_first_action_paths_agree(tmp_path):
    text = _run("first_action.py", tmp_path=tmp_path)
    rows = [line.split("|") for line in text.splitlines() if line.startswith("| double_integrator")
            or line.startswith("| pvtol ")]
    assert len(rows) == 2
    assert all(float(r[-2]) < 1e-9 for r in rows)  # the same function: loss and gradients to rounding


def test_safety_filter_on_a_tiny_run(tmp_path):
    text = _on_tiny_quadratic_run(tmp_path, "safety_filter.py", "--steps", "2", "--count", "30")
    rows = [line.split(" | ") for line in text.splitlines()
            if line.startswith("| run | seed ") and "filter horizon" not in line]
    assert len(rows) == 2 and rows[0][2] == "none" and rows[1][2] == "2"
    assert rows[0][6].startswith("0 of ")  # no filter: nothing changed
    assert all(int(r[3]) == int(rows[0][3]) for r in rows)  # the same reference states for every horizon
