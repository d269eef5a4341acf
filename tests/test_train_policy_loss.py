"""FalconPolicy keys/shapes, FalconLoss semantics (exact vs. hand-rolled TDFalcon.update), Trainer adapter."""

from __future__ import annotations

import copy

import pytest
import torch
from tensordict import TensorDict

from torchrl_falcon import TDFalcon, TDFalconConfig
from torchrl_falcon.collector import FalconCollector
from torchrl_falcon.envs import MinefieldEnv
from torchrl_falcon.objectives import FalconLoss, FalconStepper
from torchrl_falcon.policy import FalconPolicy


def small_env(**kw) -> MinefieldEnv:
    args = dict(num_envs=3, n_agents=2, grid_size=8, n_mines=3, max_steps=8, seed=0)
    args.update(kw)
    return MinefieldEnv(**args)


def make_policy(env: MinefieldEnv, shared: bool = False, eps: float = 0.3, **cfg) -> FalconPolicy:
    return FalconPolicy.build(env.obs_dim, 5, env.n_agents, TDFalconConfig(**cfg), shared=shared, epsilon=eps, seed=1)


@pytest.mark.parametrize("shared", [False, True])
def test_policy_keys_and_shapes(shared: bool) -> None:
    env = small_env()
    policy = make_policy(env, shared)
    assert policy.falcon.n_networks == (1 if shared else 2)
    assert ("agents", "action") in policy.out_keys and ("agents", "action_value") in policy.out_keys
    td = policy(env.reset())
    assert td["agents", "action"].shape == (3, 2) and td["agents", "action"].dtype == torch.int64
    assert td["agents", "action_value"].shape == (3, 2, 5)
    mask = td["agents", "action_mask"]
    assert bool(mask.gather(-1, td["agents", "action"].unsqueeze(-1)).all())  # never an infeasible action
    env.step(td)  # the env accepts it (masked_action="error" would raise otherwise)


def test_policy_layout_and_q_match_networks() -> None:
    """Independent: agent i is network i; shared: one network sees every agent."""
    env = small_env()
    for shared in (False, True):
        policy = make_policy(env, shared, eps=0.0)
        falcon = policy.falcon
        # give the networks some nodes so Q is not constant
        x = torch.rand(falcon.n_networks, 6, env.obs_dim)
        for s in range(6):
            falcon.update(x[:, s], torch.randint(0, 5, (falcon.n_networks,)), torch.rand(falcon.n_networks),
                          x[:, (s + 1) % 6], torch.zeros(falcon.n_networks, dtype=torch.bool))
        td = policy(env.reset())
        obs = td["agents", "observation"]
        for i in range(2):
            net = 0 if shared else i
            q = falcon.q_values(obs[:, i].unsqueeze(0).expand(falcon.n_networks, -1, -1))[net]
            assert torch.equal(td["agents", "action_value"][:, i], q)


def test_epsilon_setter_validates() -> None:
    policy = make_policy(small_env())
    policy.epsilon = 0.25
    assert policy.epsilon == 0.25 and "_epsilon" in dict(policy.named_buffers())
    with pytest.raises(ValueError, match="epsilon"):
        policy.epsilon = 1.5


def _transitions(env: MinefieldEnv, policy: FalconPolicy, steps: int) -> list:
    col = FalconCollector(env, policy)
    return [col.step() for _ in range(steps)]


@pytest.mark.parametrize("num_envs", [3, 1])  # [3]: the batched path; [1]: one transition per network (_update_one)
@pytest.mark.parametrize("bootstrap", [True, False])
def test_loss_equals_sequential_updates(bootstrap: bool, num_envs: int) -> None:
    """FalconLoss on [B] transitions == TDFalcon.update per env in order, inactive agents skipped."""
    env = small_env(num_envs=num_envs)
    policy = make_policy(env)
    batches = _transitions(env, policy, 12 if num_envs > 1 else 40)
    loss = FalconLoss(policy, bootstrap_on_truncation=bootstrap)
    ref = copy.deepcopy(policy.falcon)
    saw_inactive = saw_trunc = False
    for batch in batches:
        metrics = loss(batch)
        assert not [k for k in metrics.keys() if k.startswith("loss")]  # noqa: SIM118 (TensorDict)
        updates = 0
        for b in range(batch.batch_size[0]):
            t = batch[b]
            active = t["agents", "mask"]
            saw_inactive |= not bool(active.all())
            term = t["next", "agents", "terminated"].reshape(2)
            trunc = t["next", "agents", "truncated"].reshape(2)
            saw_trunc |= bool((trunc & active).any())
            if not bootstrap:
                term = term | trunc
            if not bool(active.any()):
                continue
            out = ref.update(
                t["agents", "observation"], t["agents", "action"], t["next", "agents", "reward"].reshape(2),
                t["next", "agents", "observation"], term, t["next", "agents", "action_mask"], active=active,
            )
            updates += int(out.learn.learned.sum())
        assert int(metrics["num_updates"]) == updates
        assert torch.equal(metrics["num_nodes"], ref.num_nodes.float())
    assert saw_inactive and saw_trunc
    n = int(ref.num_nodes.max())
    assert torch.equal(policy.falcon.art.weight[:, :n], ref.art.weight[:, :n])


