"""Re-check chosen mutmut mutants against chosen tests, without a full ``mutmut run`` (issue 20).

Uses the mutants a ``mutmut run`` (or ``--generate``) left in ``mutants/src``: each mutant runs in a
forked child of one warm process (torch imported once), with ``MUTANT_UNDER_TEST`` set, the way
mutmut's own workers do. A mutant is killed when the tests fail. This is how the kills by tests
written after a recorded run are checked (tests/MUTANTS.md)::

    PYTHONPATH=src python benchmarks/mutant_check.py --generate            # mutants/ only (minutes)
    PYTHONPATH=src python benchmarks/mutant_check.py "tests/test_exact_bounds.py -k quad" \\
        nldpc.certificates.bounds.x_quad_diff_upper__mutmut_255 ...       # or @file with names

Run from the repository root, with the ``mutation`` extra installed. A child that runs longer than
``MUTANT_TIMEOUT`` seconds (default 300) is stopped and reported as ``timeout`` (mutmut counts a
timeout as caught, since the unmutated tests finish).
"""

from __future__ import annotations

import contextlib
import os
import shlex
import signal
import sys


def _generate() -> None:
    from mutmut.__main__ import copy_also_copy_files, copy_src_dir, create_mutants, setup_source_paths
    from mutmut.mutation.trampoline import set_mutant_under_test

    set_mutant_under_test("mutant_generation")
    os.makedirs("mutants", exist_ok=True)
    copy_src_dir()
    copy_also_copy_files()
    setup_source_paths()
    print(create_mutants(1))


def _read_names(path: str) -> list[str]:
    with open(path) as f:
        return f.read().split()


def main(argv: list[str]) -> int:
    if argv[:1] == ["--generate"]:
        _generate()
        return 0
    if len(argv) < 2:
        print(__doc__)
        return 2
    sys.path.insert(0, os.path.abspath("mutants/src"))
    os.environ["MUTANT_UNDER_TEST"] = ""
    # Imported once here, not in every child (the trampolines read the mutant at call time).
    import hypothesis  # noqa: F401
    import mpmath  # noqa: F401
    import pytest
    import torch

    with contextlib.suppress(ImportError):  # the binomial-bound tests compare with scipy's beta quantiles
        import scipy.stats  # noqa: F401

    import nldpc  # noqa: F401
    import nldpc.certificates  # noqa: F401

    torch.set_num_threads(1)
    args = shlex.split(argv[0]) + ["-x", "-q", "-p", "no:cacheprovider", "-o", "addopts="]
    names = argv[1:]
    timeout = int(os.environ.get("MUTANT_TIMEOUT", "300"))
    names = [n for arg in names for n in (_read_names(arg[1:]) if arg.startswith("@") else [arg])]
    survived = 0
    for name in names:
        pid = os.fork()
        if pid == 0:
            fd = os.open(os.devnull, os.O_WRONLY)
            os.dup2(fd, 1)
            os.dup2(fd, 2)
            from mutmut.mutation.trampoline import set_mutant_under_test

            set_mutant_under_test(name)
            signal.alarm(timeout)  # a mutant that loops forever (a search that never ends) is a timeout
            os._exit(int(pytest.main(args)))
        _, status = os.waitpid(pid, 0)
        code = os.waitstatus_to_exitcode(status)
        survived += code == 0
        verdict = "timeout " if code == -signal.SIGALRM else "killed  " if code != 0 else "SURVIVED "
        print(verdict + name, flush=True)
    return 1 if survived else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
