"""The three steps in the world simulator (issue 5's end-to-end item), through the same procedure
`cell calibrate-sim` and the benchmarks use: rendered board photos -> camera; the belt driven to the
lines; jogged touches with the paper's "middle" noise -> solve; then the chain against the
simulator's true robot-frame positions over a grid spanning the whole pick window."""
import pytest

from cell.bench.simcalib import chain_error, run_sim_calibration
from cell.sim.scenario import by_name


@pytest.mark.slow
@pytest.mark.parametrize("n_down", [1, 4])
def test_three_steps_in_the_simulator(n_down):
    sc = by_name("paper-clean")
    cal = run_sim_calibration(sc, 3, downstream_touches=n_down, noise="middle")
    err = chain_error(cal.calib, sc)
    print(f"sim end-to-end joint n_down={n_down}: {err}")
    assert err["points"] > 100
    assert err["mean_mm"] <= 0.5 and err["max_mm"] <= 1.0
