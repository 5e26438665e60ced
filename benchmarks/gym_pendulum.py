"""Gymnasium's own Pendulum-v1, controlled by nldpc policies trained on its dynamics written as a plant.

The plant (``examples/gym_pendulum/pendulum.py``) is gymnasium's ``step`` written in torch; the
configs are ``examples/gym_pendulum/stabilize.toml`` (a local stabilizer with a Lyapunov function,
trained near upright) and ``swingup.toml`` (the swing-up attempt from anywhere). Everything below
is measured in ``gymnasium.make("Pendulum-v1")`` itself, whose observation ``(cos, sin, theta_dot)``
each controller converts to its state (``nldpc.integrations.gym_env.PolicyController``):

(a) near upright: ``reset(options={"x_init": a, "y_init": 1})`` draws ``theta ~ U(-a, a)``,
    ``theta_dot ~ U(-1, 1)``; an episode (200 steps, 10 s) *stays up* when ``|theta|`` never reaches
    ``pi / 2`` and ends below 0.1 rad.
(b) the environment's own random resets (``theta ~ U(-pi, pi)``, ``theta_dot ~ U(-1, 1)``): the mean
    return of 100 episodes (seed 0 at the first reset), beside the published results of RL agents.

References: the clipped LQR law of the same cost on the linearization at upright, and zero torque.

Run (from the repository root; trains both configs, about 2 + 4 min with one thread)::

    PYTHONPATH=src .venv/bin/python benchmarks/gym_pendulum.py --train runs/gym_pendulum \\
        --out benchmarks/results/gym_pendulum.md

``--stabilize RUN --swingup RUN`` evaluates existing run folders instead; ``--tiny`` trains one epoch
each and runs 2 episodes (smoke test).
"""

from __future__ import annotations

import argparse
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _bench  # noqa: E402

EXAMPLE = _bench.ROOT / "examples" / "gym_pendulum"
STARTS = (0.1, 0.25, 0.5, 1.0)
# DLR-RM/rl-baselines3-zoo, benchmark.md (commit 0088472b): deterministic policy of one trained agent,
# 150000 evaluation steps = 750 episodes; (algorithm, mean, std, training steps).
PUBLISHED = [("TQC", -151.340, 87.893, "20k"), ("TD3", -151.855, 90.227, "20k"), ("DDPG", -152.099, 94.282, "20k"),
             ("SAC", -156.995, 88.714, "20k"), ("A2C", -162.965, 103.210, "1M"), ("PPO", -172.225, 104.159, "100k"),
             ("TRPO", -174.631, 127.577, "100k"), ("ARS", -212.540, 160.444, "2M")]


def angle_state(obs: np.ndarray) -> np.ndarray:
    """``(cos, sin, theta_dot)`` -> ``(theta, theta_dot)``, theta wrapped into (-pi, pi]."""
    return np.stack([np.arctan2(obs[:, 1], obs[:, 0]), obs[:, 2]], axis=1)


def cos_sin_state(obs: np.ndarray) -> np.ndarray:
    """``(cos, sin, theta_dot)`` -> ``(cos - 1, sin, theta_dot)``, the swing-up plant's state."""
    return np.stack([obs[:, 0] - 1.0, obs[:, 1], obs[:, 2]], axis=1)


def episodes(act, n: int, *, seed: int, options: dict | None = None) -> dict[str, np.ndarray]:
    """``n`` episodes at once in gymnasium's vector env (seeds ``seed .. seed + n - 1``), ``act`` on the batch.

    Returns the return, the largest ``|theta|`` and the final ``|theta|`` of each episode.
    """
    import gymnasium

    envs = gymnasium.make_vec("Pendulum-v1", num_envs=n, vectorization_mode="sync")
    obs, _ = envs.reset(seed=seed, options=options)
    ret, worst = np.zeros(n), np.zeros(n)
    while True:  # Pendulum-v1 never terminates; TimeLimit truncates every episode at step 200
        obs, r, term, trunc, _ = envs.step(act(obs))
        th = np.abs(np.arctan2(obs[:, 1], obs[:, 0]))
        ret, worst = ret + r, np.maximum(worst, th)
        if term.any() or trunc.any():
            break
    envs.close()
    if term.any() or not trunc.all():
        raise RuntimeError("Pendulum-v1 episodes should all end by truncation at the same step")
    return {"return": ret, "worst": worst, "final": th}


def lqr_controller():
    """``u = clip(K x)``, K the LQR gain (nldpc's sign: ``u = K x``) of gymnasium's cost, linearized at upright."""
    import nldpc

    sys.path.insert(0, str(EXAMPLE))
    from pendulum import make_plant

    A, B = make_plant().linearization()
    K, _ = nldpc.lqr_gain(A, B, np.diag([1.0, 0.1]), 1e-3 * np.eye(1))
    policy = nldpc.MLPPolicy(2, 1, 1, layers=0, width=1, bias=False).double().eval()
    with torch.no_grad():
        policy.net[0].weight.copy_(torch.as_tensor(K))
    return policy, K


