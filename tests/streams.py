"""Helpers shared by the tests that compare two ways of making the same decisions (output
streams, module state, the cases they run on): ``from streams import ...``."""

from __future__ import annotations

import torch

from torchrl_falcon import TDFalcon

#: name -> (n_networks, dtype, TDFalconConfig changes): paper defaults, several networks, index
#: ties, buffers grown from one row, float64 with match tracking.
STREAM_CASES = {
    "paper, random ties": (1, torch.float32, {}),
    "three networks": (3, torch.float32, {}),
    "index ties, q_learning": (2, torch.float32, {"tie_break": "index", "td_rule": "q_learning"}),
    "growth past the buffer": (2, torch.float32, {"initial_capacity": 1}),
    "float64": (1, torch.float64, {"match_tracking": True}),
    # the state used as it is: an encoding is then the caller's own tensor (issue 27, bug A)
    "no complement": (2, torch.float32, {"state_complement": False}),
}


def assert_same_streams(a: list, b: list) -> None:
    """Two lists of output tuples, equal tensor by tensor (bitwise)."""
    assert len(a) == len(b)
    for t, (x, y) in enumerate(zip(a, b, strict=True)):
        for i, (u, v) in enumerate(zip(x, y, strict=True)):
            assert torch.equal(u, v), (t, i, u, v)


def assert_same_state(a: TDFalcon, b: TDFalcon) -> None:
    """Same nodes, templates, norms and generator state."""
    assert torch.equal(a.num_nodes, b.num_nodes)
    assert torch.equal(a.art.weight, b.art.weight)
    assert torch.equal(a.art.weight_norm, b.art.weight_norm)
    assert torch.equal(a.generator.get_state(), b.generator.get_state())
