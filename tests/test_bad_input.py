"""Every bad input raises a ValueError that names the argument and the allowed range."""

import pytest
import torch

from torchrl_falcon import FusionART, TDFalcon, TDFalconConfig, epsilon_greedy


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"gamma": (0.5, 0.4)}, r"gamma must sum to 1"),
        ({"rho": (1.2, 0.5)}, r"rho\[0\] = 1.2 is out of range; allowed \[0.0, 1.0\]"),
        ({"rho": (0.5, -0.1)}, r"rho\[1\] = -0.1 is out of range"),
        ({"alpha": 0.0}, r"alpha\[0\] = 0.0 is out of range; allowed \(0.0, inf\)"),
        ({"beta": (1.0, 1.5)}, r"beta\[1\] = 1.5 is out of range"),
        ({"rho": (0.5, 0.5, 0.5)}, r"rho must have one entry per channel \(2\)"),
        ({"complement": [True]}, r"complement needs one entry per channel"),
        ({"tie_break": "first"}, r"tie_break must be 'random' or 'index'"),
        ({"learning": "copy"}, r"learning must be 'fuzzy_and' or 'average'"),
        ({"max_nodes": 0}, r"max_nodes must be >= 1"),
    ],
)
def test_bad_parameters(kwargs, message):
    with pytest.raises(ValueError, match=message):
        FusionART([2, 2], **kwargs)


@pytest.mark.parametrize(
    ("value", "message"),
    [
        (float("nan"), r"state contains a non-finite value \(nan\) at index \((0, )+1\)"),
        (float("inf"), r"state contains a non-finite value \(inf\)"),
        (1.5, r"state has value 1.5 at index \((0, )+1\) outside the allowed range \[0, 1\]"),
        (-0.25, r"state has value -0.25 .* outside the allowed range \[0, 1\]"),
    ],
)
def test_bad_state_values(value, message):
    a = TDFalcon(3, 5)
    s = torch.tensor([[0.1, value, 0.3]])
    with pytest.raises(ValueError, match=message):
        a.q_values(s.unsqueeze(0))
    with pytest.raises(ValueError, match=message):
        a.update(s, torch.tensor([0]), torch.tensor([0.5]), torch.zeros(1, 3), torch.tensor([False]))


def test_wrong_widths_and_network_dim():
    a = TDFalcon(3, 5, n_networks=2)
    with pytest.raises(ValueError, match=r"state input has shape \(2, 4\); expected \[n_networks=2, \*batch, 3\]"):
        a.q_values(torch.zeros(2, 4))
    with pytest.raises(ValueError, match=r"expected \[n_networks=2"):
        a.q_values(torch.zeros(3, 3))
    f = FusionART([2, 3])
    with pytest.raises(ValueError, match=r"expected 2 channel inputs"):
        f.learn([torch.zeros(1, 2)])
    with pytest.raises(ValueError, match="disagree on their leading shape"):
        f.predict([torch.zeros(1, 4, 2), torch.zeros(1, 5, 3)])
    with pytest.raises(ValueError, match="must be a floating-point tensor"):
        f.learn([torch.zeros(1, 2, dtype=torch.long), torch.zeros(1, 3)])


@pytest.mark.parametrize(
    ("action", "message"),
    [
        (torch.tensor([5]), r"action 5 at index \(0,\) is out of range; allowed 0..4"),
        (torch.tensor([-1]), r"action -1 .* allowed 0..4"),
        (torch.tensor([1.0]), r"action must be an integer tensor"),
        (torch.tensor([[1]]), r"action has shape \(1, 1\), expected \(1,\)"),
    ],
)
def test_bad_actions(action, message):
    a = TDFalcon(3, 5)
    with pytest.raises(ValueError, match=message):
        a.update(torch.zeros(1, 3), action, torch.tensor([0.5]), torch.zeros(1, 3), torch.tensor([False]))


