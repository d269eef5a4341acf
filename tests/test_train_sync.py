"""Weight sync of a growing FALCON to multi-process collector workers (preallocated capacity).

The learner (this process) learns on every batch and calls ``update_policy_weights_()``;
the next batch's ``("agents", "action_value")``, computed by the workers, must equal the
learner's own Q on the same observations: the workers act with the latest nodes.
"""

from __future__ import annotations

import functools

import pytest
import torch

from torchrl_falcon import TDFalconConfig
from torchrl_falcon.envs import MinefieldEnv
from torchrl_falcon.objectives import FalconLoss
from torchrl_falcon.policy import FalconPolicy

ENV = dict(num_envs=1, n_agents=1, grid_size=8, n_mines=3, max_steps=8)
CAPACITY = 64
FALCON = TDFalconConfig(initial_capacity=CAPACITY, max_nodes=CAPACITY, capacity_policy="freeze")


def make_policy() -> FalconPolicy:
    # module level: picklable for the spawned workers
    return FalconPolicy.build(MinefieldEnv(**ENV).obs_dim, 5, 1, FALCON, seed=0, epsilon=0.5)


def test_fixed_shape_check() -> None:
    make_policy().check_fixed_shape()
    grows = FalconPolicy.build(MinefieldEnv(**ENV).obs_dim, 5, 1, TDFalconConfig(initial_capacity=4), seed=0)
    with pytest.raises(ValueError, match=r"initial_capacity = falcon\.max_nodes"):
        grows.check_fixed_shape()


def test_load_keeps_preallocated_capacity() -> None:
    src = make_policy()
    src.falcon.art.insert_nodes([torch.rand(1, 3, src.falcon.state_dim), torch.eye(5)[:3].unsqueeze(0), torch.rand(1, 3, 2)])
    dst = make_policy()
    dst.load_state_dict(src.state_dict())  # FusionART saves only the 3 committed rows
    assert dst.falcon.art.capacity == CAPACITY and int(dst.num_nodes[0]) == 3
    dst.check_fixed_shape()


def test_multisync_collector_workers_follow_the_learner() -> None:
    from torchrl.collectors import MultiSyncCollector
    from torchrl.weight_update import SharedMemWeightSyncScheme

    torch.set_num_threads(1)
    policy = make_policy()
    policy.check_fixed_shape()
    loss = FalconLoss(policy)
    envs = [functools.partial(MinefieldEnv, seed=s, **ENV) for s in (1, 2)]
    collector = MultiSyncCollector(
        envs,
        policy,  # the learner's copy: weights are read from it
        policy_factory=make_policy,  # each worker builds its own and receives the weights
        frames_per_batch=2,
        total_frames=2 * 15,
        auto_register_policy_transforms=False,
        weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)},
    )
    grew = matched = 0
    try:
        for batch in collector:
            obs = batch["agents", "observation"]
            q_learner = policy.falcon.q_values(obs.reshape(1, -1, obs.shape[-1])).reshape(batch["agents", "action_value"].shape)
            assert torch.equal(batch["agents", "action_value"], q_learner)
            matched += 1
            before = int(policy.num_nodes[0])
            loss(batch)
            grew += int(policy.num_nodes[0]) > before
            collector.update_policy_weights_()
    finally:
        collector.shutdown()
    assert matched == 15
    assert grew >= 2  # the node count changed several times while the workers kept up
    assert policy.falcon.art.capacity == CAPACITY
