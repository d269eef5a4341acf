"""TD rules as objects (torchrl_falcon/rules.py, issue 25): the registry, expected SARSA on a
hand-computed chain, the numba backend never running a rule it lacks, the config errors and
an end-to-end run of ``falcon.td_rule: expected_sarsa`` through scripts/train.py."""

from __future__ import annotations

import warnings

import pytest
import torch
from helpers import ROOT, load_script, tiny_minefield

from torchrl_falcon import FalconPolicy, TDFalcon, TDFalconConfig, kernels, td_falcon
from torchrl_falcon.config import ConfigError
from torchrl_falcon.objectives import FalconLoss
from torchrl_falcon.rules import RULES, QLearning, TDRule, get_rule, register
from torchrl_falcon.trainer import load_train_config

train_script = load_script("train_script")

# One-hot states, exact (state, action) lookups and overwrite learning with td_alpha = 1: a
# terminal transition stores Q = r exactly, so Q(s', .) is known by hand.
EXACT = dict(state_complement=False, predict_vigilance="state_action", rho=(1.0, 1.0, 0.0), beta=(1.0, 1.0, 1.0),
             reward_learning="overwrite", initial_q=0.5, td_alpha=1.0, discount=0.9, tie_break="index")
S, S2 = torch.tensor([[1.0, 0.0]]), torch.tensor([[0.0, 1.0]])


def test_registry_names_and_flags() -> None:
    assert list(RULES) == ["q_learning", "sarsa", "bounded_q", "bounded_sarsa", "expected_sarsa"]
    flags = {n: (r.bounded, r.needs_next_action, r.needs_policy) for n, r in RULES.items()}
    assert flags == {"q_learning": (False, False, False), "sarsa": (False, True, False), "bounded_q": (True, False, False),
                     "bounded_sarsa": (True, True, False), "expected_sarsa": (False, False, True)}
    # the kernels' two flags per rule they implement are the registry's
    assert {n: (get_rule(n).bounded, get_rule(n).needs_next_action) for n in kernels.IMPLEMENTED_RULES} == kernels._KERNEL_RULES
    assert "expected_sarsa" not in kernels.IMPLEMENTED_RULES


@pytest.mark.parametrize(("name", "hint"), [("expected_sarso", "expected_sarsa"), ("bounded", "bounded_q"), ("qlearning", "q_learning")])
def test_unknown_rule_names_the_valid_ones(name: str, hint: str) -> None:
    with pytest.raises(ValueError) as info:
        get_rule(name)
    msg = str(info.value)
    assert all(repr(n) in msg for n in RULES) and f"got {name!r}" in msg and f"did you mean {hint!r}?" in msg
    with pytest.raises(ValueError, match=r"td_rule must be one of 'q_learning', 'sarsa'"):
        TDFalconConfig(td_rule=name)
    with pytest.raises(ValueError, match=r"got 'zzz'$"):  # nothing close: no suggestion
        get_rule("zzz")


def test_yaml_td_rule_error_lists_the_registry() -> None:
    with pytest.raises(ConfigError) as info:
        load_train_config(None, ["falcon.td_rule=expected_sars"])
    msg = str(info.value)
    assert "falcon.td_rule: invalid value 'expected_sars'; allowed values: 'q_learning', 'sarsa', 'bounded_q', " \
           "'bounded_sarsa', 'expected_sarsa' (did you mean 'expected_sarsa'?)" in msg
    assert load_train_config(None, ["falcon.td_rule=expected_sarsa"]).falcon.rule is RULES["expected_sarsa"]


def test_register_refuses_a_taken_name_and_non_rules() -> None:
    with pytest.raises(ValueError, match=r"named 'sarsa' is registered already"):
        register(QLearning("sarsa"))
    with pytest.raises(TypeError, match=r"takes a TDRule instance"):
        register("sarsa")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"must be an identifier"):
        register(QLearning("my rule"))


