"""Stability certificates: the paper's statistical guarantee and a formally verified region of attraction.

* :func:`statistical_certificate` -- Theorem 1 of the paper on fresh i.i.d. initial states,
  with Hoeffding's and the exact Clopper-Pearson lower bounds (:func:`samples_needed` sizes it).
* :func:`verify_region` -- the largest sublevel set ``{V <= c}`` proven (by sound bound
  propagation with branch and bound, never by sampling) to be inside the state constraints,
  to satisfy the input constraints and to have ``V`` decrease along the closed loop outside a
  small box, with the box closed by the local linearization where the loop is piecewise linear
  and by an interval enclosure of the Jacobian near 0 for nonlinear plants;
  :func:`verify_level` proves or refutes one level; with ``basin=True`` also the cells of the state
  box proven to enter that set (:class:`BasinCertificate`, backward reachability by bound propagation).
* :func:`certify_run` -- both for a trained run folder, written to ``certificate.json``.
* :func:`falsify` -- projected gradient ascent for states violating the verifier's conditions
  (sampled: it refutes, never proves); :func:`cegis` / :func:`cegis_run` -- counterexample-guided
  training of ``V`` (``[cegis]`` of a config).
"""

from .ball import BallChoice, suggest_ball
from .basin import BasinCertificate
from .cegis import CegisResult, CegisRound, cegis, cegis_run
from .certify import CertificateReport, certify_run, comparison_matrices
from .falsify import Falsification, falsify
from .local import LocalStability, local_stability
from .networks import UnsupportedModelError, lyapunov_model
from .nonlinear import NonlinearClosedLoopModel, closed_loop_model
from .search import Counterexample, OpenBox
from .statistical import (
    SampleSize,
    StatisticalCertificate,
    clopper_pearson_lower,
    hoeffding_lower,
    samples_needed,
    statistical_certificate,
)
from .verify import RegionCertificate, region_statement, verify_level, verify_region

__all__ = [
    "statistical_certificate", "StatisticalCertificate", "samples_needed", "SampleSize",
    "hoeffding_lower", "clopper_pearson_lower",
    "verify_region", "verify_level", "RegionCertificate", "region_statement", "Counterexample", "OpenBox",
    "BasinCertificate",
    "LocalStability", "local_stability", "BallChoice", "suggest_ball",
    "certify_run", "CertificateReport", "comparison_matrices",
    "falsify", "Falsification", "cegis", "cegis_run", "CegisRound", "CegisResult",
    "UnsupportedModelError", "closed_loop_model", "lyapunov_model", "NonlinearClosedLoopModel",
]
