"""``nldpc init``: a problem-only config completed with the default recipe, every value commented.

::

    nldpc init problem.toml --out full.toml

reads a config that gives the problem (plant, constraint boxes, ``Q_x``, ``Q_u``, region), derives
the training knobs it leaves out (:mod:`nldpc.run.recipe`) and writes the completed config: each
line says whether the value was given, derived (and from what), or is the library's constant.
Building the plant runs the plant file the config names, as ``nldpc train`` does.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

HELP = "complete a problem-only config with the derived defaults (commented)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", help="TOML config giving the problem")
    p.add_argument("--out", default=None, help="write the completed config here (default: print it)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out file")


def completed_text(cfg) -> str:
    """The completed config of ``cfg`` as commented TOML."""
    from ..run.config import config_to_toml
    from ..run.recipe import derive, derive_config

    d = derive(cfg)
    full = derive_config(cfg)
    given = cfg.given or frozenset()
    head = [
        f"# Completed by `nldpc init` from the problem of {cfg.name!r} with the default recipe",
        "# (nldpc.run.recipe). Edit any value: a value given here is used as it is.",
        f"# LQR of the linearization: spectral radius rho = {d.rho:.4g}, time constant tau = {d.tau:.3g} steps;",
        f"# ||A + B K||_2 = {d.closed_loop_gain:.3g}; saturation ratio kappa = {d.kappa:.3g}, settling "
        f"t_s = {d.settle:.3g} steps; cost scale",
        f"# c0 = {d.cost_scale:.4g}; smallest half-widths of the boxes s_x = {d.state_scale:.4g}, "
        f"s_u = {d.input_scale:.4g}.",
    ]
    out, section = list(head), ""
    for line in config_to_toml(full).splitlines():
        if line.startswith("["):
            section = line.strip("[]")
            out.append(line)
            continue
        key = line.split(" = ", 1)[0].strip() if " = " in line else ""
        name = f"{section}.{key}" if section else key
        if not key or name in given or section == "plant" or key in ("name", "seed", "recipe"):
            out.append(line)
        elif name in d.values:
            out.append(f"{line}  # derived")
        else:
            out.append(f"{line}  # library default")
    return "\n".join(out) + "\n"


def run(args: argparse.Namespace) -> int:
    from ..run.config import ConfigError, load_config

    cfg = load_config(args.config)
    if cfg.recipe != "derived":
        raise ConfigError(f"{args.config}: recipe = {cfg.recipe!r}; nldpc init completes configs with "
                          "recipe = 'derived' (the default): remove the recipe line")
    text = completed_text(cfg)
    if args.out is None:
        sys.stdout.write(text)
        return 0
    out = Path(args.out)
    if out.exists() and not args.overwrite:
        raise ConfigError(f"--out {out}: exists; give --overwrite to replace it")
    out.write_text(text)
    print(f"wrote {out}")
    return 0
