"""Value iteration and the MFPT machinery reproduce, bit for bit, the outputs recorded before the
issue-13 refactor (tests/markov_reference.py, tests/data/markov_reference.json).

The parallel kernels' reductions are deterministic for a given thread count; the reference was
recorded with NUMBA_NUM_THREADS=2 (tests/conftest.py's default)."""

import json

import pytest

import markov_reference as ref


def _compare(part: str):
    want = json.loads(ref.REFERENCE.read_text())[part]
    got = json.loads(json.dumps(ref.compute((part,))[part]))     # same JSON normalisation
    bad = sorted(k for k in want if got.get(k) != want[k])
    assert not bad, f"{part}: outputs differ from the recorded reference in {bad}"
    assert set(got) == set(want)


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore:quasi-stationary power iteration did not converge")
def test_paper_map_reference_bit_for_bit():
    """policies.value_iteration (65 means and variants), optimal_policies, mfpt_over_means (block and
    mean by mean), mfpt_exact and passage_times on the default mesh's snapped T_d."""
    _compare("paper")


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore:quasi-stationary power iteration did not converge")
def test_paper_map_slowly_mixing_chains_bit_for_bit():
    """mfpt_over_means of the fixed controllers (thousands of sweeps) and mean by mean."""
    _compare("paper_slow")


@pytest.mark.slow
def test_kernel_map_reference_bit_for_bit():
    """transitions.value_iteration_map, optimal_on_map, suggested_on_map (65 means), mfpt_on_map,
    passage_time_from and survival_curve on the default mesh's kernel:0.5 map; the default policy
    table is the optimal policy of mean 0 on it."""
    _compare("kernel")
