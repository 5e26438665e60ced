"""NeuroMANCER 1.5.6 on the paper's double-integrator setting; runs in NeuroMANCER's own venv.

Written against NeuroMANCER's public DPC API (``Node``, ``System``, ``variable``,
``PenaltyLoss``, ``Problem``, ``Trainer``; ``blocks.MLP``, ``blocks.InputConvexNN``,
``blocks.PosDef``) with the settings of the paper's Example 1: horizon N = 1, Q_x = 5,
Q_u = 0.5, Q_V = 2, Q_h = 10 (|x_i| <= 10), Q_g = 100 (|u| <= 1), terminal set |x_i| <= 0.1
with weight 1; a 4 x 20 relu policy; an 8 x 40 relu ICNN made positive definite by PosDef;
full-batch AdamW (lr 1e-3) over the given training states, dev states for model selection.

It is started by ``benchmarks/training_vs_neuromancer.py`` (``python neuromancer_di.py
--data IN.npz --out OUT.npz``), which passes the training, dev and held-out states. It times
the imports (torch, then NeuroMANCER) separately from training, and writes to ``OUT.npz``:

* ``import_torch_s``, ``import_neuromancer_s``, ``build_s``, ``train_s`` (wall time of
  ``Trainer.train()``) and ``train_cpu_s`` (its CPU time, ``time.process_time``);
* the trained policy as dense layers ``W0..W4`` (out, in) and ``b0..b4``, plus the policy's
  output ``u_check`` at ``x_check`` so that the importer can verify its copy;
* the closed loop from every held-out state rolled out here (``x_cl``: (m, T+1, 2),
  ``u_cl``: (m, T, 1)) with NeuroMANCER's ``V`` along it (``V_cl``: (m, T+1)).

Nothing here imports nldpc: this file runs where only NeuroMANCER is installed.
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="npz with x_train (m, 2), x_dev (m, 2), x_eval (k, 2)")
    p.add_argument("--out", required=True)
    p.add_argument("--epochs", type=int, default=300)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=50, help="closed-loop steps from the held-out states")
    args = p.parse_args(argv)

    t0 = time.perf_counter()
    import numpy as np
    import torch

    t1 = time.perf_counter()
    from neuromancer import slim
    from neuromancer.constraint import variable
    from neuromancer.dataset import DictDataset
    from neuromancer.loss import PenaltyLoss
    from neuromancer.modules import blocks
    from neuromancer.problem import Problem
    from neuromancer.system import Node, System
    from neuromancer.trainer import Trainer

    t2 = time.perf_counter()
    # NeuroMANCER's (x == 0) ^ 2 compares with a 0-d target, which torch's mse_loss warns about.
    warnings.filterwarnings("ignore", message="Using a target size", category=UserWarning)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    data = np.load(args.data)
    nx, nu, N = 2, 1, 1
    A = torch.tensor([[1.2, 1.0], [0.0, 1.0]])
    B = torch.tensor([[1.0], [0.5]])

    class DoubleIntegrator(torch.nn.Module):
        def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
            return x @ A.T + u @ B.T

    class Flat(torch.nn.Module):
        """Apply V, written for (batch, nx) inputs, to (batch, time, nx) trajectories."""

        def __init__(self, net: torch.nn.Module) -> None:
            super().__init__()
            self.net = net

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.net(x.reshape(-1, x.shape[-1])).reshape(*x.shape[:-1], 1)

    policy_net = blocks.MLP(nx, nu * N, bias=True, linear_map=slim.maps["linear"], nonlin=torch.nn.ReLU,
                            hsizes=[20] * 4)
    icnn = blocks.InputConvexNN(nx, 1, bias=True, linear_map=slim.maps["linear"], nonlin=torch.nn.ReLU,
                                hsizes=[40] * 8)
    lyap_net = blocks.PosDef(icnn)
    policy = Node(policy_net, ["x"], ["u"], name="policy")
    plant = Node(DoubleIntegrator(), ["x", "u"], ["x"], name="plant")
    cl_system = System([policy, plant], nsteps=N)
    lyapunov = Node(Flat(lyap_net), ["x"], ["V"], name="lyapunov")

    x, u, V = variable("x"), variable("u"), variable("V")
    objectives = [5.0 * ((x == 0.0) ^ 2), 0.5 * ((u == 0.0) ^ 2)]
    constraints = [
        2.0 * (V[:, 1:, :] - V[:, :-1, :] <= 0.0),  # Lyapunov decrease along the closed loop
        10.0 * (x <= 10.0), 10.0 * (x >= -10.0),
        100.0 * (u <= 1.0), 100.0 * (u >= -1.0),
        1.0 * (x[:, [-1], :] <= 0.1), 1.0 * (x[:, [-1], :] >= -0.1),
    ]
    problem = Problem([cl_system, lyapunov], PenaltyLoss(objectives, constraints))

    def loader(states: np.ndarray, name: str) -> torch.utils.data.DataLoader:
        ds = DictDataset({"x": torch.as_tensor(states, dtype=torch.float32)[:, None, :]}, name=name)
        return torch.utils.data.DataLoader(ds, batch_size=len(states), collate_fn=ds.collate_fn, shuffle=False)

    train_loader, dev_loader = loader(data["x_train"], "train"), loader(data["x_dev"], "dev")
    optimizer = torch.optim.AdamW(problem.parameters(), lr=1e-3)
    trainer = Trainer(problem, train_loader, dev_loader, optimizer=optimizer, epochs=args.epochs,
                      patience=args.epochs, warmup=args.epochs, epoch_verbose=args.epochs,
                      train_metric="train_loss", dev_metric="dev_loss", eval_metric="dev_loss")
    t3, c3 = time.perf_counter(), time.process_time()
    best = trainer.train()
    t4, c4 = time.perf_counter(), time.process_time()
    problem.load_state_dict(best)

    lins = list(policy_net.linear)
    out = {f"W{i}": lin.linear.weight.detach().double().numpy() for i, lin in enumerate(lins)}
    out.update({f"b{i}": lin.linear.bias.detach().double().numpy() for i, lin in enumerate(lins)})
    x_check = torch.as_tensor(data["x_eval"][:64], dtype=torch.float32)
    with torch.no_grad():
        out["x_check"], out["u_check"] = x_check.double().numpy(), policy_net(x_check).double().numpy()
        xs = [torch.as_tensor(data["x_eval"], dtype=torch.float32)]
        us = []
        for _ in range(args.steps):
            us.append(policy_net(xs[-1]))
            xs.append(xs[-1] @ A.T + us[-1] @ B.T)
        X, U = torch.stack(xs, 1), torch.stack(us, 1)
        out["x_cl"], out["u_cl"] = X.double().numpy(), U.double().numpy()
        out["V_cl"] = lyap_net(X.reshape(-1, nx)).reshape(X.shape[:2]).double().numpy()
    np.savez(args.out, import_torch_s=t1 - t0, import_neuromancer_s=t2 - t1, build_s=t3 - t2, train_s=t4 - t3,
             train_cpu_s=c4 - c3, epochs=args.epochs, threads=torch.get_num_threads(),
             best_dev_loss=float(trainer.best_devloss), **out)
    print(f"neuromancer: import torch {t1 - t0:.1f} s, neuromancer {t2 - t1:.1f} s, train {t4 - t3:.1f} s "
          f"({args.epochs} epochs, {torch.get_num_threads()} thread(s))", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
