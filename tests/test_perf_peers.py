"""`bench perf --peers` measures exactly the configurations it names: whole reference iterations and
whole rollouts at equal env steps, whatever budget the peers run under (their `smoke` budget's 1,536 env
steps once cut both short, so both lines timed something else)."""

import pytest

from bench import numerics
from bench.config import BUDGETS
from bench.perf_peers import HOPPER_ACT_STEPS, dppo_reference_iteration, sb3_vs_gaussian_ppo

SMALL_DPPO = (("n_envs", "8"), ("n_steps", "64"), ("batch_size", "1024"), ("update_epochs", "1"),
              ("ft_denoising_steps", "2"), ("policy.denoiser_dims", "32,32"), ("policy.denoising_steps", "4"))


@pytest.mark.slow
def test_dppo_peer_runs_one_whole_iteration_of_its_shape():
    planned = 8 * 64 * HOPPER_ACT_STEPS
    assert planned > BUDGETS["smoke"].env_steps  # the budget it runs under would have cut it
    r = dppo_reference_iteration(log=lambda s: None, shape=SMALL_DPPO)["fp32"]
    assert r["chunk_steps"] * r["act_steps"] == planned  # n_envs x n_steps x act_steps, as the reference counts
    assert 0 < r["env_steps"] <= planned  # an episode that ends inside a chunk executes fewer


@pytest.mark.slow
def test_sb3_peer_times_whole_rollouts_of_both_at_equal_env_steps():
    n_steps = 2048  # SB3's rollout, longer than the smoke budget's 1,536 env steps
    r = sb3_vs_gaussian_ppo(rollouts=1, n_steps=n_steps, log=lambda s: None)
    assert r["ours_env_steps"] == r["sb3_env_steps"] == n_steps
    assert r["ours_env_steps_per_s"] > 0 and r["sb3_env_steps_per_s"] > 0


def test_machine_line_names_the_cpu_cores_threads_and_kernels():
    line = numerics.machine_line(1)
    assert line.startswith("machine: ") and " cores, 1 torch thread(s) per job" in line and "kernels " in line