def test_bad_reward_mask_and_epsilon():
    a = TDFalcon(3, 5)
    s = torch.zeros(1, 3)
    with pytest.raises(ValueError, match=r"reward has value 2 .* outside the allowed range \[0, 1\]"):
        a.update(s, torch.tensor([0]), torch.tensor([2.0]), s, torch.tensor([False]))
    with pytest.raises(ValueError, match=r"next_action_mask at index \(0,\) marks every action infeasible"):
        a.update(s, torch.tensor([0]), torch.tensor([0.5]), s, torch.tensor([False]), next_action_mask=torch.zeros(1, 5, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"action_mask has shape \(1, 4\), expected \(1, 5\)"):
        a.act(s, 0.1, torch.ones(1, 4, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"epsilon must be in \[0, 1\], got 1.5"):
        epsilon_greedy(torch.zeros(2, 5), 1.5)


@pytest.mark.parametrize("backend", ["torch", "numba"])
def test_epsilon_tensor_that_does_not_fit_the_batch(backend):
    """An epsilon tensor must broadcast to the query's batch: one that does not is an error naming
    its shape (it used to broadcast the action itself, e.g. [4] actions to [4, 4], or fail inside
    torch); a one-value tensor in any layout is that value."""
    net = TDFalcon(3, 5, TDFalconConfig(backend=backend), n_networks=4, seed=0)
    s = torch.rand(4, 3)
    for eps in (torch.full((2, 2), 0.1), torch.full((4, 1), 0.1), torch.full((3,), 0.1)):
        with pytest.raises(ValueError, match=rf"epsilon has shape {tuple(eps.shape)}".replace("(", r"\(").replace(")", r"\)")):
            net.act(s, eps)
    one = TDFalcon(3, 5, TDFalconConfig(backend=backend), seed=0)
    action, q = one.act(torch.rand(1, 3), torch.tensor([[0.5]]))
    assert action.shape == (1,) and q.shape == (1, 5)
    action, _ = net.act(s, torch.tensor([0.0, 1.0, 0.0, 1.0]))  # one value per network: fits
    assert action.shape == (4,)


def test_bad_td_config():
    with pytest.raises(ValueError, match=r"gamma must sum to 1"):
        TDFalconConfig(gamma=(0.5, 0.5, 0.5))
    with pytest.raises(ValueError, match=r"td_rule must be one of .*'expected_sarsa'; got 'double_q'"):
        TDFalconConfig(td_rule="double_q")
    with pytest.raises(ValueError, match=r"n_actions must be >= 2"):
        TDFalcon(3, 1)


@pytest.mark.parametrize("backend", ["torch", "numba"])
def test_update_dtypes_are_one_rule_on_both_backends(backend):
    """A bool or complex reward and integer ``q_values`` are refused on either backend (the numba
    path took them as numbers); an integer reward is an exact number on both."""
    from torchrl_falcon import kernels

    if backend == "numba" and not kernels.NUMBA_AVAILABLE:
        pytest.skip("numba is not installed")
    a = TDFalcon(3, 5, config=TDFalconConfig(backend=backend, state_complement=False))
    s, act, term = torch.zeros(1, 3), torch.tensor([0]), torch.tensor([False])
    for reward in (torch.tensor([True]), torch.tensor([0.5 + 0j])):
        with pytest.raises(ValueError, match=rf"reward must be a real-valued tensor, got dtype {reward.dtype}"):
            a.update(s, act, reward, s, term)
    with pytest.raises(ValueError, match=r"q_values must be a floating-point tensor, got dtype torch.int64"):
        a.update(s, act, torch.tensor([0.5]), s, term, q_values=torch.zeros(1, 5, dtype=torch.long))
    assert a.num_nodes.tolist() == [0]  # nothing learned by the refused calls
    b = TDFalcon(3, 5, config=TDFalconConfig(backend=backend, state_complement=False))
    out = a.update(s, act, torch.tensor([1]), s, term)  # an integer reward: the same as r = 1.0
    assert out.target.tolist() == b.update(s, act, torch.tensor([1.0]), s, term).target.tolist()
    assert a.num_nodes.tolist() == [1]