def test_loss_rejects_a_per_agent_entry_of_the_wrong_shape() -> None:
    env = small_env(num_envs=1)
    policy = make_policy(env)
    loss = FalconLoss(policy)
    obs = torch.rand(1, 2, env.obs_dim)
    args = dict(obs=obs, action=torch.zeros(1, 2, dtype=torch.long), next_obs=obs, terminated=torch.zeros(1, 2, 1, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"entry at \('agents', 'reward'\) has shape \[1, 3\]"):
        loss.update(reward=torch.zeros(1, 3), **args)
    twin = FalconLoss(copy.deepcopy(policy))
    per_agent = twin.update(reward=torch.ones(1, 2), **args)
    out = loss.update(reward=torch.ones(1, 1), **args)  # a root (team) reward: every agent's
    assert out.learn.learned.tolist() == [True, True] and torch.equal(out.target, per_agent.target)
    assert torch.equal(policy.falcon.art.weight, twin.policy.falcon.art.weight)


def test_loss_shared_network_learns_agents_in_order() -> None:
    env = small_env(num_envs=2)
    policy = make_policy(env, shared=True)
    batch = _transitions(env, policy, 1)[0]
    ref = copy.deepcopy(policy.falcon)
    FalconLoss(policy)(batch)
    for b in range(2):
        for i in range(2):
            t = batch[b]
            ref.update(t["agents", "observation"][i : i + 1], t["agents", "action"][i : i + 1],
                       t["next", "agents", "reward"][i].reshape(1), t["next", "agents", "observation"][i : i + 1],
                       t["next", "agents", "terminated"][i].reshape(1), t["next", "agents", "action_mask"][i : i + 1])
    n = int(ref.num_nodes.max())
    assert torch.equal(policy.falcon.art.weight[:, :n], ref.art.weight[:, :n])


def test_loss_honours_next_action_mask_in_max() -> None:
    """The bootstrap uses max over *feasible* next actions only."""
    # predict_vigilance="action": the node of action 4 does not answer for the other actions
    falcon = TDFalcon(4, 5, TDFalconConfig(td_rule="q_learning", predict_vigilance="action"), n_networks=1, seed=0)
    s_next = torch.tensor([[0.9, 0.1, 0.5, 0.5]])
    # teach Q(s', a=4) = high, everything else stays at initial_q = 0
    falcon.learn_target(s_next, torch.tensor([4]), torch.tensor([0.9]))
    policy = FalconPolicy(falcon, 1)
    s = torch.tensor([[0.1, 0.9, 0.2, 0.7]])

    def batch(mask_last: bool) -> TensorDict:
        mask = torch.ones(1, 1, 5, dtype=torch.bool)
        mask[..., 4] = mask_last
        return TensorDict(
            {
                ("agents", "observation"): s.reshape(1, 1, 4),
                ("agents", "action"): torch.tensor([[0]]),
                ("agents", "mask"): torch.ones(1, 1, dtype=torch.bool),
                ("next", "agents", "observation"): s_next.reshape(1, 1, 4),
                ("next", "agents", "reward"): torch.zeros(1, 1, 1),
                ("next", "agents", "terminated"): torch.zeros(1, 1, 1, dtype=torch.bool),
                ("next", "agents", "action_mask"): mask,
            },
            batch_size=[1],
        )

    loss = FalconLoss(copy.deepcopy(policy))
    loss(batch(True))
    assert float(loss.last_update.target[0, 0]) == pytest.approx(0.5 * 0.95 * 0.9)
    loss = FalconLoss(copy.deepcopy(policy))
    loss(batch(False))
    assert float(loss.last_update.target[0, 0]) == pytest.approx(0.0)


def test_sarsa_needs_next_action_and_collector_provides_it() -> None:
    env = small_env(num_envs=2, n_agents=1)
    policy = make_policy(env, td_rule="bounded_sarsa")
    batch = _transitions(env, policy, 1)[0]
    with pytest.raises(KeyError, match="next_action=True"):
        FalconLoss(policy)(batch)
    col = FalconCollector(env, policy, next_action=True)
    loss = FalconLoss(policy)
    prev = None
    for _ in range(15):
        b = col.step()
        if prev is not None:
            # the action taken now is the one SARSA bootstrapped from (fields not reset)
            cont = ~prev["next", "done"].reshape(-1)
            assert torch.equal(b["agents", "action"][cont], prev["next", "agents", "action"][cont])
        loss(b)
        prev = b


def test_under_torchrl_trainer_without_optimizer() -> None:
    from torchrl.collectors import Collector
    from torchrl.trainers import Trainer

    env = small_env(num_envs=2, n_agents=1)
    policy = make_policy(env)
    collector = Collector(env, policy, frames_per_batch=2, total_frames=60, auto_register_policy_transforms=False)
    seen = []

    class Spy(FalconStepper):
        def step(self, trainer, sub_batch):
            out = super().step(trainer, sub_batch)
            seen.append(out)
            return out

    trainer = Trainer(
        collector=collector, total_frames=60, frame_skip=1, optim_steps_per_batch=1,
        loss_module=FalconLoss(policy), optimizer=None, optimization_stepper=Spy(), progress_bar=False,
        save_trainer_file=None,
    )
    trainer.train()
    assert len(seen) == 30
    assert int(policy.num_nodes[0]) > 0
    assert sum(float(m["nodes_created"]) for m in seen) == int(policy.num_nodes[0])
    assert "num_nodes" not in seen[0] and "td_error_abs" in seen[0]