def train(out: Path, tiny: bool) -> tuple[Path, Path]:
    runs = []
    for name in ("stabilize", "swingup"):
        run_dir = out / name
        cmd = [sys.executable, "-m", "nldpc.cli", "--threads", "1", "train", str(EXAMPLE / f"{name}.toml"),
               "--out", str(run_dir), "--overwrite"] + (["--epochs", "1"] if tiny else [])
        subprocess.run(cmd, check=True, cwd=_bench.ROOT, stdout=subprocess.DEVNULL)
        runs.append(run_dir)
    return runs[0], runs[1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--train", type=Path, help="train both configs into this folder first")
    ap.add_argument("--stabilize", type=Path, help="run folder of examples/gym_pendulum/stabilize.toml")
    ap.add_argument("--swingup", type=Path, help="run folder of examples/gym_pendulum/swingup.toml")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--tiny", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    import gymnasium

    import nldpc
    from nldpc.integrations.gym_env import PolicyController

    n = 2 if args.tiny else args.episodes
    if args.train:
        args.stabilize, args.swingup = train(args.train, args.tiny)
    if args.stabilize is None or args.swingup is None:
        ap.error("give --train DIR, or both --stabilize RUN and --swingup RUN")
    space = gymnasium.make("Pendulum-v1").action_space
    lqr, K = lqr_controller()
    controllers = {
        "nldpc, stabilize.toml (local, with V)": PolicyController(
            nldpc.load(args.stabilize, trust_code=True), action_space=space, to_state=angle_state),
        "nldpc, swingup.toml (from anywhere, no V)": PolicyController(
            nldpc.load(args.swingup, trust_code=True), action_space=space, to_state=cos_sin_state),
        f"clipped LQR, K = [{K[0, 0]:.2f}, {K[0, 1]:.2f}]": PolicyController(
            lqr, action_space=space, to_state=angle_state),
        "zero torque": lambda obs: np.zeros((len(obs), 1), dtype=np.float32),
    }
    near_rows, random_rows = [], []
    for label, act in controllers.items():
        row = [label]
        for a in STARTS:
            r = episodes(act, n, seed=0, options={"x_init": a, "y_init": 1.0})
            up = (r["worst"] < math.pi / 2) & (r["final"] < 0.1)
            row.append(f"{100 * up.mean():.0f} % / {100 * (r['final'] < 0.1).mean():.0f} % ({r['return'].mean():.1f})")
        near_rows.append(row)
        r = episodes(act, n, seed=0)
        random_rows.append([label, f"{r['return'].mean():.1f} ± {r['return'].std():.1f}",
                            f"{100 * (r['final'] < 0.1).mean():.0f} %", f"{n} episodes, seeds 0-{n - 1}", "this run"])
    for algo, mean, std, steps in PUBLISHED:
        random_rows.append([f"{algo} (RL Zoo, {steps} training steps)", f"{mean:.1f} ± {std:.1f}", "not reported",
                            "750 episodes", "DLR-RM/rl-baselines3-zoo `benchmark.md`"])
    text = _bench.header(
        "Gymnasium Pendulum-v1: nldpc policies in the environment itself", argv,
        extra_versions=("gymnasium",),
        notes=("Plant `examples/gym_pendulum/pendulum.py` (gymnasium's step in torch), configs "
               "`examples/gym_pendulum/stabilize.toml` and `swingup.toml`, one thread; every number is from "
               "`gymnasium.make(\"Pendulum-v1\")`, 200 steps per episode."))
    text += ("\n### (a) Started near upright: share of episodes that stay up / end up (mean return)\n\n"
             "`reset(options={\"x_init\": a, \"y_init\": 1.0})`: theta ~ U(-a, a), theta_dot ~ U(-1, 1). Stays up: "
             "|theta| < pi/2 throughout and < 0.1 rad at the end; ends up: < 0.1 rad at the end (it may have "
             f"fallen and come back). {n} episodes per cell, seeds 0-{n - 1}.\n\n")
    text += _bench.table(["controller"] + [f"a = {a}" for a in STARTS], near_rows)
    text += ("\n### (b) The environment's own random resets (theta ~ U(-pi, pi)): mean return\n\n"
             "Published rows: one trained agent each, deterministic policy, as listed in rl-baselines3-zoo's "
             "`benchmark.md` (they state it is not a quantitative benchmark: one run per algorithm).\n\n")
    text += _bench.table(["controller", "mean ± std return", "upright at the end", "episodes", "source"],
                         random_rows)
    _bench.write(args.out, text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