def test_expected_sarsa_policy_probs_by_hand() -> None:
    rule = RULES["expected_sarsa"]
    q = torch.tensor([[0.8, 0.8, 0.2, 0.9], [0.1, 0.5, 0.3, 0.0]], dtype=torch.float64)
    mask = torch.tensor([[True, True, True, False], [True, True, True, True]])
    eps = torch.tensor([0.4, 0.0], dtype=torch.float64)
    # row 0: feasible {0, 1, 2} (0.9 is masked), greedy ties {0, 1}: (1 - 0.4) / 2 + 0.4 / 3 each, 0.4 / 3 for 2
    # row 1: greedy 1, epsilon 0: all mass on it
    want = torch.tensor([[0.3 + 0.4 / 3, 0.3 + 0.4 / 3, 0.4 / 3, 0.0], [0.0, 1.0, 0.0, 0.0]], dtype=torch.float64)
    probs = rule.policy_probs(q, mask, eps)
    torch.testing.assert_close(probs, want, rtol=0, atol=1e-12)
    # V = (1 - eps) max + eps mean over the feasible: 0.6 * 0.8 + 0.4 * 0.6 = 0.72; row 1: 0.5
    torch.testing.assert_close(rule.next_value(q, mask=mask, epsilon=eps), torch.tensor([0.72, 0.5], dtype=torch.float64),
                               rtol=0, atol=1e-12)
    # epsilon 1: the uniform mean over the feasible actions; a number for every row
    torch.testing.assert_close(rule.next_value(q, mask=mask, epsilon=1.0), torch.tensor([0.6, 0.225], dtype=torch.float64),
                               rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match=r"needs next_epsilon"):
        rule.next_value(q, mask=mask)


def _chain(backend: str) -> TDFalcon:
    """Q(s', .) = [0.8, 0.8, 0.2, 0.5 (action 3 never learned: initial_q)], learned by terminal transitions."""
    net = TDFalcon(2, 4, TDFalconConfig(td_rule="expected_sarsa", backend=backend, **EXACT), seed=0)
    for a, r in ((0, 0.8), (1, 0.8), (2, 0.2)):
        net.update(S2, torch.tensor([a]), torch.tensor([r]), S, torch.tensor([True]), next_epsilon=0.4)
    torch.testing.assert_close(net.q_values(S2), torch.tensor([[0.8, 0.8, 0.2, 0.5]]))
    return net


