"""The ``propagation`` options (value_propagation.py) against hand-computed Q values on tiny chains, plus resume."""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from torchrl_falcon.config import ConfigError
from torchrl_falcon.objectives import FalconLoss
from torchrl_falcon.policy import FalconPolicy
from torchrl_falcon.presets import falcon_preset
from torchrl_falcon.train_config import PropagationConfig
from torchrl_falcon.trainer import TIMING_COLUMNS, FalconTrainer, load_train_config
from torchrl_falcon.value_propagation import ValuePropagation

S = torch.eye(4)  # one-hot states s0..s3 (tabular preset: one Q-table entry per (state, action))
A = 2


def make(td_alpha: float = 1.0, discount: float = 0.9, **prop) -> tuple[ValuePropagation, FalconPolicy]:
    cfg = falcon_preset("tabular", td_alpha=td_alpha, discount=discount, **prop.pop("falcon", {}))
    policy = FalconPolicy.build(4, A, 1, cfg, seed=0)
    return ValuePropagation(FalconLoss(policy), PropagationConfig(**prop), seed=0), policy


def step(s: int, s_next: int, reward: float, terminated: bool) -> TensorDict:
    """One env step of one field, one agent, action 0, as FalconCollector writes it."""
    b = torch.Size([1])
    return TensorDict(
        {
            "agents": TensorDict(
                {"observation": S[s].view(1, 1, 4), "action": torch.zeros(1, 1, dtype=torch.long), "mask": torch.ones(1, 1, dtype=torch.bool)},
                batch_size=[1, 1],
            ),
            "next": TensorDict(
                {
                    "agents": TensorDict(
                        {
                            "observation": S[s_next].view(1, 1, 4),
                            "reward": torch.tensor([[[reward]]]),
                            "terminated": torch.tensor([[[terminated]]]),
                            "truncated": torch.zeros(1, 1, 1, dtype=torch.bool),
                            "action_mask": torch.ones(1, 1, A, dtype=torch.bool),
                        },
                        batch_size=[1, 1],
                    ),
                    "done": torch.tensor([[terminated]]),
                },
                batch_size=b,
            ),
        },
        batch_size=b,
    )


def run_trial(learner, rewards: list[float], states: list[int] | None = None) -> list:
    """A chain s0 -> s1 -> ... (action 0), terminal at the last step with its reward."""
    states = states if states is not None else list(range(len(rewards) + 1))
    out = []
    for t, r in enumerate(rewards):
        out.append(learner(step(states[t], states[t + 1], r, t == len(rewards) - 1)))
    return out


def q(policy: FalconPolicy, s: int) -> float:
    return float(policy.falcon.q_values(S[s].view(1, 4))[0, 0])


def qs(policy: FalconPolicy, n: int = 3) -> list[float]:
    return [q(policy, s) for s in range(n)]


# --------------------------------------------------------------------------- backward replay
def test_off_is_one_step_td() -> None:
    """Control: the one-step update carries the terminal reward one state back per trial."""
    _, policy = make()
    loss = FalconLoss(policy)
    run_trial(loss, [0.0, 0.0, 1.0])
    assert qs(policy) == pytest.approx([0.0, 0.0, 1.0])


def test_backward_replay_reaches_the_first_state_in_one_pass() -> None:
    learner, policy = make(backward_replay=True)
    metrics = run_trial(learner, [0.0, 0.0, 1.0])
    # td_alpha 1, eq. (7): Q(s2) = 1, Q(s1) = 0.9 * 1, Q(s0) = 0.9 ** 2, after the trial's one pass
    assert qs(policy) == pytest.approx([0.81, 0.9, 1.0])
    assert [float(m["re_presented"]) for m in metrics] == [0.0, 0.0, 3.0]
    assert int(learner.length.sum()) == 0  # the stream starts afresh


def test_backward_replay_passes_with_td_alpha_half() -> None:
    learner, policy = make(td_alpha=0.5, backward_replay=True, passes=2)
    run_trial(learner, [0.0, 0.0, 1.0])
    # online: Q(s2) = 0.5. pass 1: Q(s2) = 0.75, Q(s1) = 0.5 * 0.9 * 0.75 = 0.3375, Q(s0) = 0.5 * 0.9 * 0.3375
    q2, q1, q0 = 0.75, 0.3375, 0.151875
    # pass 2
    q2 = q2 + 0.5 * (1 - q2)
    q1 = q1 + 0.5 * (0.9 * q2 - q1)
    q0 = q0 + 0.5 * (0.9 * q1 - q0)
    assert qs(policy) == pytest.approx([q0, q1, q2])


