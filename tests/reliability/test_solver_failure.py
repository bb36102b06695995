"""A solver failure's final message names the step and time, with retry on too
(issue 24 item 8)."""

import pytest

from torchsph.cli import main

# a Poisson solve that cannot converge in 2 Jacobi-PCG iterations, raising, no fallback
FAILING = [
    "scene.dx=0.05",
    "scene.t_end=0.05",
    "scheme=isph",
    "solver.preconditioner=jacobi",
    "solver.raise_on_fail=true",
    "solver.maxiter=2",
    "solver.fallback=none",
    "runtime.threads=1",
    "output.progress=false",
]


@pytest.mark.parametrize("policy", ["stop", "retry"])
def test_solver_failure_names_step_and_time(tmp_path, capsys, policy):
    args = [*FAILING, f"runtime.on_failure={policy}", "runtime.max_retries=1"]
    rc = main([*args, f"hydra.run.dir={tmp_path}"])
    err = capsys.readouterr().err
    assert "torchsph: warning: scene dam_break: lengths snapped" in err, err  # one line each
    assert rc == 3, err
    final = err[err.index("simulation failed:") :]
    assert "step 1, t = 0 s" in final and "not converged" in final, final
    if policy == "retry":
        assert "still failing after 1 retries" in final, final
    assert (tmp_path / "checkpoint.failed.pt").exists()
