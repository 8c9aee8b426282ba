"""The numbers the paper publishes, in one place: what our results are compared with.

Every published figure the library quotes beside its own results lives here (Tables III and IV,
the size of the initial mesh set), so a report, the identification objective and the docs all
compare against the same values. Degrees as in the paper.
"""

from __future__ import annotations

from typing import NamedTuple


class Table3Row(NamedTuple):
    """One row of Table III: a policy on N(mean_deg, sigma_deg^2) and its steps to failure."""

    controller: str
    """``"1"``, ``"2"`` or ``"random"`` (each step's controller 1 or 2 with probability 1/2)."""
    mean_deg: float
    sigma_deg: float
    simulation: tuple[float, float]
    """Full-model Monte Carlo: (mean, standard deviation) of the steps to failure."""
    estimation1: tuple[float, float]
    """Monte Carlo on the Markov chain: (mean, standard deviation)."""
    estimation2: float
    """1 / (1 - lambda_2) of the chain (eq. 24)."""


TABLE_III = (
    Table3Row("1", 0.0, 3.0, (20.9, 20.5), (21.4, 20.9), 21.5),
    Table3Row("1", 0.0, 2.0, (140.0, 141.8), (141.7, 139.6), 139.2),
    Table3Row("2", 0.0, 1.5, (515.1, 509.0), (471.0, 461.1), 468.4),
    Table3Row("2", 1.0, 3.0, (15.1, 14.5), (15.5, 15.0), 15.4),
    Table3Row("random", -1.0, 2.0, (5.1, 3.9), (5.0, 4.0), 4.6),
)
"""Table III of the paper, in its order."""

TABLE_IV = {
    "zeta_1": (9.857e5, (-2.107, -0.002), 2.105),
    "zeta_2": (9.548e4, (0.657, 1.939), 1.282),
    "zeta_o_mu": (5.118e13, (-2.107, 1.960), 4.067),
    "zeta_o(0)": (5.118e13, (-2.106, 1.945), 4.051),
}
"""Table IV: policy -> (peak MFPT, safe mean range (low, high) [deg], range width [deg])."""

INITIAL_SET_SIZE = 65
"""|P_i|: the number of initial mesh states the paper reports (Section IV)."""