def test_backward_replay_bounded_q_and_failure_target() -> None:
    """Eq. (8) on re-presentation, and a failure re-learned as Q = 0 (failure_target: reward) stays 0."""
    learner, policy = make(td_alpha=0.5, backward_replay=True, falcon={"td_rule": "bounded_q", "failure_target": "reward"})
    run_trial(learner, [0.0, 1.0])  # s0 -> s1 -> target
    q1 = 0.5 + 0.5 * (1 - 0.5) * (1 - 0.5)  # online 0.5, then eq. (8) at Q = 0.5
    q0 = 0.0 + 0.5 * (0.9 * q1 - 0.0) * (1 - 0.0)
    assert qs(policy, 2) == pytest.approx([q0, q1])
    run_trial(learner, [0.0, 0.0], states=[0, 1, 3])  # s0 -> s1 -> mine: learned as 0 online and again backwards
    q0 = q0 + 0.5 * (0.9 * q1 - q0) * (1 - q0)  # online, before s1 fails
    q0 = q0 + 0.5 * (0.9 * 0.0 - q0) * (1 - q0)  # backward pass: s1 now 0
    assert qs(policy, 2) == pytest.approx([q0, 0.0])


# --------------------------------------------------------------------------- n-step
def test_n_step_three_learns_the_whole_trial() -> None:
    learner, policy = make(n_step=3)
    metrics = run_trial(learner, [0.0, 0.0, 1.0])
    # t0 learned at t2 with G = 0 + 0.9 * 0 + 0.81 * 1 (no bootstrap after the terminal step),
    # then the trial's end learns t1 (G = 0.9) and t2 (G = 1)
    assert qs(policy) == pytest.approx([0.81, 0.9, 1.0])
    assert [float(m["num_updates"]) for m in metrics] == [0.0, 0.0, 1.0]


def test_n_step_two_bootstraps_from_the_current_network() -> None:
    learner, policy = make(n_step=2)
    run_trial(learner, [0.0, 0.0, 1.0])
    # t0 at t1: 0 + 0.9 * max Q(s2) = 0 (not learned yet); t1 at t2: 0.9 * 1 (terminal); t2: 1
    assert qs(policy) == pytest.approx([0.0, 0.9, 1.0])
    run_trial(learner, [0.0, 0.0, 1.0])
    # t0 at t1: 0 + 0.9 * 0 + 0.81 * max Q(s2) = 0.81 (s1's value is not used: 2-step target)
    assert q(policy, 0) == pytest.approx(0.81)


def test_n_step_failure_target_only_on_the_failing_step() -> None:
    learner, policy = make(td_alpha=0.5, n_step=2, falcon={"failure_target": "reward"})
    run_trial(learner, [0.0, 1.0])  # s0 -> s1 -> target: Q(s0) = 0.5 * 0.9, Q(s1) = 0.5
    assert qs(policy, 2) == pytest.approx([0.45, 0.5])
    run_trial(learner, [0.0, 0.0], states=[0, 1, 3])  # s0 -> s1 -> mine
    # s0's 2-step window ends in the failure: the TD target 0 at rate 0.5, not Q = r;
    # s1's 1-step window is the failure itself: Q = r = 0
    assert qs(policy, 2) == pytest.approx([0.225, 0.0])


def test_n_step_discounts_a_timeout_bootstrap() -> None:
    """A trial cut by a timeout (truncated, bootstrap_on_truncation) bootstraps g^k max Q at its end."""
    learner, policy = make(n_step=3)
    run_trial(learner, [1.0], states=[2, 3])  # teach Q(s2) = 1
    for t, (s, s2) in enumerate([(0, 1), (1, 2)]):
        td = step(s, s2, 0.0, False)
        if t == 1:  # a timeout: truncated, field done, not terminated
            td["next", "agents", "truncated"] = torch.ones(1, 1, 1, dtype=torch.bool)
            td["next", "done"] = torch.ones(1, 1, dtype=torch.bool)
        learner(td)
    # flush: t0's window (2 steps) ends at the timeout: 0.9 ** 2 * max Q(s2); t1: 0.9 * Q(s2)
    assert qs(policy) == pytest.approx([0.81, 0.9, 1.0])


# --------------------------------------------------------------------------- experience replay
def test_replay_relearns_the_stored_transition() -> None:
    learner, policy = make(td_alpha=0.5, replay_k=1, replay_size=1)
    metrics = run_trial(learner, [0.0, 0.0, 1.0])
    # the buffer holds only the step just learned: each one is learned twice, Q(s2) = 0.5 then 0.75
    assert qs(policy) == pytest.approx([0.0, 0.0, 0.75])
    assert [float(m["re_presented"]) for m in metrics] == [1.0, 1.0, 1.0]
    assert len(learner.replay) == 1


def test_replay_samples_k_and_propagates() -> None:
    learner, policy = make(replay_k=8, replay_size=100)
    metrics = run_trial(learner, [0.0, 0.0, 1.0])
    assert all(float(m["re_presented"]) == 8.0 for m in metrics)
    assert len(learner.replay) == 3
    # 8 samples of 3 transitions after the last step: Q(s1) = 0.9 as soon as t1 follows t2
    run_trial(learner, [0.0, 0.0, 1.0])
    assert qs(policy) == pytest.approx([0.81, 0.9, 1.0])