@pytest.mark.parametrize("backend", ["torch", "auto"])
def test_expected_sarsa_target_on_a_hand_computed_chain(backend: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(td_falcon, "_FALLBACK_WARNED", set())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        net = _chain(backend)
    mask = torch.tensor([[True, True, True, False]])  # action 3 (Q 0.5) infeasible at s'
    # s -(a 0, r 0.1)-> s', eps 0.4: V(s') = 0.6 * 0.8 + 0.4 * (0.8 + 0.8 + 0.2) / 3 = 0.72,
    # target = r + 0.9 V = 0.748 (td_alpha 1). Q-learning would give 0.82; ignoring the mask 0.739.
    upd = net.update(S, torch.tensor([0]), torch.tensor([0.1]), S2, torch.tensor([False]), mask, next_epsilon=0.4)
    torch.testing.assert_close(upd.target, torch.tensor([0.748]), rtol=0, atol=1e-6)
    torch.testing.assert_close(upd.td_error, torch.tensor([0.748 - 0.5]), rtol=0, atol=1e-6)
    torch.testing.assert_close(net.q_values(S)[:, 0], torch.tensor([0.748]), rtol=0, atol=1e-6)
    # update_and_act takes the act's epsilon as the policy's at s'; epsilon 0: V = max = 0.8
    upd, action, _ = net.update_and_act(S, torch.tensor([1]), torch.tensor([0.1]), S2, torch.tensor([False]), mask, epsilon=0.0)
    torch.testing.assert_close(upd.target, torch.tensor([0.1 + 0.9 * 0.8]), rtol=0, atol=1e-6)
    assert int(action) == 0  # greedy at s', index tie-break among 0 and 1
    # update_sequence: one epsilon per step [N, S]
    seq = net.update_sequence(S.unsqueeze(1).expand(1, 2, 2), torch.tensor([[2, 2]]), torch.tensor([[0.1, 0.1]]),
                              S2.unsqueeze(1).expand(1, 2, 2), torch.tensor([[False, False]]), mask.unsqueeze(1).expand(1, 2, 4),
                              next_epsilon=torch.tensor([[1.0, 0.0]]))
    torch.testing.assert_close(seq.target, torch.tensor([[0.1 + 0.9 * 0.6, 0.1 + 0.9 * 0.8]]), rtol=0, atol=1e-6)


def test_expected_sarsa_needs_the_policys_epsilon() -> None:
    net = TDFalcon(2, 4, TDFalconConfig(td_rule="expected_sarsa", backend="torch", **EXACT), seed=0)
    with pytest.raises(ValueError, match=r"td_rule='expected_sarsa' needs next_epsilon"):
        net.update(S, torch.tensor([0]), torch.tensor([0.1]), S2, torch.tensor([False]))
    with pytest.raises(ValueError, match=r"next_epsilon: epsilon must be in \[0, 1\], got 1.5"):
        net.update(S, torch.tensor([0]), torch.tensor([0.1]), S2, torch.tensor([False]), next_epsilon=1.5)
    with pytest.raises(ValueError, match=r"next_epsilon has shape \(3,\)"):
        net.update(S, torch.tensor([0]), torch.tensor([0.1]), S2, torch.tensor([False]), next_epsilon=torch.tensor([0.1, 0.2, 0.3]))
    assert int(net.num_nodes) == 0  # nothing learned by the refused calls


@pytest.mark.parametrize("backend", ["numba", "auto"])
def test_numba_never_runs_a_rule_it_lacks(backend: str, monkeypatch: pytest.MonkeyPatch) -> None:
    if not kernels.NUMBA_AVAILABLE:
        pytest.skip("numba is not installed")
    monkeypatch.setattr(td_falcon, "_FALLBACK_WARNED", set())

    def refuse(*args: object, **kwargs: object) -> None:
        raise AssertionError("the numba backend was built for a rule it does not implement")

    monkeypatch.setattr(kernels, "NumbaBackend", refuse)
    with pytest.warns(RuntimeWarning, match=r"do not implement this configuration \(td_rule='expected_sarsa'"):
        net = _chain(backend)
    assert net.fast_backend() is None and "expected_sarsa" in net.fast_backend_reason
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # once per process: a second module is quiet
        assert _chain(backend).fast_backend() is None
    ref = _chain("torch")
    mask = torch.tensor([[True, True, True, False]])
    args = (S, torch.tensor([0]), torch.tensor([0.1]), S2, torch.tensor([False]), mask)
    assert torch.equal(net.update(*args, next_epsilon=0.4).target, ref.update(*args, next_epsilon=0.4).target)
    with net.cycle(0.3, action_mask=True) as cycle:  # the cycle's public calls pass its epsilon
        cycle.obs[:] = S
        cycle.begin()
        cycle.obs[:] = S2
        cycle.mask[:] = mask
        cycle.step(reward=[0.1], terminated=[False])
        assert cycle.learn(obs=S2, reward=[0.2], terminated=[True]).target.shape == (1,)


def test_falcon_loss_passes_the_policys_epsilon() -> None:
    cfg = TDFalconConfig(td_rule="expected_sarsa", backend="torch", **EXACT)
    policy = FalconPolicy.build(2, 4, 1, cfg, epsilon=0.4, seed=0)
    loss = FalconLoss(policy)
    assert loss.next_epsilon() == pytest.approx(0.4) and not loss.needs_next_action
    per_env = FalconPolicy.build(2, 4, 2, cfg, epsilon=0.4, seed=0, num_envs=3)
    per_env.epsilon = [0.1, 0.2, 0.3]
    torch.testing.assert_close(FalconLoss(per_env).next_epsilon(), torch.tensor([0.1, 0.1, 0.2, 0.2, 0.3, 0.3]))
    assert FalconLoss(FalconPolicy.build(2, 4, 1, TDFalconConfig(backend="torch"), epsilon=0.4)).next_epsilon() is None


def test_a_new_rule_is_one_class_and_one_registration(monkeypatch: pytest.MonkeyPatch) -> None:
    # the documented recipe (docs/extending.md): the config accepts it, the torch path runs it,
    # the numba backend refuses it to the torch path
    class Greedy(TDRule):
        def next_value(self, q_next, *, mask=None, next_action=None, epsilon=None):
            return q_next.amin(-1)  # a pessimist: the worst next action

    monkeypatch.setattr("torchrl_falcon.rules.RULES", dict(RULES))  # (registered for this test only)
    from torchrl_falcon import rules

    register(Greedy("pessimist_q"))
    assert "pessimist_q" in rules.RULE_NAMES
    net = TDFalcon(2, 4, TDFalconConfig(td_rule="pessimist_q", backend="torch", **EXACT), seed=0)
    for a, r in ((0, 0.8), (1, 0.8), (2, 0.2), (3, 0.4)):
        net.update(S2, torch.tensor([a]), torch.tensor([r]), S, torch.tensor([True]))
    upd = net.update(S, torch.tensor([0]), torch.tensor([0.1]), S2, torch.tensor([False]))
    torch.testing.assert_close(upd.target, torch.tensor([0.1 + 0.9 * 0.2]), rtol=0, atol=1e-6)
    if kernels.NUMBA_AVAILABLE:
        assert "pessimist_q" in kernels.unsupported_reason(net.spec, torch.float32)


@pytest.mark.parametrize("backend", ["torch", None])
def test_expected_sarsa_trains_quick_yaml(tmp_path, backend: str | None) -> None:
    args = ["--config", str(ROOT / "configs" / "quick.yaml"), "--set", "falcon.td_rule=expected_sarsa", "--set", "run.trials=50",
            "--logdir", str(tmp_path), "--quiet"]
    if backend is not None:
        args += ["--set", f"falcon.backend={backend}"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # the default backend's fallback warning
        assert train_script.main(args) == train_script.EXIT_OK
    assert list(tmp_path.rglob("metrics.csv"))


def test_extending_page_shows_the_class_as_it_is() -> None:
    # docs/extending.md's worked example is rules.py's source, not a copy that drifts
    import re

    src = (ROOT / "torchrl_falcon" / "rules.py").read_text()
    start = src.index("@dataclass(frozen=True)\nclass ExpectedSarsa")
    cls = src[start : src.index("\n\n\n# ====", start)]
    reg = next(line for line in src.splitlines() if line.startswith("register(ExpectedSarsa("))
    page = (ROOT / "docs" / "extending.md").read_text()
    (block,) = [b for b in re.findall(r"^```\n(.*?)^```", page, re.S | re.M) if "class ExpectedSarsa" in b]
    assert block == f"{cls}\n\n{reg}\n"
    for link in re.findall(r"\]\(([^)]+)\)", page):  # relative links to existing pages
        assert not link.startswith(("http", "/")) and (ROOT / "docs" / link.split("#")[0]).is_file(), link


def test_expected_sarsa_with_the_propagation_options(tmp_path) -> None:
    # backward replay, n-step targets and experience replay re-present with the policy's epsilon
    # (n-step: V(s_(t+k)) by the rule): a tiny run on two fields of two agents, shared network
    over = tiny_minefield("falcon.td_rule=expected_sarsa", "propagation.backward_replay=true", "propagation.n_step=3",
                          "propagation.replay_k=2", "env.num_envs=2", "env.n_agents=2", "agents.shared=true", trials=12)
    args = ["--config", str(ROOT / "configs" / "quick.yaml"), "--logdir", str(tmp_path), "--quiet"]
    for o in over:
        args += ["--set", o]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        assert train_script.main(args) == train_script.EXIT_OK
