"""Compile the numba kernels ahead of use: ``python -m torchrl_falcon.warmup``.

numba compiles a kernel the first time it is called with a new set of argument types, and
caches the machine code (:mod:`torchrl_falcon.numba_cache`). That first compile takes 30 s to a
few minutes, which a first training run or test run would otherwise spend sitting at 0%. This
module makes the calls that compile every kernel the package ships, for both float dtypes, so
that the set-up step (``make``'s venv target runs it) pays the compile once and every later
process loads the cache. The calls are tiny: the work is the compile. Without numba it says so
and does nothing; the torch path needs no compile.
"""

from __future__ import annotations

import sys
import time

import torch

__all__ = ["compile_kernels"]

_D, _A = 6, 4


def _falcon_kernels(dtype: torch.dtype) -> None:
    """Every entry point of the FALCON kernels (act, update, the fused call, the batched Q
    values, the sequence update, the cycle) at ``dtype``, Q-learning and SARSA rules."""
    from torchrl_falcon import TDFalcon, TDFalconConfig

    gen = torch.Generator().manual_seed(0)
    for rule in ("bounded_q", "bounded_sarsa"):
        net = TDFalcon(_D, _A, TDFalconConfig(backend="numba", td_rule=rule), n_networks=2, seed=0, dtype=dtype)
        sarsa = net.rule.needs_next_action
        s, s2 = (torch.rand(2, _D, generator=gen, dtype=dtype) for _ in range(2))
        mask = torch.ones(2, _A, dtype=torch.bool)
        action, q = net.act(s, 0.1, mask)
        extra = {"next_action": action.reshape(2)} if sarsa else {"next_action_mask": mask}
        net.update(s, action.reshape(2), torch.ones(2, dtype=dtype), s2, torch.zeros(2, dtype=torch.bool), q_values=q, **extra)
        net.q_values(torch.rand(2, 8, _D, generator=gen, dtype=dtype))
        net.update_sequence(torch.rand(2, 3, _D, generator=gen, dtype=dtype), torch.zeros(2, 3, dtype=torch.long),
                            torch.ones(2, 3, dtype=dtype), torch.rand(2, 3, _D, generator=gen, dtype=dtype),
                            torch.zeros(2, 3, dtype=torch.bool), **({"next_action": torch.zeros(2, 3, dtype=torch.long)}
                                                                    if sarsa else {}))
        if not sarsa:
            net.update_and_act(s, action.reshape(2), torch.ones(2, dtype=dtype), s2, torch.zeros(2, dtype=torch.bool),
                               q_values=q, epsilon=0.1)
        with net.cycle(0.1, action_mask=True, active=True) as cycle:
            cycle.obs[:] = s
            cycle.begin()
            cycle.obs[:] = s2
            cycle.step()
            cycle.learn()


def _minefield_kernels() -> None:
    """The minefield's numba dynamics: both tasks, both move orders, one agent and a team."""
    from torchrl_falcon.envs import MinefieldEnv, masked_random_action

    for task in ("navigation", "pursuit"):
        for move_order in ("simultaneous", "sequential"):
            for n_agents in (1, 2):
                env = MinefieldEnv(num_envs=2, n_agents=n_agents, grid_size=8, n_mines=3, max_steps=6, task=task,
                                   move_order=move_order, backend="numba", seed=0)
                td = env.reset()
                for _ in range(8):
                    td["agents", "action"] = masked_random_action(td["agents", "action_mask"])
                    td = env.step_and_maybe_reset(td)[1]


def compile_kernels(say: bool = True) -> bool:
    """Compile (or load from the cache) every numba kernel; False if numba is not importable."""
    from torchrl_falcon import kernels

    if not kernels.NUMBA_AVAILABLE:
        if say:
            print(f"torchrl_falcon: numba is not importable ({kernels.NUMBA_IMPORT_ERROR}); the torch path needs no compile",
                  file=sys.stderr)
        return False
    start = time.perf_counter()
    for dtype in (torch.float32, torch.float64):
        _falcon_kernels(dtype)
    _minefield_kernels()
    if say:
        from torchrl_falcon.numba_cache import cache_dir

        print(f"torchrl_falcon: numba kernels ready in {time.perf_counter() - start:.0f} s (cache: {cache_dir()})",
              file=sys.stderr)
    return True


if __name__ == "__main__":
    compile_kernels()