def test_options_together_and_state_round_trip() -> None:
    learner, policy = make(td_alpha=0.5, backward_replay=True, n_step=2, replay_k=2, replay_size=50)
    run_trial(learner, [0.0, 0.0, 1.0])
    learner(step(0, 1, 0.0, False))  # mid-trial: one stored transition
    twin, twin_policy = make(td_alpha=0.5, backward_replay=True, n_step=2, replay_k=2, replay_size=50)
    twin_policy.load_state_dict(policy.state_dict())
    twin.load_state_dict(learner.state_dict())
    assert int(twin.length.sum()) == 1 and len(twin.replay) == 4
    for lr in (learner, twin):
        run_trial(lr, [0.0, 1.0], states=[1, 2, 3])
        run_trial(lr, [0.0, 0.0, 1.0])
    assert torch.equal(twin_policy.falcon.art.weight, policy.falcon.art.weight)


# --------------------------------------------------------------------------- config
def test_config_errors() -> None:
    with pytest.raises(ConfigError, match=r"propagation\.passes=2 is set but propagation\.backward_replay is false"):
        load_train_config(None, ["propagation.passes=2"])
    with pytest.raises(ConfigError, match=r"propagation\.n_step"):
        load_train_config(None, ["propagation.n_step=0"])
    _, policy = make(falcon={"td_rule": "sarsa"})
    with pytest.raises(ValueError, match=r"propagation options need a rule that does not read the next action taken \(falcon.td_rule one of q_learning, bounded_q, expected_sarsa\)"):
        ValuePropagation(FalconLoss(policy), PropagationConfig(backward_replay=True))
    assert not PropagationConfig().enabled


# --------------------------------------------------------------------------- resume through the trainer
TINY = [
    "run.name=tiny", "run.trials=24", "env.num_envs=2", "env.n_agents=2", "env.grid_size=8", "env.n_mines=3",
    "env.max_steps=8", "logger.block_trials=8", "logger.tensorboard=false", "checkpoint.every_trials=8",
    "epsilon.decay=0.02", "eval.every=12", "eval.episodes=10", "falcon.td_rule=bounded_q", "falcon.failure_target=reward",
    "propagation.backward_replay=true", "propagation.n_step=3", "propagation.replay_k=4", "propagation.replay_size=64",
]


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open() as f:
        return [{k: v for k, v in r.items() if k not in (*TIMING_COLUMNS, "eval_wall_s")} for r in csv.DictReader(f)]


@pytest.mark.parametrize("extra", [(), ("env.move_order=sequential", "agents.shared=true")])
def test_resume_with_every_option_gives_the_same_run(tmp_path, extra) -> None:
    cfg = lambda: load_train_config(None, [*TINY, *extra])  # noqa: E731
    full = FalconTrainer(cfg(), tmp_path / "full", quiet=True, stream=sys.stdout)
    assert full.train().status == "completed"

    def stop(tr: FalconTrainer) -> None:
        if tr.env_steps == 29:  # mid-trial: trial buffers hold transitions
            tr.request_stop("test stop")

    part = FalconTrainer(cfg(), tmp_path / "part", quiet=True, callbacks=[stop], stream=sys.stdout)
    assert part.train().status == "interrupted"
    assert int(part.propagation.length.sum()) > 0 and len(part.propagation.replay) > 0
    resumed = FalconTrainer(cfg(), tmp_path / "part", resume=True, quiet=True, stream=sys.stdout)
    assert resumed.train().status == "completed"
    assert _rows(tmp_path / "part" / "metrics.csv") == _rows(tmp_path / "full" / "metrics.csv")
    assert _rows(tmp_path / "part" / "eval.csv") == _rows(tmp_path / "full" / "eval.csv")
    assert torch.equal(resumed.policy.num_nodes, full.policy.num_nodes)
    n = int(full.policy.num_nodes.max())
    assert torch.equal(resumed.policy.falcon.art.weight[:, :n], full.policy.falcon.art.weight[:, :n])


def test_dqn_with_propagation_is_a_config_error():
    from torchrl_falcon.config import ConfigError, load_config
    from torchrl_falcon.train_config import TrainConfig

    with pytest.raises(ConfigError, match=r"propagation\.\* options are FALCON's"):
        load_config(TrainConfig, None, ["algo=dqn", "propagation.backward_replay=true"])


def test_checkpoint_without_the_propagation_keys_resumes_with_their_defaults(tmp_path):
    """A checkpoint written before a config section existed holds that section's defaults."""
    from torchrl_falcon.config import load_config, to_dict
    from torchrl_falcon.run_guard import CheckpointMismatchError, check_resume_config
    from torchrl_falcon.train_config import TrainConfig

    cfg = load_config(TrainConfig, None, [])
    saved = to_dict(cfg)
    del saved["propagation"]
    check_resume_config(saved, cfg, tmp_path / "c.pt")  # defaults: no mismatch
    changed = load_config(TrainConfig, None, ["propagation.backward_replay=true"])
    with pytest.raises(CheckpointMismatchError, match=r"propagation\.backward_replay"):
        check_resume_config(saved, changed, tmp_path / "c.pt")
