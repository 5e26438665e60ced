"""Re-apply the reviewer's 12 surviving mutations one at a time and check that a test kills each.

For every mutation: the source file is edited in place (a single exact text replacement), the
killing test(s) run and must FAIL, the file is restored byte for byte, and the same tests must
PASS again. Run from the repository root::

    PYTHONPATH=src python benchmarks/mutants.py            # all 12 (about 2 minutes, 1 core)
    PYTHONPATH=src python benchmarks/mutants.py 3 11       # just those (numbers as in tests/MUTANTS.md)

Exits non-zero if a mutation survives or a test fails on the unmutated source. The original
file content is written back in a ``finally`` block, so an interrupted run leaves no mutant
behind (check ``git status`` anyway).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
C = "src/nldpc/certificates/"
X = "tests/test_exact_oracles.py::"
L = "tests/test_mutants_loss.py::"
V = "tests/test_mutants_verifier.py::"

# (where, file, text, replacement, killing tests)
MUTANTS = [
    ("bounds.concretize: outward rounding removed", C + "bounds.py",
     "hi = up(U[:, -1] + su + e)\n        lo = down(L[:, -1] - sl - e)",
     "hi = U[:, -1] + su\n        lo = L[:, -1] - sl",
     [X + "test_concretize_encloses_the_exact_range"]),
    ("networks.ICNNModel: radius of softplus(U) = 0", C + "networks.py",
     "Us.append((U, up(8 * ROUND * U)))", "Us.append((U, torch.zeros_like(U)))",
     [X + "test_icnn_softplus_enclosure_contains_the_exact_weights"]),
    ("networks.closed_loop_model: default plant_rtol = 0", C + "networks.py",
     "plant_rtol = float(torch.finfo(A32.dtype).eps)", "plant_rtol = 0.0",
     [X + "test_closed_loop_radius_covers_the_decimal_plant",
      X + "test_closed_loop_step_encloses_the_exact_decimal_map"]),
    ("verify._input_mode: any saturation counts as an input proof", C + "verify.py",
     "if box is not None and bool((box[0] >= ulo).all() and (box[1] <= uhi).all()):", "if box is not None:",
     [V + "test_saturation_wider_than_the_input_box_is_not_an_input_proof"]),
    ("local._robust_decrease: radius of the matrix enclosure ignored", C + "local.py",
     "e = float(torch.linalg.norm(Mr))", "e = 0.0",
     [X + "test_robust_decrease_holds_for_every_matrix_in_the_enclosure"]),
    ("relax.TanhSaturation.enclose: error term = 0", C + "relax.py",
     "err = 16 * ROUND * (f.abs() + z.abs())", "err = 0 * ROUND * (f.abs() + z.abs())",
     [X + "test_tanh_enclosure_at_rounding_witnesses", X + "test_tanh_enclosure_contains_the_exact_value"]),
    ("statistical: decrease test >= changed to > (ties count as decrease)", C + "statistical.py",
     '"decrease": ((Vk[:, 1:] >= Vk[:, :-1])', '"decrease": ((Vk[:, 1:] > Vk[:, :-1])',
     [V + "test_statistical_certificate_counts_ties_as_not_decreasing"]),
    ("loss: (1 - rate) changed to (1 + rate)", "src/nldpc/training/loss.py",
     "(1.0 - problem.decrease_rate)", "(1.0 + problem.decrease_rate)",
     [L + "test_loss_absolute_penalty_matches_the_formulas", L + "test_decrease_penalty_function_by_hand"]),
    ("loss: relative-penalty ball mask inverted", "src/nldpc/training/loss.py",
     "outside = x_now.norm(dim=-1) >= problem.decrease_ball", "outside = x_now.norm(dim=-1) < problem.decrease_ball",
     [L + "test_loss_relative_penalty_matches_the_formulas", L + "test_decrease_penalty_function_by_hand"]),
    ("loss: objective normalised by m instead of m T", "src/nldpc/training/loss.py",
     "objective = stage.sum() / (m * T)", "objective = stage.sum() / m",
     [L + "test_loss_objective_is_normalised_by_m_times_T"]),
    ("config: decrease_rate = 1 accepted", "src/nldpc/run/config.py",
     '"objective.decrease_rate": (lambda v: 0 <= v < 1,', '"objective.decrease_rate": (lambda v: 0 <= v <= 1,',
     [L + "test_config_refuses_decrease_rate_one_at_the_field"]),
    ("experiment.training_problem: training_margin ignored", "src/nldpc/run/experiment.py",
     "return dataclasses.replace(problem, state_set=Box(lo, hi))", "return problem",
     [L + "test_training_problem_shrinks_every_finite_side_by_the_margin", L + "test_training_sees_the_shrunk_box"]),
]


def _pytest(tests: list[str]) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT / "src"))
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *tests]
    return subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)


def _summary(r: subprocess.CompletedProcess) -> str:
    lines = r.stdout.strip().splitlines()
    keep = [ln for ln in lines if ln.startswith(("FAILED", "ERROR")) or " passed" in ln or " failed" in ln]
    return "; ".join(keep) if keep else (lines[-1] if lines else r.stderr.strip()[-200:])


def main(argv: list[str]) -> int:
    pick = {int(a) for a in argv} or set(range(1, len(MUTANTS) + 1))
    bad = 0
    for i, (where, file, old, new, tests) in enumerate(MUTANTS, 1):
        if i not in pick:
            continue
        path = ROOT / file
        original = path.read_text()
        if original.count(old) != 1:
            print(f"[{i}] {where}: the text to mutate is not found exactly once in {file}; update this table")
            bad += 1
            continue
        try:
            path.write_text(original.replace(old, new))
            mutated = _pytest(tests)
        finally:
            path.write_text(original)
        clean = _pytest(tests)
        killed = mutated.returncode == 1 and clean.returncode == 0
        bad += not killed
        print(f"[{i}] {where}: {'KILLED' if killed else 'SURVIVED or BROKEN'}\n"
              f"     mutant:   {_summary(mutated)}\n     original: {_summary(clean)}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
